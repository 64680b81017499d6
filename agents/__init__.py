"""Nominal policies: map what a robot observes to a Cartesian acceleration command.

The task (scenes, formation graphs) is imported from ``safe_swarm_env``, never the reverse.
"""

from .formation import PD_ANCHOR_GAIN, PD_DAMPING, PD_GAIN, PDFormationController, scenario_policy
from .orca import ORCAPlanner
from .policies import POLICIES, PDPolicy, make_policy

__all__ = [
    "PD_ANCHOR_GAIN",
    "PD_DAMPING",
    "PD_GAIN",
    "POLICIES",
    "ORCAPlanner",
    "PDFormationController",
    "PDPolicy",
    "make_policy",
    "scenario_policy",
]
