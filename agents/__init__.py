"""Nominal policies: map what a robot observes to a Cartesian acceleration command."""

from .formation import FormationGraph, PDFormationController, incidence_matrix

__all__ = ["FormationGraph", "PDFormationController", "incidence_matrix"]
