"""The QP backends one CBF-QP layer calls: daqp natively, every other qpsolvers backend through qpsolvers.

``backend_solve`` is one call that never raises; ``solve_matrix`` poses a layer's QP (or its relaxation)
as matrices for it and checks the answer with ``violation``, the one acceptance test (compiled for the
dense daqp rung as ``qp.dense.max_violation``).
"""

from __future__ import annotations

import numpy as np
import qpsolvers

from .._compile import jit, registers_warm_up

FEASIBILITY_TOL = 1e-6  # accepted violation of a returned solution, row r's relative to 1 + |c_r| (``violation``)
# solver="auto": a restricted QP with more rows x variables than this goes to LARGE_SOLVER with CSC
# matrices, smaller ones to daqp dense (measured crossover: ~40 robots, ~800 rows; README, "Speed")
AUTO_SPARSE_ABOVE = 60_000
AUTO_SPARSE_ABOVE_WARM = 200_000  # the same for warm-started daqp (N = 100 crossings: median 7.4 -> 5.2 ms)
# ... unless its guess holds more active rows and bounds than this: daqp's work grows with the active set's size
# cubed, piqp's does not (crossings once the robots meet, 200-400 variables: warm daqp 6-45 ms, piqp 2-8 ms with
# 197-395 active; with 61-107 active daqp 0.5-1 ms, piqp 1.1-1.2 ms)
WARM_ACTIVE_SPARSE_ABOVE = 150
# the backend "auto" sends large QPs to, with CSC matrices: piqp (sparse proximal interior point)
# when installed, measured 5-10x faster than clarabel on 200-robot QP1s (README, "Speed"); else clarabel
LARGE_SOLVER = "piqp" if "piqp" in qpsolvers.available_solvers else "clarabel"
DAQP_INFINITY = 1e30  # daqp's infinity: bounds beyond it are clamped to it
DAQP_ACTIVE_UPPER, DAQP_ACTIVE_LOWER = 1, 3  # daqp's sense flags: ACTIVE, ACTIVE | LOWER


def daqp_solve(P, q, G, h, lb, ub) -> np.ndarray | None:
    """daqp's native call, as qpsolvers makes it, without its per-call problem checks (~2x faster here)."""
    import daqp

    n, m = q.shape[0], h.shape[0]
    upper = np.empty(n + m)
    lower = np.full(n + m, -DAQP_INFINITY)
    np.minimum(ub, DAQP_INFINITY, out=upper[:n])
    np.maximum(lb, -DAQP_INFINITY, out=lower[:n])
    upper[n:] = h
    x, _, exitflag, _ = daqp.solve(P, q, G, upper, lower, np.zeros(n + m, dtype=np.intc))  # daqp writes it
    return x if exitflag > 0 else None


def piqp_pairs(i, j, a, b, c, w, r, lo, hi, penalty: float | None = None) -> np.ndarray | None:
    """The layer's QP on rows in pair form over K robots (local indices i, j; flat w, r, lo, hi (2K,)), through
    piqp's sparse solver directly, its matrices built by a kernel (``barriers.pair_csc``) rather than through
    qpsolvers and scipy's conversions (0.93x the N = 1000 crossing's call once the robots meet, paired on the same
    states, the same answers; session 13). min 1/2 (x - r)^T diag(w) (x - r) s.t. c + a . x_i + b . x_j >= 0,
    lo <= x <= hi; with ``penalty`` the relaxed rung's slack form (``solve_matrix``'s). Returns the inputs' flat
    answer when piqp reports the problem solved, else None: the caller applies the acceptance test."""
    import piqp
    from scipy.sparse import csc_matrix

    from ..barriers import pair_csc

    n, m = w.shape[0], c.shape[0]
    slack = 0.0 if penalty is None else -1.0
    data, rows, cols = pair_csc(i, j, a, b, -1.0, n // 2, slack)
    size = n if penalty is None else n + m
    G = csc_matrix((data, rows, cols), shape=(m, size))
    diagonal, q = w, -w * r
    if penalty is not None:
        # the cost divided by sqrt(rho): the same optimum, the inputs' weights w / sqrt(rho) and the slacks'
        # sqrt(rho) on either side of 1. On a decentralized round 3 among 2,000 obstacles (1,000 robots, 18,588 slack
        # rows, rho = 1e6) piqp took 261 iterations on the cost as it stands (past its default cap of 250: the rung
        # failed, and finite Newton took 46 s) and 33 on this one, to the same objective; divided by rho, 31, but
        # with its inputs' weights at 1e-6 piqp's answers came 4e-7 (relative) above the optimum (session 17)
        scale = 1.0 / np.sqrt(penalty)
        diagonal = np.concatenate((w * scale, np.full(m, penalty * scale)))
        q = np.concatenate((q * scale, np.zeros(m)))
        lo, hi = np.concatenate((lo, np.zeros(m))), np.concatenate((hi, np.full(m, np.inf)))
    index = np.arange(size + 1, dtype=np.int32)
    P = csc_matrix((np.asarray(diagonal, dtype=float), index[:-1], index), shape=(size, size))
    try:
        solver = piqp.SparseSolver()
        solver.settings.verbose = False
        solver.setup(P, q, None, None, G, None, c, lo, hi)
        solved = solver.solve() == piqp.PIQP_SOLVED
        x = np.asarray(solver.result.x, dtype=float)
    except Exception:  # any backend failure is a rung of the ladder, never a crash
        return None
    return x[:n] if solved and x.shape == (size,) and np.isfinite(x).all() else None


def backend_solve(P, q, G, h, lb, ub, solver: str) -> np.ndarray | None:
    """One call to a qpsolvers backend: the solution, or None when it did not report success."""
    if solver == "daqp":
        try:
            x = daqp_solve(P, q, G, h, lb, ub)
        except Exception:  # any backend failure is a rung of the ladder, never a crash
            return None
        ok = isinstance(x, np.ndarray) and x.shape == q.shape and np.isfinite(x).all()
        return x if ok else None
    # an unbounded side is passed as None: not every backend accepts infinite bounds
    lb = None if np.all(np.isneginf(lb)) else lb
    ub = None if np.all(np.isposinf(ub)) else ub
    if solver not in qpsolvers.dense_solvers:  # a sparse-only backend: hand it CSC, no conversion warning
        from scipy.sparse import csc_matrix, issparse

        P, G = (M if issparse(M) else csc_matrix(M) for M in (P, G))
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


@jit
def scaled_violation(rows, c, x, lb, ub):
    """The one acceptance test of a QP answer: the largest scaled row or bound violation of x, 0 when feasible.

    rows (M,) are the row values c + A x at x (2N,). Each row is measured against its own size,
    -rows_r / (1 + |c_r|), and each finite bound against 1 + |bound|: one row with a huge c (two robots
    almost on top of each other) must not loosen the test of every other row.
    """
    worst = 0.0
    for r in range(rows.shape[0]):
        worst = max(worst, -rows[r] / (1.0 + abs(c[r])))
    for k in range(x.shape[0]):
        if np.isfinite(lb[k]):
            worst = max(worst, (lb[k] - x[k]) / (1.0 + abs(lb[k])))
        if np.isfinite(ub[k]):
            worst = max(worst, (x[k] - ub[k]) / (1.0 + abs(ub[k])))
    return worst


def violation(x, A, c, lb, ub) -> float:
    """``scaled_violation`` of x for rows given as a matrix A (M, 2N), dense or sparse."""
    return scaled_violation(np.asarray(A @ x, dtype=float) + c, c, x, lb, ub)


def choose_solver(solver: str, n_rows: int, n_vars: int, warm: bool = False, active: int = 0) -> str:
    """The backend for one restricted QP: ``solver`` itself, or by size when it is "auto".

    ``warm``: daqp will be warm-started (constraint generation with kernels), which moves the
    measured crossover to ``LARGE_SOLVER`` up to ``AUTO_SPARSE_ABOVE_WARM``, for a guess of at most
    ``WARM_ACTIVE_SPARSE_ABOVE`` ``active`` rows and bounds.
    """
    if solver != "auto":
        return solver
    if warm and active > WARM_ACTIVE_SPARSE_ABOVE:
        return LARGE_SOLVER
    return LARGE_SOLVER if n_rows * n_vars > (AUTO_SPARSE_ABOVE_WARM if warm else AUTO_SPARSE_ABOVE) else "daqp"


def solve_matrix(A, c, w, r, lo, hi, solver: str, relax_penalty: float | None) -> np.ndarray | None:
    """Solve min 1/2 (x - r)^T diag(w) (x - r) s.t. A x + c >= 0, lo <= x <= hi; flat x or None.

    With ``relax_penalty`` each row gets a slack s >= 0 (A x + c + s >= 0) costing rho |s|^2.
    """
    from scipy import sparse

    use_sparse = sparse.issparse(A)
    n, m = w.shape[0], c.shape[0]
    if relax_penalty is None:
        P = sparse.diags(w, format="csc") if use_sparse else np.diag(w)
        x = backend_solve(P, -w * r, -A, c, lo, hi, solver)
        if x is None or violation(x, A, c, lo, hi) > FEASIBILITY_TOL:
            return None
        return np.clip(x, lo, hi)
    diag = np.concatenate((w, np.full(m, relax_penalty)))
    q = np.concatenate((-w * r, np.zeros(m)))
    if use_sparse:
        P = sparse.diags(diag, format="csc")
        G = sparse.hstack((-A, -sparse.identity(m)), format="csc")
    else:
        P = np.diag(diag)
        G = np.hstack((-A, -np.eye(m)))
    xs = backend_solve(P, q, G, c, np.concatenate((lo, np.zeros(m))), np.concatenate((hi, np.full(m, np.inf))), solver)
    return None if xs is None else np.clip(xs[:n], lo, hi)


@registers_warm_up
def _warm_up() -> None:
    one = np.ones(2)
    scaled_violation(one, one, one, -one, one)
