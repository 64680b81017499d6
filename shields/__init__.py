"""Cascaded control-barrier-function shield for unicycle swarms (QP1 -> FL -> QP2).

Import it into any control loop; it needs numpy, scipy and qpsolvers, never the simulator.
"""

from .barriers import BarrierRows, braking_rows, headway_rows
from .cascade import CascadedCBFShield
from .config import BARRIER_TOLERANCE, DISTANCE_TOLERANCE, ShieldConfig
from .deadlock import DeadlockResolver
from .linearization import feedback_linearize, wrap_angle
from .wrappers import ShieldedPolicy, ShieldWrapper

__all__ = [
    "BARRIER_TOLERANCE",
    "DISTANCE_TOLERANCE",
    "BarrierRows",
    "CascadedCBFShield",
    "DeadlockResolver",
    "ShieldConfig",
    "ShieldWrapper",
    "ShieldedPolicy",
    "braking_rows",
    "feedback_linearize",
    "headway_rows",
    "wrap_angle",
]
