"""QP backend adapter and the fallback ladder shared by both shield layers.

Every layer solves   min_u 1/2 (u - r)^T W (u - r)   s.t.   A u + c >= 0,   lb <= u <= ub
with W diagonal. The ladder never raises and never returns NaN:

1. ``"optimal"``: the exact QP, solved by the configured backend; a shortcut skips the solver
   when the (clipped) reference already satisfies every row, which is then the exact optimum.
2. ``"relaxed"``: the QP with one non-negative slack per row and the cost ``rho * |s|^2``; it is
   always feasible when lb <= ub and keeps the bounds hard.
3. ``"failed"``: both solves failed (the backend raised, returned nothing or non-finite values);
   the caller applies its own last rung (QP1 passes its reference on, QP2 brakes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import qpsolvers

FEASIBILITY_TOL = 1e-6  # accepted row / bound violation of a returned solution


@dataclass(frozen=True)
class QPResult:
    """Outcome of one rung of the ladder."""

    x: np.ndarray | None  # (n,) solution, None when status == "failed"
    status: str  # "optimal", "relaxed" or "failed"
    max_slack: float  # largest row relaxation used [row units], 0 when optimal


def _daqp_solve(P, q, G, h, lb, ub) -> np.ndarray | None:
    """daqp's native call, as qpsolvers makes it, without its per-call problem checks (~2x faster here)."""
    import daqp

    m = h.shape[0]
    upper = np.concatenate((np.minimum(ub, 1e30), h))  # daqp's infinity is 1e30
    lower = np.concatenate((np.maximum(lb, -1e30), np.full(m, -1e30)))
    x, _, exitflag, _ = daqp.solve(P, q, G, upper, lower, np.zeros(q.shape[0] + m, dtype=np.intc))
    return x if exitflag > 0 else None


def backend_solve(P, q, G, h, lb, ub, solver: str) -> np.ndarray | None:
    """One call to a qpsolvers backend: the solution, or None when it did not report success."""
    if solver == "daqp":
        try:
            x = _daqp_solve(P, q, G, h, lb, ub)
        except Exception:  # any backend failure is a rung of the ladder, never a crash
            return None
        ok = isinstance(x, np.ndarray) and x.shape == q.shape and np.isfinite(x).all()
        return x if ok else None
    # an unbounded side is passed as None: not every backend accepts infinite bounds
    lb = None if np.all(np.isneginf(lb)) else lb
    ub = None if np.all(np.isposinf(ub)) else ub
    if solver not in qpsolvers.dense_solvers:  # a sparse-only backend: hand it CSC, no conversion warning
        from scipy.sparse import csc_matrix

        P, G = csc_matrix(P), csc_matrix(G)
    problem = qpsolvers.Problem(P, q, G, h, lb=lb, ub=ub)
    try:
        solution = qpsolvers.solve_problem(problem, solver=solver)
    except Exception:  # any backend failure is a rung of the ladder, never a crash
        return None
    if solution is None or not solution.found or solution.x is None:
        return None
    x = np.asarray(solution.x, dtype=float)
    if x.shape != q.shape or not np.all(np.isfinite(x)):
        return None
    return x


def _violation(x, A, c, lb, ub) -> float:
    """Largest row or bound violation of x (0 when feasible)."""
    worst_row = -(A @ x + c).min() if A.shape[0] else 0.0
    return max(0.0, float(worst_row), float((lb - x).max()), float((x - ub).max()))


def solve_cbf_qp(weights, reference, A, c, lb, ub, solver: str, relax_penalty: float) -> QPResult:
    """Run the ladder for one QP; shapes: weights, reference, lb, ub (n,), A (m, n), c (m,)."""
    start = np.clip(reference, lb, ub)  # optimum of the box-only problem, W being diagonal
    if A.shape[0] == 0 or np.all(A @ start + c >= 0.0):
        return QPResult(start, "optimal", 0.0)
    P = np.diag(weights)  # small; a dense active-set solve needs it dense anyway
    q = -weights * reference
    x = backend_solve(P, q, -A, c, lb, ub, solver)
    if x is not None and _violation(x, A, c, lb, ub) <= FEASIBILITY_TOL * (1 + np.abs(c).max()):
        return QPResult(np.clip(x, lb, ub), "optimal", 0.0)
    n, m = reference.shape[0], A.shape[0]
    P_relaxed = np.diag(np.concatenate([weights, np.full(m, relax_penalty)]))
    q_relaxed = np.concatenate([q, np.zeros(m)])
    G_relaxed = np.hstack([-A, -np.eye(m)])  # -A u - s <= c
    lb_relaxed = np.concatenate([lb, np.zeros(m)])
    ub_relaxed = np.concatenate([ub, np.full(m, np.inf)])
    xs = backend_solve(P_relaxed, q_relaxed, G_relaxed, c, lb_relaxed, ub_relaxed, solver)
    if xs is None:
        return QPResult(None, "failed", float("inf"))
    u = np.clip(xs[:n], lb, ub)
    slack = np.maximum(-(A @ u + c), 0.0)
    return QPResult(u, "relaxed", float(slack.max(initial=0.0)))
