"""What one pass through the shield's layers returns: both strategies (``cascade.Centralized`` and
``decentralized.Decentralized``) return a ``Pass``, and ``CascadedCBFShield`` builds ``info`` from it."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Pass(NamedTuple):
    u_qp1: np.ndarray  # (N, 2) QP1's Cartesian acceleration (the nominal when QP1 is skipped or failed)
    qp1_status: str  # "optimal", "relaxed", "failed" or "skipped"
    qp1_slack: float
    u_fl: np.ndarray  # (N, 2) feedback linearization (10), (18)-(19) of u_qp1, [a, omega]
    u: np.ndarray  # (N, 2) QP2's answer, the shielded input [a, omega]
    qp2_status: str  # "optimal", "relaxed" or "failed" (braking)
    qp2_slack: float
    u_unshielded: np.ndarray  # (N, 2) FL of the nominal clipped to the box: what the robot would do unshielded
    t_qp1: float  # perf_counter when QP1 ended
    t_fl: float  # ... when FL ended
    extra: dict  # strategy-specific info entries
