"""QP2 (17): the unicycle CBF-QP on [a, omega] with the robots' real limits."""

from __future__ import annotations

import numpy as np

from .barriers import BarrierRows, unicycle_matrix
from .config import ShieldConfig
from .qp import QPResult, solve_cbf_qp


def input_bounds(states: np.ndarray, config: ShieldConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-robot box (N, 2) each for [a, omega]: |a| <= a_max, |omega| <= omega_max, |v + a dt| <= v_max.

    A robot already faster than v_max (a disturbance pushed it) gets the acceleration limit's
    hardest braking instead of an empty box: a_max has priority over the speed row.
    """
    v = states[:, 2]
    a_lo = np.maximum(-config.a_max, (-config.v_max - v) / config.dt)
    a_hi = np.minimum(config.a_max, (config.v_max - v) / config.dt)
    a_hi = np.maximum(a_hi, -config.a_max)
    a_lo = np.minimum(a_lo, config.a_max)
    a_lo, a_hi = np.minimum(a_lo, a_hi), np.maximum(a_lo, a_hi)
    w = np.full_like(v, config.omega_max)
    return np.stack([a_lo, -w], axis=1), np.stack([a_hi, w], axis=1)


def braking_input(states: np.ndarray, config: ShieldConfig) -> np.ndarray:
    """Last rung of the ladder: brake as hard as the limits allow towards v = 0, no turning (N, 2)."""
    lo, hi = input_bounds(states, config)
    a = np.clip(-states[:, 2] / config.dt, lo[:, 0], hi[:, 0])
    return np.stack([a, np.zeros_like(a)], axis=1)


def unicycle_qp(rows: BarrierRows, states: np.ndarray, u_reference: np.ndarray, config: ShieldConfig) -> QPResult:
    """min sum_i (u_i - u_FL_i)^T H (u_i - u_FL_i)  s.t. the CBF rows with dynamics (11) and the box."""
    n = states.shape[0]
    A = unicycle_matrix(rows, states)
    c = rows.drift + config.alpha_fn(rows.h)
    lo, hi = input_bounds(states, config)
    weights = np.tile(np.asarray(config.H, dtype=float), n)
    return solve_cbf_qp(weights, u_reference.ravel(), A, c, lo.ravel(), hi.ravel(), config.solver, config.relax_penalty)


def clip_to_limits(states: np.ndarray, u: np.ndarray, config: ShieldConfig) -> np.ndarray:
    """Unicycle inputs (N, 2) clipped to the box of ``input_bounds``: the actuators' limits, no safety."""
    lo, hi = input_bounds(states, config)
    return np.clip(u, lo, hi)
