"""QP1 (16): the centralized mass-point CBF-QP on Cartesian accelerations, no actuation limits."""

from __future__ import annotations

import numpy as np

from .barriers import BarrierRows, double_integrator_constraints
from .config import ShieldConfig
from .qp import QPResult, solve_cbf_qp


def mass_point_qp(
    rows: BarrierRows,
    u_nominal: np.ndarray,
    config: ShieldConfig,
    exact_failed=False,
    memory=None,
    keys=None,
    alpha_values: np.ndarray | None = None,
) -> QPResult:
    """min sum_i |u_i - u_NC_i|^2  s.t.  h_dot_ij + alpha(h_ij) >= 0 for every row (16).

    ``u_nominal`` is (N, 2); the result's ``x`` is the (N, 2) acceleration, or None when the
    ladder failed (the caller then passes ``u_nominal`` on: QP2 still enforces safety).
    ``memory``, ``keys``: warm start across calls (``qp.ActiveSetMemory``, ``qp.row_keys`` of ``rows``).
    ``alpha_values`` (M,): each row's input-free term besides the drift (the shield passes the sampled-data
    term of ``shields.sampled``); None = the continuous-time alpha(h).
    """
    alpha_values = config.alpha_fn(rows.h) if alpha_values is None else alpha_values
    cons = double_integrator_constraints(rows, alpha_values)
    free = np.full(u_nominal.shape, np.inf)
    weights = np.ones(u_nominal.shape)
    return solve_cbf_qp(
        weights,
        u_nominal,
        cons,
        -free,
        free,
        config.solver,
        config.relax_penalty,
        exact_failed=exact_failed,
        memory=memory,
        keys=keys,
    )
