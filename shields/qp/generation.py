"""Constraint generation for a large CBF-QP: solve with the violated rows, add the rows the answer violates.

Starting from the rows the clipped reference violates, the QP restricted to them is solved cluster by
cluster (robots linked by rows; the QP separates across clusters), every row is checked, and the next round
poses the rows that hold with (near) equality at the answer and the violated ones (after the first round also
those of a large cluster's robots within ``LOOKAHEAD`` of failing); only the clusters that hold a violated row are
solved again. When no row is violated, the last solution is optimal for the full problem: it is optimal for a
relaxation of it and feasible (``generate`` has the argument). Robots in no posed row keep their clipped
reference, which is their optimum.
"""

from __future__ import annotations

import numpy as np
import qpsolvers

from .._compile import jit, registers_warm_up
from ..barriers import PairConstraints
from .backends import (
    AUTO_SPARSE_ABOVE,
    DAQP_ACTIVE_LOWER,
    DAQP_ACTIVE_UPPER,
    FEASIBILITY_TOL,
    choose_solver,
    piqp_pairs,
    solve_matrix,
)
from .dense import CERTIFY_REPAIRS, accept, certify, daqp_dense_solve
from .memory import sense_flags

GUESS_PER_ROBOT = 2  # rows per robot in the first round's guessed active set (0: cold start)
# robots per daqp call when independent clusters are packed together: the dense problem's cost grows with its
# size squared, the per-call overhead does not (crossing medians, alternated, 64 -> 32: N = 1000 18.2 -> 13.0 ms,
# N = 10,000 277 -> 212 ms, cold N = 1000 under 10-100 a_max 46-53 -> 36-42 ms; N = 50-200 unchanged)
GROUP_ROBOTS = 32
MAX_ROUNDS = 30  # constraint-generation rounds before falling back to every row at once
# after the first round, the rows its answer violates join, and so do the rows of a large cluster's robots (one too
# large to pack, over ``GROUP_ROBOTS``) that hold there by less than this, relative to 1 + |c| (the acceptance
# test's scale): the next answer moves those robots, and a row that then fails costs the large cluster's sparse
# solve one more round. Only the number of rounds changes, not the answer (generation still stops only when no
# row fails). Measured, alternated in one process (medians, 0 -> 0.05): the N = 1000 crossing once the robots
# meet 104 -> 89 ms (two piqp solves per layer instead of four), N = 200 there 32 -> 21 ms, cold N = 1000 at
# 1 robot / m^2 under 100 a_max 87 -> 57 ms on seed 1 and 81 -> 82 ms on seed 2 (still four large solves: 6 rows,
# then 1, fail after the second); 0.03 and 0.06 within 10% of 0.05, while 0.1 and 0.2 grew the second solve's rows
# faster than they saved rounds (the cold call 82 -> 106 ms at 0.2). Small clusters' rounds are cheap warm daqp
# calls, so their near rows are left out (from rest at N = 1000, 6 alternated rounds: 14.0 ms without the
# look-ahead, 14.2 ms with it)
LOOKAHEAD = 0.05
# rows that hold by less than this at a round's answer, relative to 1 + |c|, stay posed in the next round (with the
# violated ones; ``generate``): every row with a positive multiplier is among them (it holds with equality, to the
# backends' accuracy, far below this), the others may be left out. A row left out that fails again stays posed:
# without that rule, at 1e-6 (within piqp's accuracy of the jam's near-active rows) rows left the set and came back
# round after round, and the crossing's jam took 35x as long; with it, 1e-6 and 1e-3 cost the same (session 16)
TIGHT = 1e-3


@jit
def tightest_rows(i, j, order, per_robot):
    """Rows taken in ``order`` (tightest first) while one of their robots has fewer than per_robot of them.

    The guess of QP1/QP2's active set that seeds daqp (``_WarmStart``): mask (M,).
    """
    n = 0
    for r in range(i.shape[0]):
        n = max(n, i[r] + 1, j[r] + 1)
    count = np.zeros(n, dtype=np.int64)
    chosen = np.zeros(i.shape[0], dtype=np.bool_)
    for r in order:
        a, b = i[r], j[r]
        if count[a] < per_robot or (b >= 0 and count[b] < per_robot):
            chosen[r] = True
            count[a] += 1
            if b >= 0:
                count[b] += 1
    return chosen


@jit
def components(i, j, n):
    """Connected-component label (N,) of each robot in the graph whose edges are the robot pairs (i, j), j >= 0
    (union-find, path halving).

    Labels are numbered in order of each component's smallest robot, as scipy's
    ``connected_components`` numbers them.
    """
    parent = np.arange(n)
    for r in range(i.shape[0]):
        if j[r] < 0:
            continue
        p, q = i[r], j[r]
        while parent[p] != p:
            parent[p] = parent[parent[p]]
            p = parent[p]
        while parent[q] != q:
            parent[q] = parent[parent[q]]
            q = parent[q]
        if p != q:
            parent[max(p, q)] = min(p, q)
    label = np.empty(n, dtype=np.int64)
    count = 0
    for k in range(n):  # a root is the smallest robot of its component, so it is met first
        root = k
        while parent[root] != root:
            root = parent[root]
        if root == k:
            label[k] = count
            count += 1
        else:
            label[k] = label[root]
    return label


class _WarmStart:
    """daqp's active set carried across constraint-generation rounds: which rows and bounds held with equality.

    Each round adds rows, so the previous optimum's active set is a near-exact guess for the next
    solve (measured: 1 daqp iteration instead of ~100 at N = 100). It only seeds daqp's working
    set; daqp drops any guess that is wrong, so the answer is the same as a cold start's.
    """

    def __init__(self, m: int, n: int, recalled: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        self.rows = np.zeros(m, dtype=np.intc) if recalled is None else recalled[0].copy()
        self.bounds = np.zeros(2 * n, dtype=np.intc) if recalled is None else recalled[1].copy()
        # a set remembered from the last call is tested (``certify``) before daqp, in every round;
        # the first-round guess of a cold start (``guess``) is not: it is rarely the optimum's
        self.remembered = recalled is not None

    def guess(self, cons: PairConstraints, rows: np.ndarray, per_robot: int = GUESS_PER_ROBOT) -> None:
        """Seed the first round: each robot's ``per_robot`` tightest rows (smallest c) taken as active.

        Near robots bind first; measured on the benchmark states (N = 20 antipodal, N = 100
        crossings) this cuts daqp's first solve by about 40% over a cold start.
        """
        c = cons.c[rows]
        chosen = tightest_rows(cons.i[rows], cons.j[rows], np.argsort(c, kind="stable"), per_robot)
        self.rows[rows[chosen]] = DAQP_ACTIVE_LOWER

    def solve(self, cons: PairConstraints, rows, robots, weights, reference, lb, ub, out, solver="auto") -> bool:
        """The exact QP restricted to ``rows`` and their ``robots``, warm-started; writes out[robots].

        The remembered set is certified first; when that fails and the guess holds more than
        ``WARM_ACTIVE_SPARSE_ABOVE`` active rows and bounds, ``solver="auto"`` hands the QP to the sparse
        backend instead of daqp (whose work grows with the active set's size cubed) and adopts its answer's
        active set as the next guess.
        """
        i, j = _local_pairs(cons, rows, robots, out.shape[0])
        cols = (2 * robots[:, None] + np.arange(2)).ravel()
        w, r, lo, hi = (v.ravel()[cols] for v in (weights, reference, lb, ub))
        a, b, c = cons.a[rows], cons.b[rows], cons.c[rows]
        problem = (i, j, a, b, c, w, r, lo, hi)
        if self.remembered and self.rows[rows].any():  # test the guess before daqp, as ``daqp_remembered``
            if self._certified(problem, rows, robots, cols, out):
                return True
        sense = np.concatenate((self.bounds[cols], self.rows[rows]))
        chosen = choose_solver(solver, rows.shape[0], cols.shape[0], warm=True, active=int(np.count_nonzero(sense)))
        if chosen != "daqp":
            u = _solve_rows(cons, rows, weights, reference, lb, ub, out, chosen, robots, sparse=True)
            if u is None:
                return False
            out[robots] = u[robots]
            self.adopt(cons, rows, robots, out, lb, ub)
            # the interior-point answer's near-active set, certified (and repaired) into the exact one: the
            # next call's memory then certifies instead of solving again
            self._certified(problem, rows, robots, cols, out)
            return True
        x, lam = daqp_dense_solve(i, j, a, b, c, w, r, lo, hi, robots.shape[0], sense)
        if x is None:
            return False
        if lam is not None and lam.shape[0] == sense.shape[0]:
            self.bounds[cols], self.rows[rows] = sense_flags(lam[: cols.shape[0]]), sense_flags(lam[cols.shape[0] :])
        out[robots] = x.reshape(-1, 2)
        return True

    def _certified(self, problem, rows, robots, cols, out) -> bool:
        """``certify`` the guess on the restricted ``problem`` (i, j, a, b, c, w, r, lo, hi); when it holds, keep
        the certified flags and write its optimum to out[robots]."""
        ok, x, flags, bounds = certify(*problem, self.rows[rows], self.bounds[cols], FEASIBILITY_TOL, CERTIFY_REPAIRS)
        if ok:
            self.bounds[cols], self.rows[rows] = bounds, flags
            out[robots] = x.reshape(-1, 2)
        return bool(ok)

    def adopt(self, cons: PairConstraints, rows, robots, u, lb, ub) -> None:
        """Take the active set of another backend's answer u (N, 2) on ``rows`` and their ``robots`` as daqp's
        guess for the next round: rows holding with equality (within the acceptance test's tolerance) and
        inputs at a bound."""
        tol = FEASIBILITY_TOL * (1.0 + np.abs(cons.c[rows]))
        self.rows[rows] = np.where(cons.take(rows).residual(u) <= tol, DAQP_ACTIVE_LOWER, 0)
        cols = (2 * robots[:, None] + np.arange(2)).ravel()
        x, lo, hi = u.ravel()[cols], lb.ravel()[cols], ub.ravel()[cols]
        has_lo, has_hi = np.isfinite(lo), np.isfinite(hi)  # an infinite bound is never active (QP1 unbounded)
        lo, hi = np.where(has_lo, lo, 0.0), np.where(has_hi, hi, 0.0)
        at_lo = has_lo & (x <= lo + 1e-9 * (1 + np.abs(lo)))
        at_hi = has_hi & (x >= hi - 1e-9 * (1 + np.abs(hi)))
        self.bounds[cols] = np.where(at_lo, DAQP_ACTIVE_LOWER, np.where(at_hi, DAQP_ACTIVE_UPPER, 0))


def _robots_of(cons: PairConstraints, rows: np.ndarray) -> np.ndarray:
    j = cons.j[rows]
    return np.unique(np.concatenate((cons.i[rows], j[j >= 0])))


def _local_pairs(cons: PairConstraints, rows, robots, n: int):
    """The robot indices (i, j) of ``rows`` as positions in ``robots`` (j stays -1 for an obstacle row)."""
    position = np.full(n, -1)
    position[robots] = np.arange(robots.shape[0])
    j = cons.j[rows]
    return position[cons.i[rows]], np.where(j >= 0, position[np.maximum(j, 0)], -1)


def _solve_rows(cons, rows, weights, reference, lb, ub, start, solver, robots=None, sparse=False):
    """Solve the exact QP restricted to ``rows`` and the robots in them (``robots``, when the caller has them);
    the others keep ``start``. ``sparse``: a sparse backend's matrices whatever the size (one chosen for its
    active set's size, not the problem's). piqp, the large-QP backend, takes the pair rows natively
    (``backends.piqp_pairs``); any other backend gets matrices through qpsolvers."""
    robots = _robots_of(cons, rows) if robots is None else robots
    w, r = weights[robots].ravel(), reference[robots].ravel()
    lo, hi = lb[robots].ravel(), ub[robots].ravel()
    solver = choose_solver(solver, rows.shape[0], w.shape[0])
    large = (sparse or rows.shape[0] * w.shape[0] > AUTO_SPARSE_ABOVE) and solver in qpsolvers.sparse_solvers
    if large and solver == "piqp":
        i, j = _local_pairs(cons, rows, robots, reference.shape[0])
        a, b, c = cons.a[rows], cons.b[rows], cons.c[rows]
        x = piqp_pairs(i, j, a, b, c, w, r, lo, hi)
        ok, x = (False, None) if x is None else accept(i, j, a, b, c, x, lo, hi, FEASIBILITY_TOL)
        if not ok:
            return None
    else:
        build = cons.dense if solver in qpsolvers.dense_solvers and not large else cons.sparse
        x = solve_matrix(build(rows, robots, reference.shape[0]), cons.c[rows], w, r, lo, hi, solver, None)
        if x is None:
            return None
    u = start.copy()
    u[robots] = x.reshape(-1, 2)
    return u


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


def generate(cons, weights, reference, lb, ub, start, active, solver, tol, recalled=None):
    """Constraint generation from the rows ``active`` for the exact QP: its solution (N, 2) or None, and the
    final ``_WarmStart`` (daqp's flags; None when the last solve was not daqp's).

    Each round solves the independent clusters that got violated rows (warm-started daqp or the configured
    backend), checks every row, and poses for the next round the rows that hold within ``TIGHT`` at its answer,
    the violated ones and every row that was left out once and failed again. ``recalled``: sense flags (rows,
    bounds) of the last call's active set (``ActiveSetMemory``); when it holds rows, they are the first round and
    daqp's first guess.

    Why the answer is the full QP's optimum. A round's answer u is optimal for the rows it was solved on, W; a row
    with a positive multiplier holds with equality there, so u is also optimal for the rows of W that are tight at
    u, T(u) (the same multipliers), and for T(u) with any rows that hold at u added. Adding the rows u violates,
    V, that QP separates into clusters of robots linked by its rows, and a cluster with no row of V keeps u as its
    optimum: only the clusters with a violated row are solved again. When no row fails, u is optimal for the rows
    it was solved on and feasible for every row: the full QP's optimum. Each round raises the optimal value (u is
    optimal without V and violates it), so no set of rows comes back and the rounds end (``MAX_ROUNDS`` bounds
    them); the rows kept once they came back stop the backends' rounding from cycling a row in and out.
    Measured (session 16): on the cold N = 1000 scene at 1 robot / m^2 under 100 a_max, seed 2, QP1's second to
    fourth rounds, each a solve of the whole 900-robot cluster before (19 ms), re-solve 667 robots in 37
    clusters, then 379 in 9, then 7.
    """
    m, n = cons.c.shape[0], start.shape[0]
    if recalled is not None and recalled[0].any():
        warm = _WarmStart(m, n, recalled)
        active = warm.rows != 0
    else:
        warm = _WarmStart(m, n)
        if GUESS_PER_ROBOT:
            warm.guess(cons, np.flatnonzero(active))
    u, fresh = start.copy(), active.copy()
    large = np.zeros(n, dtype=bool)  # the first round's robots in clusters too large to pack (``LOOKAHEAD``)
    scale = 1.0 + np.abs(cons.c)
    posed, kept = active.copy(), np.zeros(m, dtype=bool)  # every row posed so far; those that came back
    for round_ in range(MAX_ROUNDS):
        rows = np.flatnonzero(active)
        # a cold first round starts daqp from a guess, not a solve: the cold crossover to the sparse backend
        # holds there (N = 1000, 100 a_max: one 213-robot cluster took daqp 189 ms and piqp 10 ms)
        seeded = warm.remembered or round_ > 0
        for group_rows, robots in _clusters(cons, rows, fresh[rows], n):
            if round_ == 0 and robots.shape[0] > GROUP_ROBOTS:
                large[robots] = True
            size = (group_rows.shape[0], 2 * robots.shape[0])
            if choose_solver(solver, *size, warm=seeded) == "daqp":
                if not warm.solve(cons, group_rows, robots, weights, reference, lb, ub, u, solver):
                    return None, None  # the restricted QP already fails: so does the full one
                continue
            x = _solve_rows(cons, group_rows, weights, reference, lb, ub, start, solver, robots)
            if x is None:
                return None, None
            u[robots] = x[robots]
            warm.adopt(cons, group_rows, robots, u, lb, ub)
        residual = cons.residual(u)
        fresh = residual < -tol
        if not fresh.any():
            return u, warm
        kept |= fresh & posed  # a row left out and violated again stays posed from now on: no row cycles
        active = (residual <= TIGHT * scale) | kept  # the tight rows, the violated ones and those that came back
        if round_ == 0 and LOOKAHEAD and large.any():  # near rows of the large clusters join too
            near = residual < LOOKAHEAD * scale
            active |= near & (large[cons.i] | ((cons.j >= 0) & large[np.maximum(cons.j, 0)]))
        posed |= active
    # constraint generation did not settle: solve with every row
    return _solve_rows(cons, np.arange(m), weights, reference, lb, ub, start, solver), None


@registers_warm_up
def _warm_up() -> None:
    i, j = np.array([0, 0], dtype=np.intp), np.array([1, -1], dtype=np.intp)
    tightest_rows(i, j, np.array([1, 0], dtype=np.intp), GUESS_PER_ROBOT)
    components(i, j, 2)
