"""QP2 (17): the unicycle CBF-QP on [a, omega] with the robots' real limits."""

from __future__ import annotations

import numpy as np

from . import kernels
from .barriers import BarrierRows, PairConstraints, unicycle_constraints
from .config import ShieldConfig
from .qp import QPResult, solve_cbf_qp


def input_bounds(states: np.ndarray, config: ShieldConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-robot box (N, 2) each for [a, omega]: |a| <= a_max, |omega| <= omega_max, |v + a dt| <= v_max.

    A robot already faster than v_max (a disturbance pushed it) gets the acceleration limit's
    hardest braking instead of an empty box: a_max has priority over the speed row.
    """
    if kernels.ENABLED:
        return kernels.input_bounds(states, config.a_max, config.v_max, config.omega_max, config.dt)
    v = states[:, 2]
    a_lo = np.maximum(-config.a_max, (-config.v_max - v) / config.dt)
    a_hi = np.minimum(config.a_max, (config.v_max - v) / config.dt)
    a_hi = np.maximum(a_hi, -config.a_max)
    a_lo = np.minimum(a_lo, config.a_max)
    a_lo, a_hi = np.minimum(a_lo, a_hi), np.maximum(a_lo, a_hi)
    lo, hi = np.empty((v.shape[0], 2)), np.empty((v.shape[0], 2))
    lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1] = a_lo, -config.omega_max, a_hi, config.omega_max
    return lo, hi


def braking_input(states: np.ndarray, config: ShieldConfig, bounds=None) -> np.ndarray:
    """Last rung of the ladder: brake as hard as the limits allow towards v = 0, no turning (N, 2)."""
    lo, hi = bounds if bounds is not None else input_bounds(states, config)
    a = np.clip(-states[:, 2] / config.dt, lo[:, 0], hi[:, 0])
    return np.column_stack([a, np.zeros_like(a)])


def redundant(cons: PairConstraints, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Mask (M,) of the rows that hold for every input in the box: they cannot bind, so QP2 does not need them.

    A row c + a . u_i + b . u_j >= 0 holds for all lo <= u <= hi iff c + min_box(a . u_i) + min_box(b . u_j) >= 0,
    with min_box(a . u) = sum_k min(a_k lo_k, a_k hi_k): the box bounds each robot's relative acceleration.
    """

    if kernels.ENABLED:
        return kernels.redundant_rows(cons.i, cons.j, cons.a, cons.b, cons.c, lo, hi)

    def least(coeff, k):
        return np.minimum(coeff * lo[k], coeff * hi[k]).sum(axis=1)

    robot = cons.j >= 0
    worst = cons.c + least(cons.a, cons.i) + np.where(robot, least(cons.b, np.maximum(cons.j, 0)), 0.0)
    return worst >= 0.0


def drop_redundant(cons: PairConstraints, lo: np.ndarray, hi: np.ndarray) -> PairConstraints:
    """``cons`` without its ``redundant`` rows: QP2's answer is unchanged."""
    keep = ~redundant(cons, lo, hi)
    return cons if keep.all() else cons.take(keep)


def unicycle_qp(
    rows: BarrierRows,
    states: np.ndarray,
    u_reference: np.ndarray,
    config: ShieldConfig,
    bounds=None,
    exact_failed=False,
    memory=None,
    keys=None,
    alpha_values: np.ndarray | None = None,
) -> QPResult:
    """min sum_i (u_i - u_FL_i)^T H (u_i - u_FL_i)  s.t. the CBF rows with dynamics (11) and the box.

    ``bounds`` is the (lo, hi) pair of ``input_bounds`` when the caller has it already;
    ``exact_failed`` starts the ladder at its relaxed rung (``qp.solve_cbf_qp``); ``memory``,
    ``keys``: warm start across calls (``qp.ActiveSetMemory``, ``qp.row_keys`` of ``rows``);
    ``alpha_values`` (M,): the rows' input-free term besides the drift (the shield passes the sampled-data
    term of ``shields.sampled``); None = the continuous-time alpha(h).
    """
    lo, hi = bounds if bounds is not None else input_bounds(states, config)
    alpha_values = config.alpha_fn(rows.h) if alpha_values is None else alpha_values
    cons = unicycle_constraints(rows, states, alpha_values)
    if cons.c.shape[0] >= 64:  # worth it where rows are many; a handful cost less to keep
        keep = ~redundant(cons, lo, hi)
        if not keep.all():
            cons = cons.take(keep)
            keys = None if keys is None else keys[keep]
    weights = np.empty(u_reference.shape)
    weights[:, 0], weights[:, 1] = config.H
    return solve_cbf_qp(
        weights,
        u_reference,
        cons,
        lo,
        hi,
        config.solver,
        config.relax_penalty,
        exact_failed=exact_failed,
        memory=memory,
        keys=keys,
    )


def clip_to_limits(states: np.ndarray, u: np.ndarray, config: ShieldConfig, bounds=None) -> np.ndarray:
    """Unicycle inputs (N, 2) clipped to the box of ``input_bounds``: the actuators' limits, no safety."""
    lo, hi = bounds if bounds is not None else input_bounds(states, config)
    return np.minimum(np.maximum(u, lo), hi)  # = np.clip, without its dispatch overhead
