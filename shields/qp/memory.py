"""A CBF-QP layer's active-set memory: the rows and bounds that held with equality at its last optimum.

The layer (``qp.layer.CBFQP``) owns one and is the only code that reads or writes it.
"""

from __future__ import annotations

import numpy as np

from .._compile import jit, registers_warm_up
from .backends import DAQP_ACTIVE_LOWER, DAQP_ACTIVE_UPPER

# with a remembered active set, a QP with fewer rows x robots than this is solved with every row in one
# warm-started daqp call instead of by constraint generation (measured on antipodal rollouts, median call:
# N = 20 (190 rows) 236 -> 176 us; N = 30 (435 rows) 330 -> 359 us, so not there)
WARM_ALL_ROWS_BELOW = 8_000


@jit
def _row_keys(i, j, n_robots, obstacle):
    """``row_keys``'s pass, ``obstacle`` (M,) -1 where a row's obstacle is not known."""
    out = np.empty(i.shape[0], dtype=np.int64)
    k = 0
    for r in range(i.shape[0]):
        if j[r] >= 0:
            out[r] = i[r] * n_robots + j[r]
        elif obstacle[r] >= 0:
            out[r] = n_robots * n_robots + obstacle[r] * n_robots + i[r]
        else:
            out[r] = n_robots * n_robots + k
            k += 1
    return out


def row_keys(i, j, n_robots: int, obstacle=None) -> np.ndarray:
    """A key per row (M,) that names the same row in every call on the same swarm: i N + j for the robot
    pair (i, j), N^2 + o N + i for robot i against obstacle o (``BarrierRows.obstacle``), whatever rows are posed.

    Without ``obstacle`` (rows given as bare pairs, j = -1 for an obstacle row) the k-th obstacle row is keyed
    N^2 + k: it names the same row only in calls that pose the same obstacle rows in the same order (every robot
    against every obstacle). A layer's memory sees one kind (a wrong key costs a wrong guess, never an answer).
    """
    none = obstacle is None
    return _row_keys(i, j, n_robots, np.full(i.shape[0], -1, dtype=np.intp) if none else obstacle)


@jit
def recall_flags(keys, stored_keys, stored_flags, n_robots):
    """``qp.ActiveSetMemory.recall``'s lookup: the stored flag of each key (0 where not stored).

    ``stored_keys`` is sorted, so a robot pair's key i N + j lies among the stored keys of robot i (a few:
    its active rows), found from one pass that marks where each robot's keys start; an obstacle row's key
    (N^2 and up) by binary search among the stored obstacle keys.
    """
    m, s = keys.shape[0], stored_keys.shape[0]
    out = np.zeros(m, dtype=np.int32)
    if s == 0:
        return out
    start = np.empty(n_robots + 1, dtype=np.int64)  # start[r]: the first stored key >= r N (start[N]: obstacles)
    p = 0
    for r in range(n_robots + 1):
        while p < s and stored_keys[p] < r * n_robots:
            p += 1
        start[r] = p
    obstacles = stored_keys[start[n_robots] :]
    for row in range(m):
        key = keys[row]
        if key < n_robots * n_robots:
            robot = key // n_robots
            for q in range(start[robot], start[robot + 1]):
                if stored_keys[q] >= key:
                    if stored_keys[q] == key:
                        out[row] = stored_flags[q]
                    break
        elif obstacles.shape[0]:
            q = np.searchsorted(obstacles, key)
            if q < obstacles.shape[0] and obstacles[q] == key:
                out[row] = stored_flags[start[n_robots] + q]
    return out


@jit
def _sense_flags(lam, upper, lower):
    """daqp's sense flag per multiplier, ``upper`` for lam > 0, ``lower`` for lam < 0."""
    out = np.zeros(lam.shape[0], dtype=np.int32)
    for k in range(lam.shape[0]):
        if lam[k] > 0:
            out[k] = upper
        elif lam[k] < 0:
            out[k] = lower
    return out


def sense_flags(lam: np.ndarray) -> np.ndarray:
    """daqp's sense flag (M,) per multiplier lam (M,): active at the upper bound (lam > 0), the lower one
    (lam < 0), or not."""
    return _sense_flags(lam, DAQP_ACTIVE_UPPER, DAQP_ACTIVE_LOWER)


@jit
def active_keys(keys, flags):
    """``qp.ActiveSetMemory.store``'s selection: the keys of the rows with a flag, sorted, and their flags."""
    active = np.flatnonzero(flags)
    order = np.argsort(keys[active])
    chosen = active[order]
    return keys[chosen], flags[chosen].astype(np.int32)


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
        rows = recall_flags(keys, self.keys, self.flags, n)
        return rows.astype(np.intc, copy=False), self.bounds.copy()

    def store(self, keys: np.ndarray, n: int, rows: np.ndarray, bounds: np.ndarray) -> None:
        """Keep the flags ``rows`` (M,) of the rows ``keys`` and ``bounds`` (2N,) of a solve on n robots."""
        self.keys, self.flags = active_keys(keys, rows)
        self.n, self.bounds = n, np.array(bounds, dtype=np.intc)


def dense_when_warm(memory: ActiveSetMemory | None, m: int, n: int) -> bool:
    """Whether a QP of m rows over n robots whose layer remembers its last exact solve on this swarm is solved
    with every row in one warm-started daqp call (fewer rows x robots than ``WARM_ALL_ROWS_BELOW``) instead of
    by generation. A remembered set without rows (only bounds bound, or no row did) counts: consecutive
    steps mostly pose the same few violated rows, and one dense call beat generation's rounds there
    (N = 20 antipodal control loop, QP2: median call 150 -> 115 us, the small path's figure before the layers)."""
    return memory is not None and memory.n == n and m * n < WARM_ALL_ROWS_BELOW


@registers_warm_up
def _warm_up() -> None:
    keys = row_keys(np.array([0, 0], dtype=np.intp), np.array([1, -1], dtype=np.intp), 2, np.array([-1, 0]))
    row_keys(np.array([0, 0], dtype=np.intp), np.array([1, -1], dtype=np.intp), 2)
    recall_flags(keys, keys, np.ones(2, dtype=np.int32), 2)
    active_keys(keys, sense_flags(np.array([1.0, -1.0])))
