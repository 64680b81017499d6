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

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from . import kernels
from .barriers import BarrierRows, PairConstraints, double_integrator_constraints, unicycle_constraints
from .config import ShieldConfig
from .qp import QPResult, solve_cbf_qp


def reachable_half_widths(states: np.ndarray, config: ShieldConfig) -> np.ndarray:
    """Half-widths (N, 2) of each robot's reachable rectangle in its heading frame [m/s^2]:
    [a_max, max(omega_max |v|, a_max)]."""
    out = np.empty((states.shape[0], 2))
    out[:, 0] = config.a_max
    out[:, 1] = np.maximum(config.omega_max * np.abs(states[:, 2]), config.a_max)
    return out


def to_heading_frame(states: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Cartesian vectors u (N, 2) as [e_k . u_k, e_k_perp . u_k] (N, 2), e_k = (cos phi_k, sin phi_k)."""
    c, s = np.cos(states[:, 3]), np.sin(states[:, 3])
    return np.column_stack((c * u[:, 0] + s * u[:, 1], c * u[:, 1] - s * u[:, 0]))


def to_world_frame(states: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The inverse of ``to_heading_frame``: y (N, 2) [along e_k, along e_k_perp] -> Cartesian (N, 2)."""
    c, s = np.cos(states[:, 3]), np.sin(states[:, 3])
    return np.column_stack((c * y[:, 0] - s * y[:, 1], s * y[:, 0] + c * y[:, 1]))


def scale_into(y: np.ndarray, half: np.ndarray) -> np.ndarray:
    """y (N, 2) scaled towards 0 (direction kept) until |y_k| <= half_k for both components."""
    factor = np.minimum(1.0, (half / np.maximum(np.abs(y), 1e-300)).min(axis=1))
    return y * factor[:, None]


@dataclass(frozen=True)
class MassPointProblem:
    """QP1 as posed to ``qp.solve_cbf_qp``: min |x - reference|^2 s.t. the rows and lo <= x <= hi.

    x is the Cartesian acceleration (N, 2) for qp1_bounds "none" and "scaled", the heading-frame
    acceleration y for "reachable"; ``world`` maps a solution x to Cartesian accelerations.
    """

    cons: PairConstraints
    reference: np.ndarray  # (N, 2)
    lo: np.ndarray  # (N, 2)
    hi: np.ndarray  # (N, 2)
    states: np.ndarray | None  # (N, 4), set when x is in the heading frame

    def world(self, x: np.ndarray) -> np.ndarray:
        if self.states is None:
            return x
        return kernels.heading_to_world(self.states, x) if kernels.ENABLED else to_world_frame(self.states, x)

    @property
    def start(self) -> np.ndarray:
        """The reference clipped into the box: QP1's answer when it satisfies every row (the reference itself
        when QP1 is unbounded)."""
        return self.reference if self.states is None else np.minimum(np.maximum(self.reference, self.lo), self.hi)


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
) -> MassPointProblem:
    """QP1 (16) of ``rows`` for the nominal (N, 2) under ``config.qp1_bounds`` (module docstring).

    ``alpha_values`` (M,): each row's input-free term besides the drift (the shield passes the sampled-data
    term of ``shields.sampled``); None = the continuous-time alpha(h).
    """
    alpha_h = config.alpha_fn(rows.h) if alpha_values is None else alpha_values
    if config.qp1_bounds == "none":
        lo, hi = _unbounded(u_nominal.shape[0])
        return MassPointProblem(double_integrator_constraints(rows, alpha_h), u_nominal, lo, hi, None)
    if states is None:
        raise ValueError(f"qp1_bounds={config.qp1_bounds!r} needs the robots' states")
    if config.qp1_bounds == "reachable" and kernels.ENABLED:  # the same problem, one compiled pass
        a, b, y, half = kernels.reachable_qp1(
            rows.i, rows.j, rows.normal, states, rows.gain, u_nominal, config.a_max, config.omega_max
        )
        return MassPointProblem(PairConstraints(rows.i, rows.j, a, b, rows.drift + alpha_h), y, -half, half, states)
    half = reachable_half_widths(states, config)
    y = to_heading_frame(states, u_nominal)
    if config.qp1_bounds == "scaled":
        lo, hi = _unbounded(u_nominal.shape[0])
        reference = to_world_frame(states, scale_into(y, half))
        return MassPointProblem(double_integrator_constraints(rows, alpha_h), reference, lo, hi, None)
    unit = states.copy()
    unit[:, 2] = 1.0  # unicycle_constraints' coefficients with v = 1 are gain [n . e_k, n . e_k_perp]
    return MassPointProblem(unicycle_constraints(rows, unit, alpha_h), y, -half, half, states)


def mass_point_qp(
    rows: BarrierRows,
    u_nominal: np.ndarray,
    config: ShieldConfig,
    exact_failed=False,
    memory=None,
    keys=None,
    states: np.ndarray | None = None,
    alpha_values: np.ndarray | None = None,
) -> QPResult:
    """min sum_i |u_i - u_NC_i|^2  s.t.  h_dot_ij + alpha(h_ij) >= 0 for every row (16), with the bound of
    ``config.qp1_bounds`` (``states`` (N, 4) needed unless it is "none").

    ``u_nominal`` is (N, 2); the result's ``x`` is the (N, 2) Cartesian acceleration, or None when
    the ladder failed (the caller then passes ``u_nominal`` on: QP2 still enforces safety).
    ``memory``, ``keys``: warm start across calls (``qp.ActiveSetMemory``, ``qp.row_keys`` of ``rows``);
    ``alpha_values``: as in ``mass_point_problem``.
    """
    problem = mass_point_problem(rows, u_nominal, config, states, alpha_values)
    result = solve_cbf_qp(
        np.ones(u_nominal.shape),
        problem.reference,
        problem.cons,
        problem.lo,
        problem.hi,
        config.solver,
        config.relax_penalty,
        exact_failed=exact_failed,
        memory=memory,
        keys=keys,
    )
    if result.x is None:
        return result
    return QPResult(problem.world(result.x), result.status, result.max_slack)
