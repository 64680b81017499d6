"""``CBFQP``: one CBF-QP layer (QP1 or QP2) as an object that owns its memory and runs one ladder.

Every layer solves, over the swarm's inputs u (N, 2),
    min_u 1/2 sum_k (u_k - r_k)^T W (u_k - r_k)
    s.t.  c_m + a_m . u_{i_m} + b_m . u_{j_m} >= 0   for every pair row m,   lo <= u <= hi
with W = diag(weight), the same for every robot. Rows stay in this pair form (``PairConstraints``),
never an M x 2N matrix, until a backend needs one. One call walks:

1. **shortcut**: the reference clipped into the box satisfies every row: it is the exact optimum.
2. **certificate**: the layer's active set from its last call (``ActiveSetMemory``) is tested as the
   optimum's by its KKT conditions (``qp.dense.certify``), without a solver.
3. **exact solve**: small QPs (fewer than ``DENSE_ROWS_BELOW`` rows, or a remembered active set and
   rows x robots below ``memory.WARM_ALL_ROWS_BELOW``) as one dense problem, daqp warm-started from the
   memory; larger ones by constraint generation (``qp.generation``) over clusters of robots, each
   restricted QP to warm daqp or, when large (or its remembered active set is), to a sparse backend
   (``backends.choose_solver``). A large QP with a row that fails for every input in the box skips it.
4. ``"relaxed"``: the QP with one non-negative slack per row and the cost ``rho |s|^2`` (dense for a
   small QP; for a large one an interior-point method on the robots' inputs when many rows start violated,
   constraint generation over the slack QP through the sparse backend, or finite Newton, first when a row
   fails on the whole box (``qp.relaxed.relaxed_large``)); always feasible when lo <= hi, and the bounds
   stay hard. Rows whose sign no input in the box can change enter it scaled down to their reach
   (``tempered``): the feasible set is the same, their slacks weigh less.
5. ``"failed"``: both solves failed (a backend raised, returned nothing or non-finite values). The
   result has no x; the stage applies its own last rung (QP1 passes its reference on, QP2 brakes).
   A caller whose next rung is another QP (the decentralized shield's second round) may stop after the exact
   rung (``relax=False``): an infeasible QP then fails without the relaxed solve.

A call never raises and never returns NaN. An exact daqp solve leaves its active set in the memory for
the next call; any other outcome but the shortcut empties it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._compile import jit, registers_warm_up
from ..barriers import PairConstraints, any_violated
from .backends import FEASIBILITY_TOL, choose_solver, solve_matrix
from .dense import daqp_remembered
from .generation import generate
from .interior import MAX_VARIABLES
from .memory import ActiveSetMemory, dense_when_warm, row_keys
from .relaxed import INTERIOR_FROM_VIOLATED, certifies_infeasible, relaxed_large

DENSE_ROWS_BELOW = 64  # fewer rows than this: the QP is one dense problem with every row (no generation)
# rows from which a layer keeps its active set for the next call: below, daqp needs a few iterations from
# a cold start and keeping the memory cost more than it saved (measured at N = 6: 56 -> 73 us per call)
REMEMBER_FROM_ROWS = 64
# rows from which a QP solved by generation first drops the rows that hold on the whole box (a handful cost less
# to keep); a dense QP keeps them: daqp never activates them, and the test costs more than it saves there
CULL_FROM_ROWS = 64
# the share of rows that may bind below which ``cull`` copies them out; from it on the rows stay as they are (those
# that hold on the whole box never fail, so generation never adds them for failing; they cost one residual per
# round). Copying 65,000-70,000 of the N = 1000 meeting phase's 77,000 rows took 1.2 ms and 5.6 MB of fresh pages
# per layer. Paired calls on the same states (session 12), against copying always: the meeting phase 0.91x, N =
# 10,000 from rest 0.95x, the N = 100 crossing 0.97x, N = 200 0.99x, N = 1000 from rest 1.01x; answers equal to
# 2e-6 (piqp's accuracy: the look-ahead may add a row that holds on the whole box)
CULL_COMPACT_BELOW = 0.5
# a row whose input-free part exceeds this many times (1 + its half-range over the box) enters the relaxed rung
# scaled down to that size (``tempered``). Near-coincident pairs give c ~ -1e6, and with them in their own units the
# interior-point solver needed over 60 iterations (an overlapping 100-robot crowd: 200) and finite Newton 400 steps
# without converging; tempered at 10, 44-74 iterations on the overlapping 100- and 200-robot crowds, at 1, 34-57
TEMPER_ABOVE = 1.0


@jit
def row_range(i, j, a, b, c, lo, hi):
    """The lowest and highest value (M,) each of each row c + a . u_i + b . u_j over the box lo <= u <= hi
    (N, 2, finite): sum_k min(a_k lo_k, a_k hi_k) and its max, per robot of the row."""
    low, high = np.empty(i.shape[0]), np.empty(i.shape[0])
    for r in range(i.shape[0]):
        p, q = i[r], j[r]
        low[r] = high[r] = c[r]
        for k in range(2):
            low[r] += min(a[r, k] * lo[p, k], a[r, k] * hi[p, k])
            high[r] += max(a[r, k] * lo[p, k], a[r, k] * hi[p, k])
            if q >= 0:
                low[r] += min(b[r, k] * lo[q, k], b[r, k] * hi[q, k])
                high[r] += max(b[r, k] * lo[q, k], b[r, k] * hi[q, k])
    return low, high


@jit
def _cull(i, j, a, b, c, lo, hi, tol, compact_below):
    """``cull``'s pass: each row's range over the box (``row_range``), whether some row fails on the whole box (its
    highest value below -tol (1 + |c|)), and the rows that may bind (lowest value < 0), written compacted when they
    are fewer than ``compact_below`` of the rows (the last value says whether they were; if not, the row arrays
    returned are empty)."""
    m = i.shape[0]
    low, high = row_range(i, j, a, b, c, lo, hi)
    count, hopeless = 0, False
    for r in range(m):
        hopeless = hopeless or high[r] < -tol * (1.0 + abs(c[r]))
        count += low[r] < 0.0
    if count >= compact_below * m:
        return (np.empty(0, dtype=np.int64), np.empty(0, dtype=i.dtype), np.empty(0, dtype=j.dtype),
                np.empty((0, 2)), np.empty((0, 2)), np.empty(0), low, high, hopeless, False)  # fmt: skip
    kept = np.empty(count, dtype=np.int64)
    ki, kj, kc = np.empty(count, dtype=i.dtype), np.empty(count, dtype=j.dtype), np.empty(count)
    ka, kb, klow, khigh = np.empty((count, 2)), np.empty((count, 2)), np.empty(count), np.empty(count)
    n = 0
    for r in range(m):
        if low[r] < 0.0:
            kept[n], ki[n], kj[n], kc[n], klow[n], khigh[n] = r, i[r], j[r], c[r], low[r], high[r]
            ka[n, 0], ka[n, 1], kb[n, 0], kb[n, 1] = a[r, 0], a[r, 1], b[r, 0], b[r, 1]
            n += 1
    return kept, ki, kj, ka, kb, kc, klow, khigh, hopeless, True


def cull(cons: PairConstraints, lo, hi):
    """The rows that may bind over the box lo <= u <= hi (the others hold for every input there: dropping them
    changes neither the feasible set nor the optimum, ``redundant``), their (low, high) over the box, the kept
    rows' indices (None: all kept) and whether some row fails on the whole box (the QP is infeasible without a
    solve: a coincident pair; beyond the acceptance test's tolerance). When the rows that may bind are
    ``CULL_COMPACT_BELOW`` of them or more, every row is kept (None), unchanged: copying most rows costs more than
    checking the others."""
    args = (cons.i, cons.j, cons.a, cons.b, cons.c, lo, hi, FEASIBILITY_TOL, CULL_COMPACT_BELOW)
    kept, i, j, a, b, c, low, high, hopeless, compacted = _cull(*args)
    if not compacted or kept.shape[0] == cons.c.shape[0]:
        return cons, low, high, None, hopeless
    return PairConstraints(i, j, a, b, c), low, high, kept, hopeless


def tempered(cons: PairConstraints, lo, hi, low=None, high=None) -> tuple[PairConstraints, int]:
    """The rows the relaxed rung penalises, and how many were scaled: a row with |c| > ``TEMPER_ABOVE`` (1 + reach),
    reach its half-range over the box ((high - low) / 2, ``row_range``), scaled by TEMPER_ABOVE (1 + reach) / |c|.

    A positive factor leaves the row's sign at every input, so the QP's feasible set, unchanged; it changes only
    the weight of that row's slack in the relaxed cost. On a box symmetric about zero (QP1's; QP2's but where the
    speed limit cuts its acceleration bound) such a row fails or holds on the whole box, |c| being larger than its
    reach: it still asks for all the separation the box allows, but no longer outweighs the others by a million.
    An unbounded box (QP1 without bounds) tempers nothing.
    """
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        return cons, 0
    if low is None:
        low, high = row_range(cons.i, cons.j, cons.a, cons.b, cons.c, lo, hi)
    size = np.abs(cons.c)
    limit = TEMPER_ABOVE * (1.0 + 0.5 * (high - low))
    large = size > limit
    count = int(np.count_nonzero(large))
    if not count:
        return cons, 0
    scale = np.where(large, limit / np.where(large, size, 1.0), 1.0)
    return PairConstraints(cons.i, cons.j, cons.a * scale[:, None], cons.b * scale[:, None], cons.c * scale), count


def redundant(cons: PairConstraints, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Mask (M,) of the rows that hold for every input in the box lo <= u <= hi (N, 2): they cannot bind.

    A row c + a . u_i + b . u_j >= 0 holds for all lo <= u <= hi iff c + min_box(a . u_i) + min_box(b . u_j) >= 0,
    with min_box(a . u) = sum_k min(a_k lo_k, a_k hi_k): the box bounds each robot's relative acceleration.
    Dropping them leaves the feasible set and the optimum unchanged.
    """
    return row_range(cons.i, cons.j, cons.a, cons.b, cons.c, lo, hi)[0] >= 0.0


class QPResult(NamedTuple):
    """Outcome of one layer call (a NamedTuple: built a few times per shield call, where a frozen dataclass's
    construction cost a microsecond each)."""

    x: np.ndarray | None  # (N, 2) solution, None when status == "failed"
    status: str  # "optimal", "relaxed" or "failed"
    max_slack: float  # largest row relaxation used [row units], 0 when optimal


class CBFQP:
    """One CBF-QP layer: the problem of the module docstring with weight W and the ladder's settings.

    ``weight`` (2,): the diagonal of W per robot; ``solver``: "auto" or a qpsolvers backend; ``relax_penalty``:
    rho of the relaxed rung; ``warm_start``: keep the active set across calls (an ``ActiveSetMemory``; the
    answer is the same QP optimum a cold start returns); ``cull``: drop the rows that hold for every input in
    the box before solving (valid for any box; pointless for QP1's unbounded variants).
    """

    def __init__(self, weight, solver: str, relax_penalty: float, warm_start: bool = False, cull: bool = False) -> None:
        self.weight = np.asarray(weight, dtype=float)
        self.solver, self.relax_penalty, self.cull = solver, relax_penalty, cull
        self.memory = ActiveSetMemory() if warm_start else None
        self._weights: dict[int, np.ndarray] = {}

    def reset(self) -> None:
        """Forget the remembered active set: the next call solves as the first one did."""
        if self.memory is not None:
            self.memory.clear()

    def keys_for(self, rows, n: int) -> np.ndarray | None:
        """``row_keys`` of barrier rows (``BarrierRows``, whose ``obstacle`` names each obstacle row's obstacle) over
        n robots when this layer's memory will use them (it keeps one, and there are ``REMEMBER_FROM_ROWS`` rows or
        more), else None. Keyed from the pair form alone (``solve`` without keys), an obstacle row is named by its
        place among the obstacle rows, which the reach's choice of them changes from call to call: the memory then
        guessed other rows' flags, and a crossing among 2,000 obstacles took 4.8x as long (N = 100-1000, paired;
        session 13)."""
        if self.memory is None or len(rows.i) < REMEMBER_FROM_ROWS:
            return None
        return row_keys(rows.i, rows.j, n, getattr(rows, "obstacle", None))

    def weights(self, n: int) -> np.ndarray:
        """W's diagonal over n robots (N, 2), kept per swarm size (never written)."""
        w = self._weights.get(n)
        if w is None:
            w = self._weights[n] = np.tile(self.weight, (n, 1))
        return w

    def solve(
        self,
        cons: PairConstraints,
        reference: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
        start=None,
        keys=None,
        relax: bool = True,
        unsafe: bool = False,
    ) -> QPResult:
        """The ladder on rows ``cons`` with reference, lo, hi (N, 2) (infinite bounds allowed); see the module.

        ``start``: the reference clipped into the box when the caller has it (an unbounded QP1: the reference).
        ``keys``: ``row_keys`` of the rows when the caller has them (the cascade's two layers share their rows'
        pairs, so it computes them once); else computed here when the memory needs them.
        ``relax=False``: stop after the exact rung, "failed" when the QP is infeasible (a caller with its own next
        rung, such as a larger QP, that would discard the relaxed answer).
        ``unsafe``: the caller's hint that the QP is likely infeasible (some barrier is already below zero). A large
        QP with a finite box, at most ``interior.MAX_VARIABLES`` inputs, whose start violates
        ``relaxed.INTERIOR_FROM_VIOLATED`` rows per variable or more then tries its relaxed rung first, and skips
        the exact rung when the relaxed answer's slacks prove that it cannot succeed
        (``relaxed.certifies_infeasible``); otherwise the exact rung runs as it would have. The answer is the same
        either way (a wrong hint costs the relaxed solve).
        """
        n, m = reference.shape[0], cons.c.shape[0]
        if start is None:
            start = np.minimum(np.maximum(reference, lo), hi)  # the box-only optimum, W being diagonal
        if m == 0 or not any_violated(cons.i, cons.j, cons.a, cons.b, cons.c, start):
            return QPResult(start, "optimal", 0.0)
        memory = self.memory if m >= REMEMBER_FROM_ROWS else None
        if memory is not None and keys is None:
            keys = self.keys_for(cons, n)  # rows in pair form: obstacle rows keyed by their place
        weights = self.weights(n)
        if m < DENSE_ROWS_BELOW or dense_when_warm(memory, m, n):
            return self._dense(cons, weights, reference, lo, hi, memory, keys, relax)
        hopeless, ranges = False, None  # hopeless: some row fails on the whole box, the exact rung cannot succeed
        if self.cull and m >= CULL_FROM_ROWS:  # generation checks every row each round: drop those that cannot bind
            cons, low, high, kept, hopeless = cull(cons, lo, hi)
            if kept is not None and keys is not None:
                keys = keys[kept]
            ranges = (low, high)
        return self._generated(cons, weights, reference, lo, hi, start, memory, keys, hopeless, ranges, relax, unsafe)

    def _dense(self, cons, weights, reference, lo, hi, memory, keys, relax=True) -> QPResult:
        """Every row at once: the certificate and warm daqp (or the configured dense backend), then relaxed."""
        n, m = reference.shape[0], cons.c.shape[0]
        solver = self.solver if self.solver != "auto" else choose_solver("auto", m, 2 * n)
        w, r, lb, ub = weights.ravel(), reference.ravel(), lo.ravel(), hi.ravel()
        if solver == "daqp":
            x = daqp_remembered(cons.i, cons.j, cons.a, cons.b, cons.c, w, r, lb, ub, n, memory, keys)
            if x is not None:
                return QPResult(x.reshape(n, 2), "optimal", 0.0)
            rungs = ((self.relax_penalty, "relaxed"),) if relax else ()
        else:
            rungs = ((None, "optimal"), (self.relax_penalty, "relaxed"))[: 2 if relax else 1]
            if memory is not None:
                memory.clear()
        if not rungs:
            return QPResult(None, "failed", float("inf"))
        A = cons.dense(n_robots=n)  # (M, 2N)
        for penalty, status in rungs:
            rows = cons if penalty is None else tempered(cons, lo, hi)[0]
            x = solve_matrix(A if rows is cons else rows.dense(n_robots=n), rows.c, w, r, lb, ub, solver, penalty)
            if x is not None:
                return QPResult(x.reshape(n, 2), status, float(max(0.0, -(A @ x + cons.c).min())))
        return QPResult(None, "failed", float("inf"))

    def _generated(
        self, cons, weights, reference, lo, hi, start, memory, keys, hopeless=False, ranges=None, relax=True,
        unsafe=False,
    ):  # fmt: skip
        """Constraint generation from the violated rows (warm from the memory), then (with ``relax``) the relaxed
        rung on the ``tempered`` rows (``relaxed.relaxed_large``); when ``hopeless``, a row fails on the whole box,
        the exact rung is skipped, and so it is when ``unsafe`` and the relaxed rung, tried first, certifies that
        the exact one cannot succeed (``solve``). ``ranges``: the rows' (low, high) over the box when the caller
        has them."""
        n = reference.shape[0]
        recalled = None
        if memory is not None:
            recalled = memory.recall(keys, n)
            memory.clear()  # refilled below by an exact daqp solve
        violated = cons.residual(start) < 0.0
        count = int(np.count_nonzero(violated))
        relaxed = None  # the relaxed rung's result when it ran first
        boxed = bool(np.isfinite(lo).all() and np.isfinite(hi).all())
        small = 2 * n <= MAX_VARIABLES  # the relaxed rung's interior point takes it: its cost stays bounded
        if unsafe and relax and not hopeless and boxed and small and count >= INTERIOR_FROM_VIOLATED * 2 * n:
            relaxed = self._relaxed(cons, weights, reference, lo, hi, ranges, count)
            hopeless = relaxed.x is not None and certifies_infeasible(cons, relaxed.x, lo, hi)
        if not hopeless:
            tol = FEASIBILITY_TOL * (1 + np.abs(cons.c))  # per row, as the acceptance test scales it
            u, warm = generate(cons, weights, reference, lo, hi, start, violated.copy(), self.solver, tol, recalled)
            if u is not None:
                if memory is not None and warm is not None:
                    memory.store(keys, n, warm.rows, warm.bounds)
                return QPResult(u, "optimal", 0.0)
        if not relax:
            return QPResult(None, "failed", float("inf"))
        return relaxed if relaxed is not None else self._relaxed(cons, weights, reference, lo, hi, ranges, count)

    def _relaxed(self, cons, weights, reference, lo, hi, ranges, count) -> QPResult:
        """The relaxed rung on the ``tempered`` rows that may bind (``relaxed.relaxed_large``); ``count``: the rows
        the start violates."""
        relaxed, ranges = cons, ranges or (None, None)
        bind = None if ranges[0] is None else ranges[0] < 0.0  # the rows that may bind over the box
        if bind is not None and not bind.all():  # the cull kept every row uncopied (``CULL_COMPACT_BELOW``); the
            relaxed, ranges = cons.take(bind), (ranges[0][bind], ranges[1][bind])  # relaxed rung takes all at once
        rows, scaled = tempered(relaxed, lo, hi, *ranges)
        # finite Newton first when the scaled rows are most of the violated ones (a coincident crowd: one step)
        u = relaxed_large(rows, weights, reference, lo, hi, self.relax_penalty, count, newton_first=2 * scaled >= count)
        if u is not None:
            return QPResult(u, "relaxed", float(max(0.0, -cons.residual(u).min())))
        return QPResult(None, "failed", float("inf"))


def solve_cbf_qp(weights, reference, cons: PairConstraints, lb, ub, solver: str, relax_penalty: float) -> QPResult:
    """One cold ``CBFQP`` call with per-robot weights (N, 2) (the same W for every robot is assumed only by the
    layer's cache; here each robot's own row of ``weights`` is used): for tests and one-off calls."""
    layer = CBFQP(weights[0] if weights.shape[0] else (1.0, 1.0), solver, relax_penalty)
    layer._weights[reference.shape[0]] = np.ascontiguousarray(weights, dtype=float)
    return layer.solve(cons, reference, lb, ub)


@registers_warm_up
def _warm_up() -> None:
    i, j = np.array([0, 0], dtype=np.intp), np.array([1, -1], dtype=np.intp)
    row_range(i, j, np.ones((2, 2)), -np.ones((2, 2)), np.ones(2), -np.ones((2, 2)), np.ones((2, 2)))
    _cull(i, j, np.ones((2, 2)), -np.ones((2, 2)), np.ones(2), -np.ones((2, 2)), np.ones((2, 2)), FEASIBILITY_TOL, 0.5)
