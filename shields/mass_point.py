"""QP1 (16): the centralized mass-point CBF-QP on Cartesian accelerations.

``ShieldConfig.qp1_bounds`` picks what QP1 may ask of a robot. The paper's QP1 ("none") has no
input bound, so a command far beyond what the robots can do violates rows at every distance and
the active set grows with the command's size. "reachable" bounds QP1 by what robot k can realise
under (11): p_ddot_k = a e_k + v_k omega e_k_perp with |a| <= a_max, |omega| <= omega_max, i.e. the
rectangle |y_0| <= a_max, |y_1| <= max(omega_max |v_k|, a_max) in the robot's heading frame
y = [e_k . p_ddot, e_k_perp . p_ddot]. (The floor a_max on the lateral side: a slow robot turns on
the spot, (18)-(19), and so reaches a_max in any direction within a fraction of a second.) QP1 is
then posed in the heading-frame variables y, where the rectangle is a box: the rotation is
orthogonal, so the cost stays |y - y_NC|^2 and each row c + tau n . (u_i - u_j) >= 0 becomes
c + tau (R_i^T n) . y_i - tau (R_j^T n) . y_j >= 0. Where no row binds, QP1's answer is the
nominal clipped into the rectangle, the same per-component saturation QP2's box applies to FL's
output. "scaled" instead scales the nominal towards 0 into the rectangle (direction kept) and keeps
QP1 unbounded.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from ._compile import jit, registers_warm_up
from .barriers import BarrierRows, PairConstraints, double_integrator_constraints, unicycle_constraints
from .config import ShieldConfig
from .qp import CBFQP, QPResult
from .workspace import Workspace


def reachable_half_widths(states: np.ndarray, config: ShieldConfig) -> np.ndarray:
    """Half-widths (N, 2) of each robot's reachable rectangle in its heading frame [m/s^2]:
    [a_max, max(omega_max |v|, a_max)]."""
    return _half_widths(states, config.a_max, config.omega_max)


@jit
def _lateral_half(v, a_max, omega_max):
    """The rectangle's lateral half-width max(omega_max |v|, a_max) for a robot of speed v."""
    return max(omega_max * abs(v), a_max)


@jit
def _rotated(c, s, x, y):
    """(x, y) rotated by the angle of (cos, sin) = (c, s)."""
    return c * x - s * y, s * x + c * y


@jit
def _half_widths(states, a_max, omega_max):
    out = np.empty((states.shape[0], 2))
    for k in range(states.shape[0]):
        out[k, 0] = a_max
        out[k, 1] = _lateral_half(states[k, 2], a_max, omega_max)
    return out


@jit
def _rotate(states, u, sign):
    """Each u_k (N, 2) rotated by sign * phi_k: +1 maps heading-frame vectors to the world, -1 back."""
    out = np.empty((states.shape[0], 2))
    for k in range(states.shape[0]):
        out[k, 0], out[k, 1] = _rotated(math.cos(states[k, 3]), sign * math.sin(states[k, 3]), u[k, 0], u[k, 1])
    return out


def to_heading_frame(states: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Cartesian vectors u (N, 2) as [e_k . u_k, e_k_perp . u_k] (N, 2), e_k = (cos phi_k, sin phi_k)."""
    return _rotate(states, u, -1.0)


def to_world_frame(states: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The inverse of ``to_heading_frame``: y (N, 2) [along e_k, along e_k_perp] -> Cartesian (N, 2)."""
    return _rotate(states, y, 1.0)


@jit
def _heading_frame_problem(states, u, a_max, omega_max):
    """QP1 "reachable"'s robots in one pass: the nominal u in each robot's heading frame y (N, 2)
    (``to_heading_frame``), the rectangle's half-widths (N, 2) (``reachable_half_widths``) and y clipped into it
    (N, 2). Its rows' heading-frame coefficients gain [n . e_k, n . e_k_perp] are ``unicycle_constraints`` at
    unit speed."""
    n = states.shape[0]
    y, half, start = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2))
    for k in range(n):
        c, s = math.cos(states[k, 3]), math.sin(states[k, 3])
        y[k, 0], y[k, 1] = _rotated(c, -s, u[k, 0], u[k, 1])
        half[k, 0], half[k, 1] = a_max, _lateral_half(states[k, 2], a_max, omega_max)
        for d in range(2):
            start[k, d] = min(max(y[k, d], -half[k, d]), half[k, d])
    return y, half, start


def scale_into(y: np.ndarray, half: np.ndarray) -> np.ndarray:
    """y (N, 2) scaled towards 0 (direction kept) until |y_k| <= half_k for both components."""
    factor = np.minimum(1.0, (half / np.maximum(np.abs(y), 1e-300)).min(axis=1))
    return y * factor[:, None]


class MassPointProblem(NamedTuple):
    """QP1 as posed to its ``qp.CBFQP``: min |x - reference|^2 s.t. the rows and lo <= x <= hi.

    x is the Cartesian acceleration (N, 2) for qp1_bounds "none" and "scaled", the heading-frame
    acceleration y for "reachable"; ``world`` maps a solution x to Cartesian accelerations.
    """

    cons: PairConstraints
    reference: np.ndarray  # (N, 2)
    lo: np.ndarray  # (N, 2)
    hi: np.ndarray  # (N, 2)
    states: np.ndarray | None  # (N, 4), set when x is in the heading frame
    start: np.ndarray  # (N, 2) the reference clipped into the box: QP1's answer when it satisfies every row

    def world(self, x: np.ndarray) -> np.ndarray:
        return x if self.states is None else to_world_frame(self.states, x)


@lru_cache(maxsize=64)
def _unbounded(n: int) -> tuple[np.ndarray, np.ndarray]:
    """QP1's infinite bounds (N, 2) for the unbounded variants: shared between calls and never written (left
    writeable so the kernels see one array type)."""
    return np.full((n, 2), -np.inf), np.full((n, 2), np.inf)


def mass_point_problem(
    rows: BarrierRows,
    u_nominal: np.ndarray,
    config: ShieldConfig,
    states: np.ndarray | None = None,
    alpha_values: np.ndarray | None = None,
    work: Workspace | None = None,
) -> MassPointProblem:
    """QP1 (16) of ``rows`` for the nominal (N, 2) under ``config.qp1_bounds`` (module docstring).

    ``alpha_values`` (M,): each row's input-free term besides the drift (the shield passes the sampled-data
    term of ``shields.sampled``); None = the continuous-time alpha(h). ``work``: the layer's ``Workspace``, which
    then holds the rows' arrays (until its next call).
    """
    alpha_h = config.alpha_fn(rows.h) if alpha_values is None else alpha_values
    if config.qp1_bounds == "none":
        lo, hi = _unbounded(u_nominal.shape[0])
        cons = double_integrator_constraints(rows, alpha_h, work)
        return MassPointProblem(cons, u_nominal, lo, hi, None, u_nominal)
    if states is None:
        raise ValueError(f"qp1_bounds={config.qp1_bounds!r} needs the robots' states")
    if config.qp1_bounds == "scaled":
        half = reachable_half_widths(states, config)
        lo, hi = _unbounded(u_nominal.shape[0])
        reference = to_world_frame(states, scale_into(to_heading_frame(states, u_nominal), half))
        return MassPointProblem(double_integrator_constraints(rows, alpha_h, work), reference, lo, hi, None, reference)
    y, half, start = _heading_frame_problem(states, u_nominal, config.a_max, config.omega_max)
    cons = unicycle_constraints(rows, states, alpha_h, work, unit_speed=True)
    return MassPointProblem(cons, y, -half, half, states, start)


class MassPointQP:
    """QP1 (16) as a layer: poses the problem of ``mass_point_problem``, solves it with its own ``qp.CBFQP``
    (which keeps QP1's active set) and maps the answer to Cartesian accelerations.

    Its last rung passes the nominal on: when the ladder fails, the result's x is ``u_nominal`` and its
    status "failed" (QP2 still enforces safety).
    """

    def __init__(self, config: ShieldConfig, warm_start: bool | None = None) -> None:
        self.config = config
        remember = config.warm_start if warm_start is None else warm_start
        bounded = config.qp1_bounds == "reachable"  # the only variant with a finite box to cull rows against
        self.qp = CBFQP((1.0, 1.0), config.solver, config.relax_penalty, remember, cull=bounded)
        self.work = Workspace()  # the rows' arrays, reused from call to call

    def reset(self) -> None:
        self.qp.reset()

    def solve(self, rows: BarrierRows, states, u_nominal, alpha_values, keys=None) -> QPResult:
        """QP1 on ``rows`` for the nominal (N, 2); ``alpha_values`` as in ``mass_point_problem``; ``keys``: the
        rows' ``qp.row_keys`` when the caller has them."""
        problem = mass_point_problem(rows, u_nominal, self.config, states, alpha_values, self.work)
        keys = self.qp.keys_for(rows, states.shape[0]) if keys is None else keys
        args = (problem.cons, problem.reference, problem.lo, problem.hi, problem.start, keys)
        result = self.qp.solve(*args, unsafe=rows.unsafe)
        if result.x is None:
            return QPResult(u_nominal, "failed", result.max_slack)
        if problem.states is None:  # x is already the Cartesian acceleration
            return result
        return QPResult(problem.world(result.x), result.status, result.max_slack)


def mass_point_qp(rows: BarrierRows, u_nominal, config: ShieldConfig, states=None, alpha_values=None) -> QPResult:
    """One cold QP1 call (``MassPointQP``): min sum_i |u_i - u_NC_i|^2 s.t. h_dot_ij + alpha(h_ij) >= 0 for every
    row (16), with the bound of ``config.qp1_bounds`` (``states`` (N, 4) needed unless it is "none")."""
    alpha_values = config.alpha_fn(rows.h) if alpha_values is None else alpha_values
    return MassPointQP(config, warm_start=False).solve(rows, states, u_nominal, alpha_values)


@registers_warm_up
def _warm_up() -> None:
    states = np.array([[0.0, 0.0, 0.5, 0.0], [1.0, 0.0, 0.02, 3.0]])
    _heading_frame_problem(states, np.ones((2, 2)), 1.0, 6.0)
    to_world_frame(states, to_heading_frame(states, np.ones((2, 2))))
    _half_widths(states, 1.0, 6.0)
