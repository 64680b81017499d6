"""QP2 (17): the unicycle CBF-QP on [a, omega] with the robots' real limits."""

from __future__ import annotations

import numpy as np

from ._compile import jit, registers_warm_up
from .barriers import BarrierRows, unicycle_constraints
from .config import ShieldConfig
from .linearization import _feedback_linearize
from .qp import CBFQP, QPResult
from .workspace import Workspace


def input_bounds(states: np.ndarray, config: ShieldConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-robot box (N, 2) each for [a, omega]: |a| <= a_max, |omega| <= omega_max, |v + a dt| <= v_max.

    A robot already faster than v_max (a disturbance pushed it) gets the acceleration limit's
    hardest braking instead of an empty box: a_max has priority over the speed row.
    """
    return _input_bounds(states, config.a_max, config.v_max, config.omega_max, config.dt)


@jit
def _input_bounds(states, a_max, v_max, omega_max, dt):
    """``input_bounds`` robot by robot: the box (lo, hi), each (N, 2), of [a, omega]."""
    n = states.shape[0]
    lo = np.empty((n, 2))
    hi = np.empty((n, 2))
    for k in range(n):
        v = states[k, 2]
        a_lo = max(-a_max, (-v_max - v) / dt)
        a_hi = min(a_max, (v_max - v) / dt)
        a_hi = max(a_hi, -a_max)
        a_lo = min(a_lo, a_max)
        lo[k, 0], hi[k, 0] = min(a_lo, a_hi), max(a_lo, a_hi)
        lo[k, 1], hi[k, 1] = -omega_max, omega_max
    return lo, hi


def braking_input(states: np.ndarray, config: ShieldConfig, bounds=None) -> np.ndarray:
    """Last rung of the ladder: brake as hard as the limits allow towards v = 0, no turning (N, 2)."""
    lo, hi = bounds if bounds is not None else input_bounds(states, config)
    a = np.clip(-states[:, 2] / config.dt, lo[:, 0], hi[:, 0])
    return np.column_stack([a, np.zeros_like(a)])


class UnicycleQP:
    """QP2 (17) as a layer: min sum_i (u_i - u_FL_i)^T H (u_i - u_FL_i) s.t. the CBF rows with dynamics (11)
    and the box of ``input_bounds``, solved by its own ``qp.CBFQP`` (which keeps QP2's active set).

    Its last rung is braking: when the ladder fails, the result's x is ``braking_input`` and its status
    "failed", so a call always returns an input.
    """

    def __init__(self, config: ShieldConfig, warm_start: bool | None = None) -> None:
        self.config = config
        remember = config.warm_start if warm_start is None else warm_start
        self.qp = CBFQP(config.H, config.solver, config.relax_penalty, remember, cull=True)
        self.work = Workspace()  # the rows' arrays, reused from call to call

    def reset(self) -> None:
        self.qp.reset()

    def solve(self, rows: BarrierRows, states, u_reference, alpha_values, bounds, keys=None) -> QPResult:
        """QP2 on ``rows`` for the reference [a, omega] (N, 2); ``alpha_values`` (M,): each row's input-free term
        besides the drift (the sampled-data term of ``shields.sampled``); ``bounds``: ``input_bounds``; ``keys``:
        the rows' ``qp.row_keys`` when the caller has them."""
        lo, hi = bounds
        keys = self.qp.keys_for(rows, states.shape[0]) if keys is None else keys
        cons = unicycle_constraints(rows, states, alpha_values, self.work)
        result = self.qp.solve(cons, u_reference, lo, hi, None, keys, unsafe=rows.unsafe)
        if result.x is None:
            return QPResult(braking_input(states, self.config, bounds), "failed", result.max_slack)
        return result


def unicycle_qp(rows: BarrierRows, states, u_reference, config: ShieldConfig, bounds=None, alpha_values=None):
    """One cold QP2 call (``UnicycleQP``); ``alpha_values`` None = the continuous-time alpha(h)."""
    bounds = input_bounds(states, config) if bounds is None else bounds
    alpha_values = config.alpha_fn(rows.h) if alpha_values is None else alpha_values
    return UnicycleQP(config, warm_start=False).solve(rows, states, u_reference, alpha_values, bounds)


def clip_to_limits(states: np.ndarray, u: np.ndarray, config: ShieldConfig, bounds=None) -> np.ndarray:
    """Unicycle inputs (N, 2) clipped to the box of ``input_bounds``: the actuators' limits, no safety."""
    lo, hi = bounds if bounds is not None else input_bounds(states, config)
    return np.minimum(np.maximum(u, lo), hi)  # = np.clip, without its dispatch overhead


def unshielded_input(states: np.ndarray, u_nominal: np.ndarray, config: ShieldConfig, bounds=None) -> np.ndarray:
    """What a robot does without the shield (N, 2): the FL (10), (18)-(19) of its Cartesian command, clipped to
    the box of ``input_bounds``. The info's intervention is measured against it, so plain limit clipping does
    not count as the shield acting."""
    lo, hi = bounds if bounds is not None else input_bounds(states, config)
    c = config
    return _linearized_clip(states, u_nominal, lo, hi, c.singular_speed, c.dt, c.align_gain, c.align_tolerance)


@jit
def _linearized_clip(states, accel, lo, hi, singular_speed, dt, align_gain, align_tolerance):
    """``clip_to_limits(feedback_linearize(...))`` in one pass."""
    u = _feedback_linearize(states, accel, singular_speed, dt, align_gain, align_tolerance)
    for k in range(u.shape[0]):
        for d in range(2):
            u[k, d] = min(max(u[k, d], lo[k, d]), hi[k, d])
    return u


@registers_warm_up
def _warm_up() -> None:
    _linearized_clip(
        np.array([[0.0, 0.0, 0.5, 0.0]]), np.ones((1, 2)), -np.ones((1, 2)), np.ones((1, 2)), 0.05, 0.02, 5.0, 0.1
    )
    _input_bounds(np.array([[0.0, 0.0, 0.5, 0.0]]), 1.0, 1.0, 6.0, 0.02)
