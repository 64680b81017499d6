"""QP backend adapter, constraint generation and the fallback ladder shared by both shield layers.

Every layer solves, over the swarm's inputs u (N, 2),
    min_u 1/2 sum_k (u_k - r_k)^T W_k (u_k - r_k)
    s.t.  c_m + a_m . u_{i_m} + b_m . u_{j_m} >= 0   for every pair row m,   lb <= u <= ub
with W diagonal. Rows are kept in this pair form (``PairConstraints``), never as a dense
M x 2N matrix: only the rows that bind are put into the backend's QP. Starting from the rows the
clipped reference violates (every row for a small swarm), the QP is solved, all rows are checked,
the violated ones are added and the QP is solved again, until nothing is violated. The last
solution is then optimal for the full problem: it is optimal for a relaxation of it and feasible.
Robots that appear in no added row keep their clipped reference, which is their optimum.

The ladder never raises and never returns NaN:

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

from . import kernels
from .barriers import PairConstraints

FEASIBILITY_TOL = 1e-6  # accepted violation of a returned solution, row r's relative to 1 + |c_r| (``_violation``)
# solver="auto": a restricted QP with more rows x variables than this goes to LARGE_SOLVER with CSC
# matrices, smaller ones to daqp dense (measured crossover: ~40 robots, ~800 rows; README, "Speed")
AUTO_SPARSE_ABOVE = 60_000
AUTO_SPARSE_ABOVE_WARM = 200_000  # the same for warm-started daqp (N = 100 crossings: median 7.4 -> 5.2 ms)
# with a remembered active set (ActiveSetMemory), a QP with fewer rows x robots than this is solved with
# every row in one warm-started daqp call instead of by constraint generation (measured on antipodal
# rollouts, median call: N = 20 (190 rows) 236 -> 176 us; N = 30 (435 rows) 330 -> 359 us, so not there)
WARM_ALL_ROWS_BELOW = 8_000
# corrections of a remembered active set that fails its KKT test before daqp is asked (kernels.certify);
# measured on the N = 20 control-loop windows, median call: 0 -> 98 us, 1 -> 69, 2 -> 65, 3 -> 66
CERTIFY_REPAIRS = 2
GUESS_PER_ROBOT = 2  # rows per robot in the first round's guessed active set (0: cold start)
GROUP_ROBOTS = 64  # robots per daqp call when independent clusters are packed together
# the backend "auto" sends large QPs to, with CSC matrices: piqp (sparse proximal interior point)
# when installed, measured 5-10x faster than clarabel on 200-robot QP1s (README, "Speed"); else clarabel
LARGE_SOLVER = "piqp" if "piqp" in qpsolvers.available_solvers else "clarabel"
_MAX_ROUNDS = 30  # constraint-generation rounds before falling back to every row at once


@dataclass(frozen=True)
class QPResult:
    """Outcome of one rung of the ladder."""

    x: np.ndarray | None  # (N, 2) solution, None when status == "failed"
    status: str  # "optimal", "relaxed" or "failed"
    max_slack: float  # largest row relaxation used [row units], 0 when optimal


def _daqp_solve(P, q, G, h, lb, ub) -> np.ndarray | None:
    """daqp's native call, as qpsolvers makes it, without its per-call problem checks (~2x faster here)."""
    import daqp

    n, m = q.shape[0], h.shape[0]
    upper = np.empty(n + m)
    lower = np.full(n + m, -1e30)  # daqp's infinity is 1e30
    np.minimum(ub, 1e30, out=upper[:n])
    np.maximum(lb, -1e30, out=lower[:n])
    upper[n:] = h
    x, _, exitflag, _ = daqp.solve(P, q, G, upper, lower, np.zeros(n + m, dtype=np.intc))  # daqp writes it
    return x if exitflag > 0 else None


_DAQP_ACTIVE_UPPER, _DAQP_ACTIVE_LOWER = 1, 3  # daqp's sense flags: ACTIVE, ACTIVE | LOWER


def _daqp_dense(i, j, a, b, c, w, r, lo, hi, n: int, sense=None):
    """The exact rung through daqp for rows (i, j, a, b, c) over n robots: flat x and multipliers, or None.

    The problem is built and the answer checked by kernels; it solves what ``_solve_matrix(A, c, w,
    r, lo, hi, "daqp", None)`` solves, with the same acceptance test, and returns x clipped to the
    box. ``sense`` (bounds, then rows) warm-starts daqp from a guess of the active set.
    """
    import daqp

    H, f, A, upper, lower = kernels.daqp_dense(i, j, a, b, c, w, r, lo, hi, n, 1e30)
    warm = sense is not None and bool(sense.any())
    for guess in (sense, None) if warm else (None,):  # a failed warm start is retried cold
        if guess is None:
            guess = np.zeros(upper.shape[0], dtype=np.intc)  # daqp writes it
        try:
            x, _, exitflag, info = daqp.solve(H, f, A, upper, lower, guess)
        except Exception:  # any backend failure is a rung of the ladder, never a crash
            continue
        if exitflag <= 0 or not isinstance(x, np.ndarray) or x.shape != f.shape:
            continue
        ok, x = kernels.accept(i, j, a, b, c, x, lo, hi, FEASIBILITY_TOL)
        if ok:
            return x, info.get("lam") if isinstance(info, dict) else None
    return None, None


def row_keys(i: np.ndarray, j: np.ndarray, n: int) -> np.ndarray:
    """A key per row (M,) that names the same row in every call on the same swarm.

    i N + j for the robot pair (i, j); N^2 + k for the k-th obstacle row. Obstacle rows follow the
    pairs, every robot against every obstacle in a fixed order, so k names the same (robot,
    obstacle) in every call with the same N and obstacles.
    """
    if kernels.ENABLED:
        return kernels.row_keys(i, j, n)
    obstacle = j < 0
    keys = i.astype(np.int64) * n + j
    keys[obstacle] = n * n + np.arange(int(obstacle.sum()))
    return keys


class ActiveSetMemory:
    """One layer's active set from its last exact daqp solve, kept to warm-start the next call.

    A control loop poses nearly the same QP at consecutive steps, so the rows and bounds that
    held with equality at the last optimum are a near-exact guess of the next optimum's. Rows are
    matched by ``row_keys``, so a row that left or joined the neighbour set is simply not
    guessed. The guess only seeds daqp's working set: daqp drops a wrong guess, a failed warm
    solve is retried cold, and the answer is the same QP optimum a cold start returns.
    """

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        self.n = -1  # swarm size of the stored set; -1: nothing stored
        self.keys = np.zeros(0, dtype=np.int64)  # sorted keys of the active rows
        self.flags = np.zeros(0, dtype=np.intc)  # their daqp sense flags
        self.bounds = np.zeros(0, dtype=np.intc)  # (2N,) sense flags of the input bounds

    def recall(self, keys: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Sense flags (rows (M,), bounds (2N,)) of the rows ``keys`` for a swarm of n robots, or None."""
        if self.n != n:
            return None
        if kernels.ENABLED:
            rows = kernels.recall_flags(keys, self.keys, self.flags)
        else:
            pos = np.minimum(np.searchsorted(self.keys, keys), max(self.keys.shape[0] - 1, 0))
            hit = self.keys[pos] == keys if self.keys.shape[0] else np.zeros(keys.shape[0], dtype=bool)
            rows = np.where(hit, self.flags[pos] if self.keys.shape[0] else 0, 0)
        return rows.astype(np.intc, copy=False), self.bounds.copy()

    def store(self, keys: np.ndarray, n: int, rows: np.ndarray, bounds: np.ndarray) -> None:
        """Keep the flags ``rows`` (M,) of the rows ``keys`` and ``bounds`` (2N,) of a solve on n robots."""
        if kernels.ENABLED:
            self.keys, self.flags = kernels.active_keys(keys, rows)
        else:
            active = np.flatnonzero(rows)
            order = np.argsort(keys[active])
            self.keys, self.flags = keys[active][order], rows[active][order].astype(np.intc)
        self.n, self.bounds = n, np.array(bounds, dtype=np.intc)


def dense_when_warm(memory: ActiveSetMemory | None, m: int, n: int) -> bool:
    """Whether a QP of m rows over n robots that ``memory`` remembers is solved with every row in one
    warm-started daqp call (fewer rows x robots than ``WARM_ALL_ROWS_BELOW``) instead of by generation."""
    return memory is not None and memory.n == n and memory.keys.shape[0] > 0 and m * n < WARM_ALL_ROWS_BELOW


def daqp_remembered(i, j, a, b, c, w, r, lo, hi, n: int, memory: ActiveSetMemory | None, keys):
    """``_daqp_dense`` over every row, warm-started from ``memory`` (when given), which then holds
    this solve's active set (or nothing, when the solve failed). Returns flat x or None.

    Before daqp, ``kernels.certify`` tests whether the remembered active set is still the optimum's
    (the KKT conditions of the QP with those rows and bounds held with equality), correcting it up
    to ``CERTIFY_REPAIRS`` times: consecutive control steps mostly keep it or change it by a row or
    a bound, and each test costs about 9 us where daqp's set-up of the dense problem costs some 30
    (N = 20, 190 rows). Only a set that passes is used; anything else goes to daqp.
    """
    if memory is None:
        return _daqp_dense(i, j, a, b, c, w, r, lo, hi, n)[0]
    recalled = memory.recall(keys, n)
    if recalled is not None and kernels.ENABLED:  # the remembered set is often still exact: test it first
        ok, x, flags, bounds = kernels.certify(
            i, j, a, b, c, w, r, lo, hi, recalled[0], recalled[1], FEASIBILITY_TOL, CERTIFY_REPAIRS
        )
        if ok:
            memory.store(keys, n, flags, bounds)
            return x
    sense = None if recalled is None else np.concatenate((recalled[1], recalled[0]))
    x, lam = _daqp_dense(i, j, a, b, c, w, r, lo, hi, n, sense)
    if x is not None and lam is not None and lam.shape[0] == 2 * n + c.shape[0]:
        memory.store(keys, n, _WarmStart.flags(lam[2 * n :]), _WarmStart.flags(lam[: 2 * n]))
    else:
        memory.clear()
    return x


class _WarmStart:
    """daqp's active set carried across constraint-generation rounds: which rows and bounds held with equality.

    Each round adds rows, so the previous optimum's active set is a near-exact guess for the next
    solve (measured: 1 daqp iteration instead of ~100 at N = 100). It only seeds daqp's working
    set; daqp drops any guess that is wrong, so the answer is the same as a cold start's.
    """

    def __init__(self, m: int, n: int, recalled: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        self.rows = np.zeros(m, dtype=np.intc) if recalled is None else recalled[0].copy()
        self.bounds = np.zeros(2 * n, dtype=np.intc) if recalled is None else recalled[1].copy()
        # a set remembered from the last call is tested (kernels.certify) before daqp, in every round;
        # the first-round guess of a cold start (``guess``) is not: it is rarely the optimum's
        self.remembered = recalled is not None

    def guess(self, cons: PairConstraints, rows: np.ndarray, per_robot: int = GUESS_PER_ROBOT) -> None:
        """Seed the first round: each robot's ``per_robot`` tightest rows (smallest c) taken as active.

        Near robots bind first; measured on the benchmark states (N = 20 antipodal, N = 100
        crossings) this cuts daqp's first solve by about 40% over a cold start.
        """
        c = cons.c[rows]
        chosen = kernels.tightest_rows(cons.i[rows], cons.j[rows], np.argsort(c, kind="stable"), per_robot)
        self.rows[rows[chosen]] = _DAQP_ACTIVE_LOWER

    @staticmethod
    def flags(lam: np.ndarray) -> np.ndarray:
        """daqp's sense flag per multiplier: active at the upper bound (lam > 0), the lower one (lam < 0), or not."""
        if kernels.ENABLED:
            return kernels.sense_flags(lam, _DAQP_ACTIVE_UPPER, _DAQP_ACTIVE_LOWER)
        return np.where(lam < 0, _DAQP_ACTIVE_LOWER, np.where(lam > 0, _DAQP_ACTIVE_UPPER, 0)).astype(np.intc)

    def solve(self, cons: PairConstraints, rows, robots, weights, reference, lb, ub, out) -> bool:
        """The exact QP restricted to ``rows`` and their ``robots``, warm-started; writes out[robots]."""
        position = np.full(out.shape[0], -1)
        position[robots] = np.arange(robots.shape[0])
        j = cons.j[rows]
        i, j = position[cons.i[rows]], np.where(j >= 0, position[np.maximum(j, 0)], -1)
        cols = (2 * robots[:, None] + np.arange(2)).ravel()
        w, r, lo, hi = (v.ravel()[cols] for v in (weights, reference, lb, ub))
        a, b, c = cons.a[rows], cons.b[rows], cons.c[rows]
        if self.remembered and self.rows[rows].any():  # test the guess before daqp, as ``daqp_remembered``
            ok, x, flags, bounds = kernels.certify(
                i, j, a, b, c, w, r, lo, hi, self.rows[rows], self.bounds[cols], FEASIBILITY_TOL, CERTIFY_REPAIRS
            )
            if ok:
                self.bounds[cols], self.rows[rows] = bounds, flags
                out[robots] = x.reshape(-1, 2)
                return True
        sense = np.concatenate((self.bounds[cols], self.rows[rows]))
        x, lam = _daqp_dense(i, j, a, b, c, w, r, lo, hi, robots.shape[0], sense)
        if x is None:
            return False
        if lam is not None and lam.shape[0] == sense.shape[0]:
            self.bounds[cols], self.rows[rows] = self.flags(lam[: cols.shape[0]]), self.flags(lam[cols.shape[0] :])
        out[robots] = x.reshape(-1, 2)
        return True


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


def _violation(x, A, c, lb, ub) -> float:
    """Largest scaled row or bound violation of x, 0 when feasible (``kernels.max_violation``).

    Each row is measured against its own size, -(A x + c)_r / (1 + |c_r|), and each bound against
    1 + |bound|: one row with a huge c (two robots almost on top of each other) must not loosen
    the test of every other row.
    """
    rows = A @ x + c if A.shape[0] else c
    worst = float((-rows / (1 + np.abs(c))).max(initial=0.0))
    with np.errstate(invalid="ignore"):  # an infinite bound never binds: inf / inf -> nan, masked below
        for excess, bound in ((lb - x, lb), (x - ub, ub)):
            finite = np.isfinite(bound)
            if finite.any():
                worst = max(worst, float((excess[finite] / (1 + np.abs(bound[finite]))).max()))
    return max(0.0, worst)


def _robots_of(cons: PairConstraints, rows: np.ndarray) -> np.ndarray:
    j = cons.j[rows]
    return np.unique(np.concatenate((cons.i[rows], j[j >= 0])))


def choose_solver(solver: str, n_rows: int, n_vars: int, warm: bool = False) -> str:
    """The backend for one restricted QP: ``solver`` itself, or by size when it is "auto".

    ``warm``: daqp will be warm-started (constraint generation with kernels), which moves the
    measured crossover to ``LARGE_SOLVER`` up to ``AUTO_SPARSE_ABOVE_WARM``.
    """
    if solver != "auto":
        return solver
    return LARGE_SOLVER if n_rows * n_vars > (AUTO_SPARSE_ABOVE_WARM if warm else AUTO_SPARSE_ABOVE) else "daqp"


def _solve_matrix(A, c, w, r, lo, hi, solver: str, relax_penalty: float | None) -> np.ndarray | None:
    """Solve min 1/2 (x - r)^T diag(w) (x - r) s.t. A x + c >= 0, lo <= x <= hi; flat x or None.

    With ``relax_penalty`` each row gets a slack s >= 0 (A x + c + s >= 0) costing rho |s|^2.
    """
    from scipy import sparse

    use_sparse = sparse.issparse(A)
    n, m = w.shape[0], c.shape[0]
    if relax_penalty is None:
        P = sparse.diags(w, format="csc") if use_sparse else np.diag(w)
        x = backend_solve(P, -w * r, -A, c, lo, hi, solver)
        if x is None or _violation(x, A, c, lo, hi) > FEASIBILITY_TOL:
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


def _solve_rows(cons, rows, weights, reference, lb, ub, start, solver, relax_penalty, robots=None):
    """Solve the QP restricted to ``rows`` and the robots in them (``robots``, when the caller has them);
    the others keep ``start``."""
    robots = _robots_of(cons, rows) if robots is None else robots
    w, r = weights[robots].ravel(), reference[robots].ravel()
    slacks = 0 if relax_penalty is None else rows.shape[0]  # the relaxed rung adds one variable per row
    solver = choose_solver(solver, rows.shape[0], w.shape[0] + slacks)
    large = rows.shape[0] * w.shape[0] > AUTO_SPARSE_ABOVE and solver in qpsolvers.sparse_solvers
    build = cons.dense if solver in qpsolvers.dense_solvers and not large else cons.sparse
    A = build(rows, robots, reference.shape[0])
    x = _solve_matrix(A, cons.c[rows], w, r, lb[robots].ravel(), ub[robots].ravel(), solver, relax_penalty)
    if x is None:
        return None
    u = start.copy()
    u[robots] = x.reshape(-1, 2)
    return u


def components(i: np.ndarray, j: np.ndarray, n: int) -> np.ndarray:
    """Connected-component label (N,) of each robot in the graph whose edges are the robot pairs (i, j).

    scipy's ``connected_components``, or the union-find kernel that gives the same labels: scipy's
    call costs about 0.4 ms at N = 100, mostly building the sparse graph.
    """
    if kernels.ENABLED:
        return kernels.components(i, j, n)
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    pair = j >= 0
    graph = coo_matrix((np.ones(int(pair.sum())), (i[pair], j[pair])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def _clusters(cons: PairConstraints, rows: np.ndarray, fresh: np.ndarray, n: int):
    """The independent sub-QPs among ``rows`` that hold a ``fresh`` row, packed into groups: [(rows, robots)].

    Robots linked by rows form clusters (connected components); the QP separates across them. A
    cluster without a fresh row has the rows it had when it was last solved (clusters only grow,
    by fresh rows), so its answer stands. Clusters are packed into groups of up to
    ``GROUP_ROBOTS`` robots (one daqp call each), a larger cluster is a group of its own.
    """
    i, j = cons.i[rows], cons.j[rows]
    pair = j >= 0
    robots = np.unique(np.concatenate((i, j[pair])))
    if robots.shape[0] <= GROUP_ROBOTS:
        return [(rows, robots)] if fresh.any() else []
    label = components(i, j, n)
    dirty = np.zeros(label.max() + 1, dtype=bool)
    dirty[label[i[fresh]]] = True
    size = np.bincount(label[robots], minlength=dirty.shape[0])
    clusters = np.flatnonzero(dirty)
    group = np.zeros(dirty.shape[0], dtype=np.intp)
    group[clusters] = (np.cumsum(size[clusters]) - 1) // GROUP_ROBOTS  # whole clusters, in order
    row_group = np.where(dirty[label[i]], group[label[i]], -1)
    robot_group = np.where(dirty[label[robots]], group[label[robots]], -1)
    order_rows, order_robots = np.argsort(row_group, kind="stable"), np.argsort(robot_group, kind="stable")
    n_groups = int(group[clusters].max()) + 1 if clusters.shape[0] else 0
    row_cut = np.searchsorted(row_group[order_rows], np.arange(n_groups + 1))
    robot_cut = np.searchsorted(robot_group[order_robots], np.arange(n_groups + 1))
    return [
        (rows[order_rows[row_cut[g] : row_cut[g + 1]]], robots[order_robots[robot_cut[g] : robot_cut[g + 1]]])
        for g in range(n_groups)
        if row_cut[g + 1] > row_cut[g]
    ]


def _generate(cons, weights, reference, lb, ub, start, active, solver, penalty, tol, recalled=None):
    """Constraint generation from the rows ``active``: the full QP's solution (N, 2) or None, and daqp's flags.

    Each round solves the independent clusters that got new rows (warm-started daqp or the
    configured backend), checks every row and adds the violated ones. ``recalled``: sense flags
    (rows, bounds) of the last call's active set (``ActiveSetMemory``); when it holds rows, they
    are the first round and daqp's first guess. The second value is the final ``_WarmStart``
    (None when daqp did not run).
    """
    m, n = cons.c.shape[0], start.shape[0]
    warm = None
    if penalty is None and kernels.ENABLED:
        if recalled is not None and recalled[0].any():
            warm = _WarmStart(m, n, recalled)
            active = warm.rows != 0
        else:
            warm = _WarmStart(m, n)
            if GUESS_PER_ROBOT:
                warm.guess(cons, np.flatnonzero(active))
    u, fresh = start.copy(), active.copy()
    for _ in range(_MAX_ROUNDS):
        rows = np.flatnonzero(active)
        for group_rows, robots in _clusters(cons, rows, fresh[rows], n):
            size = (group_rows.shape[0], 2 * robots.shape[0])
            if warm is not None and choose_solver(solver, *size, warm=True) == "daqp":
                if not warm.solve(cons, group_rows, robots, weights, reference, lb, ub, u):
                    return None, None  # the restricted QP already fails: so does the full one
                continue
            x = _solve_rows(cons, group_rows, weights, reference, lb, ub, start, solver, penalty, robots)
            if x is None:
                return None, None
            u[robots] = x[robots]
        fresh = (cons.residual(u) < -tol) & ~active
        if not fresh.any():
            return u, warm
        active |= fresh
    # constraint generation did not settle: solve with every row
    return _solve_rows(cons, np.arange(m), weights, reference, lb, ub, start, solver, penalty), None


NEWTON_ITERATIONS = 60  # finite Newton steps of the relaxed rung before it gives up (measured: 5-15 suffice)
NEWTON_STEP_TOL = 1e-9  # a Newton step shorter than this (relative to 1 + |u|) ends the relaxed rung: converged
NEWTON_DENSE_ROBOTS = 256  # robots in violated rows up to which a Newton step is one dense box QP, else per cluster


def _line_minimum(x, d, w, r, g, delta, penalty: float) -> float:
    """argmin over t in [0, 1] of f(x + t d), f(x) = 1/2 (x - r)^T W (x - r) + rho/2 sum min(0, g_m)^2 along the
    line (g = A x + c, delta = A d). f' is piecewise linear and nondecreasing: Newton steps on it, each exact on
    the piece it starts from, kept inside a shrinking bracket (bisection when a step leaves it)."""
    base, curve = float(d @ (w * (x - r))), float(d @ (w * d))
    lo, hi, t = 0.0, 1.0, 1.0
    for _ in range(60):
        on = (g + t * delta) < 0.0  # rows violated at t
        gd, dd = g[on] @ delta[on], delta[on] @ delta[on]
        slope = base + t * curve + penalty * float(gd + t * dd)
        if t == 1.0 and slope <= 0.0:
            return 1.0
        lo, hi = (t, hi) if slope < 0.0 else (lo, t)
        second = curve + penalty * float(dd)
        root = t - slope / second if second > 0 else 0.5 * (lo + hi)
        if abs(root - t) <= 1e-15 * (1.0 + t) or hi - lo <= 1e-15:
            return float(np.clip(root, lo, hi))
        t = root if lo < root < hi else 0.5 * (lo + hi)
    return lo


def _box_qp(H, f, lo, hi, start) -> np.ndarray | None:
    """min 1/2 x^T H x + f^T x  s.t.  lo <= x <= hi (H dense positive definite), by daqp, its working set seeded
    with the bounds ``start`` holds (the last Newton step's); None on failure."""
    import daqp

    n = f.shape[0]
    upper, lower = np.minimum(hi, 1e30), np.maximum(lo, -1e30)
    sense = np.where(start <= lo, _DAQP_ACTIVE_LOWER, np.where(start >= hi, _DAQP_ACTIVE_UPPER, 0)).astype(np.intc)
    try:
        x, _, exitflag, _ = daqp.solve(H, f, np.zeros((0, n)), upper, lower, sense)
    except Exception:  # any backend failure is a rung of the ladder, never a crash
        return None
    return x if exitflag > 0 and isinstance(x, np.ndarray) and np.isfinite(x).all() else None


def relaxed_newton(cons: PairConstraints, weights, reference, lb, ub, penalty: float) -> np.ndarray | None:
    """The relaxed rung, min 1/2 sum_k (u_k - r_k)^T W_k (u_k - r_k) + rho/2 |s|^2 s.t. rows + s >= 0, lb <= u <= ub,
    by the finite Newton method on its slack-free form (the optimal slack is s_m = max(0, -row_m(u))):
    f(u) = 1/2 (u - r)^T W (u - r) + rho/2 sum_m min(0, row_m(u))^2, strongly convex and piecewise quadratic.

    Each step fixes the set V of rows violated at u, minimises f's quadratic on that piece over the box
    (H = W + rho A_V^T A_V over the robots in V's rows: one daqp box QP, or one per cluster of robots linked by
    V's rows), and line-searches f exactly from u towards it. It stops when a full step keeps V: the piece's
    box-constrained minimiser is then f's. Variables are the N robots' inputs only, never one slack per row
    (the generic backends failed on 19,315 rows + 19,715 variables: the coincident 200-robot crowd).
    Returns u (N, 2), or None when it does not converge or daqp fails.
    """
    n = reference.shape[0]
    m = cons.c.shape[0]
    w, r, lo, hi = weights.ravel(), reference.ravel(), lb.ravel(), ub.ravel()
    x = np.minimum(np.maximum(r, lo), hi)
    A = cons.sparse(np.arange(m), np.arange(n), n).tocsr()  # (M, 2N)
    g = A @ x + cons.c
    violated = g < 0.0
    for _ in range(NEWTON_ITERATIONS):
        rows = np.flatnonzero(violated)
        target = np.minimum(np.maximum(r, lo), hi)  # a robot in no violated row: its own optimum
        if rows.shape[0]:
            i, j = cons.i[rows], cons.j[rows]
            label = components(i, j, n)
            robots = np.unique(np.concatenate((i, j[j >= 0])))
            groups = [robots] if robots.shape[0] <= NEWTON_DENSE_ROBOTS else [
                robots[label[robots] == k] for k in np.unique(label[robots])
            ]  # fmt: skip
            AV = A[rows]
            for group in groups:
                cols = (2 * group[:, None] + np.arange(2)).ravel()
                sub = AV[:, cols]
                keep = np.flatnonzero(sub.getnnz(axis=1))
                sub = sub[keep]
                H = (penalty * (sub.T @ sub)).toarray()
                H[np.diag_indices_from(H)] += w[cols]
                f = penalty * (sub.T @ cons.c[rows[keep]]) - w[cols] * r[cols]
                # columns outside the group enter a kept row only through another group's robots: none, as
                # groups are whole clusters of V's rows (or all of V's robots at once)
                y = _box_qp(H, f, lo[cols], hi[cols], x[cols])
                if y is None:
                    return None
                target[cols] = y
        d = target - x
        if np.abs(d).max(initial=0.0) <= NEWTON_STEP_TOL * (1.0 + np.abs(x).max(initial=0.0)):
            return x.reshape(n, 2)  # the piece's minimiser is where we stand (to rounding): f's minimiser
        delta = A @ d
        t = _line_minimum(x, d, w, r, g, delta, penalty)
        x = np.minimum(np.maximum(x + t * d, lo), hi)
        g = A @ x + cons.c
        now = g < 0.0
        if t == 1.0 and np.array_equal(now, violated):
            return x.reshape(n, 2)
        violated = now
    return None


def solve_cbf_qp(
    weights,
    reference,
    cons: PairConstraints,
    lb,
    ub,
    solver: str,
    relax_penalty: float,
    all_rows_below: int = 64,
    exact_failed: bool = False,
    memory: ActiveSetMemory | None = None,
    keys: np.ndarray | None = None,
) -> QPResult:
    """Run the ladder for one QP; weights, reference, lb, ub (N, 2); returns x (N, 2) or None.

    A problem with fewer than ``all_rows_below`` rows is solved with every row as one dense QP;
    a larger one by constraint generation from the violated rows. ``exact_failed``: the caller
    already tried the exact rung (the shield's small path), so the ladder starts at "relaxed".
    ``memory``: warm-start daqp from the active set it holds and store this solve's there
    (``keys``: ``row_keys`` of ``cons``, computed when None). The shortcut leaves it as it was; a
    solve that does not end in exact daqp empties it.
    """
    start = np.minimum(np.maximum(reference, lb), ub)  # optimum of the box-only problem, W being diagonal
    m, n = cons.c.shape[0], reference.shape[0]
    if memory is not None and keys is None:
        keys = row_keys(cons.i, cons.j, n)
    if m == 0:
        return QPResult(start, "optimal", 0.0)
    if m < all_rows_below or dense_when_warm(memory, m, n):
        if cons.residual(start).min() >= 0.0:
            return QPResult(start, "optimal", 0.0)
        solver = choose_solver(solver, m, 2 * n)
        w, r, lo, hi = weights.ravel(), reference.ravel(), lb.ravel(), ub.ravel()
        rungs = ((None, "optimal"), (relax_penalty, "relaxed"))[1 if exact_failed else 0 :]
        if solver == "daqp" and kernels.ENABLED and not exact_failed:
            x = daqp_remembered(cons.i, cons.j, cons.a, cons.b, cons.c, w, r, lo, hi, n, memory, keys)
            if x is not None:
                return QPResult(x.reshape(n, 2), "optimal", 0.0)
            rungs = rungs[1:]
        if memory is not None:
            memory.clear()
        A = cons.dense(n_robots=n)  # (m, 2N)
        for penalty, status in rungs:
            x = _solve_matrix(A, cons.c, w, r, lo, hi, solver, penalty)
            if x is not None:
                return QPResult(x.reshape(n, 2), status, float(max(0.0, -(A @ x + cons.c).min())))
        return QPResult(None, "failed", float("inf"))
    residual = cons.residual(start)
    if residual.min() >= 0.0:
        return QPResult(start, "optimal", 0.0)
    tol = FEASIBILITY_TOL * (1 + np.abs(cons.c))  # per row, as in ``_violation``
    recalled = None
    if memory is not None:
        recalled = memory.recall(keys, n)
        memory.clear()  # refilled below by an exact daqp solve
    for penalty, status in ((None, "optimal"), (relax_penalty, "relaxed"))[1 if exact_failed else 0 :]:
        if penalty is not None:  # the relaxed rung: Newton over the robots' inputs (``relaxed_newton``)
            u = relaxed_newton(cons, weights, reference, lb, ub, penalty)
            if u is not None:
                return QPResult(u, status, float(max(0.0, -cons.residual(u).min())))
            continue
        u, warm = _generate(cons, weights, reference, lb, ub, start, residual < 0.0, solver, penalty, tol, recalled)
        if u is not None:
            if memory is not None and warm is not None:
                memory.store(keys, n, warm.rows, warm.bounds)
            slack = 0.0 if penalty is None else float(max(0.0, -cons.residual(u).min()))
            return QPResult(u, status, slack)
    return QPResult(None, "failed", float("inf"))
