"""Nominal policies: map what a robot observes to a Cartesian acceleration command."""

from .formation import FormationGraph, PDFormationController, incidence_matrix
from .orca import ORCAPlanner
from .policies import POLICIES, PDPolicy, make_policy

__all__ = [
    "POLICIES",
    "FormationGraph",
    "ORCAPlanner",
    "PDFormationController",
    "PDPolicy",
    "incidence_matrix",
    "make_policy",
]
