"""Decentralized shield: every robot solves its own QP1 and QP2 from its neighbours' states.

Share of responsibility. A pair row of the centralized QP reads  c + a . u_i + b . u_j >= 0.
Robot i keeps  w c + a . u_i >= 0  and robot j keeps  (1 - w) c + b . u_j >= 0; adding the two
gives the pair row, so when both robots satisfy their shares the pair is exactly as safe as under
the centralized QP. For identical point masses (QP1) w = 1/2. A unicycle's reach depends on its
state (at rest and side-on to the other robot it can do nothing), so QP2 splits a deficit (c < 0)
by capability: with kappa_i = max over i's box of a . u_i, w = kappa_i / (kappa_i + kappa_j), which
keeps each share feasible whenever the pair row alone is (|c| <= kappa_i + kappa_j); a surplus
(c >= 0) is split in half. Both robots compute w from states they both see. An obstacle cannot
act, so its row (c + a . u_i >= 0) is all the robot's. A robot
only sees robots within ``communication_radius``; beyond ``CascadedCBFShield.interaction_radius``
no row can bind, so a radius at least that large loses nothing.

Each robot's QP has two variables, so all N of them are solved in one compiled pass, exactly: each robot's
share rows are referenced through an index into the pair rows (``share_index``), gathered into a buffer, the
rows its reference violates first, and solved incrementally (``_planar_one``: when the optimum so far violates a
row, the new one is the projection of the reference onto that row's line, clipped by the earlier rows). QP2's
weight H is made the identity by scaling y = sqrt(H) u, and its box becomes four more half-planes; a robot's
QP2 rows that hold for every input in its box are left out (in the N = 1000 crossing's jam, two thirds of
them), which changes neither its QP's feasible set nor its optimum.
A robot whose QP1 is infeasible takes its least-violating candidate, by enumeration (``planar_enumerate``: the
reference, its projections onto the lines and the lines' crossings). The robots whose QP2 share is
infeasible re-solve in a second round against their neighbours' first-round inputs
(``Decentralized._second_round``), all together through the ladder of ``shields.qp``.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np

from ._compile import jit, registers_warm_up
from .barriers import PairConstraints, double_integrator_constraints, unicycle_constraints
from .config import ShieldConfig
from .linearization import feedback_linearize
from .passes import Pass
from .qp import CBFQP
from .unicycle import braking_input, unshielded_input
from .workspace import Workspace

_TOL = 1e-9  # row violation accepted in the planar QPs


def solve_planar_qps(reference, G, c, mask, least_violating: bool = True, size=None):
    """Solve N independent QPs  min |y - r|^2  s.t.  G_k . y + c_k >= 0 (k where mask), y in R^2.

    reference (N, 2), G (N, K, 2), c (N, K), mask (N, K) bool (padding rows False).
    Returns y (N, 2) and feasible (N,) bool; an infeasible robot gets its least-violating candidate,
    or, with ``least_violating=False`` (a caller that re-solves those robots), its reference.
    The exact incremental kernel solves every robot; the enumeration only the infeasible ones.
    ``size`` (N,): each robot's largest |c_k| for its feasibility tolerance ``_TOL`` (1 + size), when the caller
    has it (``shares`` over a box, which leaves out rows that cannot bind but counts them here); else from c.
    """
    size = _row_sizes(c, mask) if size is None else size
    y, feasible = planar_qps(reference, G, c, mask, _TOL, size)
    stuck = np.flatnonzero(~feasible)
    if stuck.size and not least_violating:
        y[stuck] = reference[stuck]
    elif stuck.size:
        y[stuck], feasible[stuck] = planar_enumerate(reference[stuck], G[stuck], c[stuck], mask[stuck], _TOL)
    return y, feasible


@jit
def _robot_tolerance(c, mask, r, tol):
    """Robot r's feasibility tolerance in the planar kernels: tol (1 + largest |c| of its own rows)."""
    scale = 0.0
    for k in range(c.shape[1]):
        if mask[r, k]:
            scale = max(scale, abs(c[r, k]))
    return tol * (1 + scale)


@jit
def _row_sizes(c, mask):
    """Each robot's largest |c_k| over its rows (N,): its feasibility tolerance is tol (1 + that)."""
    size = np.zeros(c.shape[0])
    for r in range(c.shape[0]):
        for k in range(c.shape[1]):
            if mask[r, k]:
                size[r] = max(size[r], abs(c[r, k]))
    return size


@jit
def _planar_one(rx, ry, G, c, count, eps, y, feasible, q):
    """Robot q's planar QP  min |y - r|^2  s.t.  G_k . y + c_k >= 0  over its rows k < count, accepted within
    eps: writes feasible[q], and y[q] when it is feasible (an infeasible robot's y is left as it was).

    Incremental: take the rows in order; when the optimum so far violates row k, the new optimum
    lies on row k's line (the objective is strictly convex), so it is the clipped projection of r
    onto that line, within the earlier rows: one 1-D interval per row, O(K^2) per robot instead of
    the enumeration's O(K^3)."""
    yx, yy = rx, ry
    for k in range(count):
        gx, gy = G[k, 0], G[k, 1]
        if gx * yx + gy * yy + c[k] >= -eps:
            continue
        norm2 = gx * gx + gy * gy
        if norm2 < 1e-300:  # 0 . y + c < 0: no input satisfies the row
            feasible[q] = False
            return
        shift = (gx * rx + gy * ry + c[k]) / norm2
        px, py = rx - shift * gx, ry - shift * gy  # r projected on the line
        norm = math.sqrt(norm2)
        dx, dy = -gy / norm, gx / norm  # along the line
        lo, hi = -np.inf, np.inf
        for m in range(k):
            s = G[m, 0] * dx + G[m, 1] * dy
            v = G[m, 0] * px + G[m, 1] * py + c[m]
            if abs(s) < 1e-12:
                if v < -eps:
                    lo, hi = np.inf, -np.inf
                    break
            elif s > 0:
                lo = max(lo, -v / s)
            else:
                hi = min(hi, -v / s)
        if lo > hi + eps:
            feasible[q] = False
            return
        t = min(max(0.0, lo), hi) if lo <= hi else 0.5 * (lo + hi)
        yx, yy = px + t * dx, py + t * dy
    feasible[q] = True
    y[q, 0], y[q, 1] = yx, yy


@jit
def planar_qps(reference, G, c, mask, tol, size):
    """``solve_planar_qps`` for the feasible robots: min |y - r|^2 s.t. G_k . y + c_k >= 0, robot r's rows accepted
    within tol (1 + size[r]), each robot by ``_planar_one`` over its masked rows in order. Returns y (N, 2) and
    feasible (N,); an infeasible robot's y is meaningless (the caller replaces it with the enumeration's
    least-violating candidate)."""
    n, k_max = c.shape
    y = reference.copy()
    feasible = np.empty(n, dtype=np.bool_)  # _planar_one writes every robot
    rows, values = np.empty((k_max, 2)), np.empty(k_max)
    for r in range(n):
        count = 0
        for k in range(k_max):
            if mask[r, k]:
                rows[count, 0], rows[count, 1], values[count] = G[r, k, 0], G[r, k, 1], c[r, k]
                count += 1
        _planar_one(reference[r, 0], reference[r, 1], rows, values, count, tol * (1 + size[r]), y, feasible, r)
    return y, feasible


@jit
def _planar_candidate(G, c, order, count, r, yx, yy, rx, ry, eps, best):
    """Score candidate (yx, yy) of robot r against best = [violation, distance, x, y, feasible] over its rows
    order[:count]. The loop stops at the first row that settles that the candidate cannot win (a feasible best
    needs a closer feasible candidate; an infeasible one, less violation): the same choice as scoring every row,
    since the violation only grows over the rows. That row then goes first, so the next candidates meet it early."""
    distance = (yx - rx) ** 2 + (yy - ry) ** 2
    feasible_best = best[4] == 1.0
    if feasible_best and not distance < best[1]:
        return
    bound = best[0] + 1e-12 * best[1]
    violation = 0.0
    for p in range(count):
        k = order[p]
        violation = max(violation, -(G[r, k, 0] * yx + G[r, k, 1] * yy + c[r, k]))
        if violation > eps and (feasible_best or violation + 1e-12 * distance >= bound):
            if p:
                order[1 : p + 1] = order[:p].copy()
                order[0] = k
            return
    ok = violation <= eps
    if ok or violation + 1e-12 * distance < bound:  # an infeasible best here: a feasible one returned above
        best[0], best[1], best[2], best[3], best[4] = violation, distance, yx, yy, 1.0 if ok else 0.0


_BOUND_ROWS = 6  # rows (those that last ruled candidates out) whose violations bound a whole line's candidates


@jit
def _line_bound(G, c, order, count, r, p, px, py, dx, dy):
    """A lower bound on the violation of every point of robot r's line p (through (px, py) along (dx, dy)): the
    least, over the line, of the largest violation of the first ``_BOUND_ROWS`` rows of ``order``. In the line's
    parameter each row's violation is max(0, affine); the least of their maximum is 0, a flat row's violation, or
    the crossing of a rising and a falling one (a one-dimensional LP over two rows), whichever is largest."""
    bound = 0.0
    m = min(count, _BOUND_ROWS)
    for u in range(m):
        k = order[u]
        if k == p:
            continue
        au = -(G[r, k, 0] * px + G[r, k, 1] * py + c[r, k])  # violation = au + su t before the max with 0
        su = -(G[r, k, 0] * dx + G[r, k, 1] * dy)
        if abs(su) <= 1e-12:
            bound = max(bound, au)
            continue
        if su < 0.0:
            continue  # each rising row meets each falling one below
        for w in range(m):
            q = order[w]
            if q == p:
                continue
            aw = -(G[r, q, 0] * px + G[r, q, 1] * py + c[r, q])
            sw = -(G[r, q, 0] * dx + G[r, q, 1] * dy)
            if sw < -1e-12:
                t = (aw - au) / (su - sw)
                bound = max(bound, au + su * t)
    return bound


@jit
def planar_enumerate(reference, G, c, mask, tol):
    """The planar QP of every robot by enumeration over every masked row: the closest feasible candidate (the reference,
    its projection on each line, each crossing of two lines), else the least-violating one.

    Each candidate is scored only until it is out of the running (``_planar_candidate``), starting from the rows most
    violated at the reference, and a line whose every point violates those rows beyond the winning threshold
    (``_line_bound``) is skipped with its crossings. The same answers (session 14, against the exhaustive
    enumeration); on the jam of the N = 1000 crossing, 62 robots with about 190 rows each took 150-220 ms before and
    3.7 ms after, 436 robots with 330 rows each 6.9 s and 49 ms."""
    n, k_max = c.shape
    y = np.empty((n, 2))
    feasible = np.empty(n, dtype=np.bool_)
    best = np.empty(5)
    value = np.empty(k_max)
    rows = np.empty(k_max, dtype=np.int64)
    for r in range(n):
        eps = _robot_tolerance(c, mask, r, tol)
        rx, ry = reference[r, 0], reference[r, 1]
        count = 0
        for k in range(k_max):
            if mask[r, k]:
                rows[count] = k
                value[count] = G[r, k, 0] * rx + G[r, k, 1] * ry + c[r, k]
                count += 1
        order = rows[:count][np.argsort(value[:count], kind="mergesort")]
        best[0], best[1], best[4] = np.inf, np.inf, 0.0
        _planar_candidate(G, c, order, count, r, rx, ry, rx, ry, eps, best)
        for p in range(k_max):
            if not mask[r, p]:
                continue
            gx, gy = G[r, p, 0], G[r, p, 1]
            norm2 = max(gx * gx + gy * gy, 1e-300)
            shift = (gx * rx + gy * ry + c[r, p]) / norm2
            px, py = rx - shift * gx, ry - shift * gy
            # every candidate left on line p (its projection, its crossings with later rows) violates at least the
            # line's bound: past the winning threshold by more than the tolerance, none can win
            norm = np.sqrt(norm2)
            threshold = eps if best[4] == 1.0 else max(eps, best[0] + 1e-12 * best[1])
            if _line_bound(G, c, order, count, r, p, px, py, -gy / norm, gx / norm) > threshold + eps:
                continue
            _planar_candidate(G, c, order, count, r, px, py, rx, ry, eps, best)
            for q in range(p + 1, k_max):
                if not mask[r, q]:
                    continue
                det = gx * G[r, q, 1] - gy * G[r, q, 0]
                if abs(det) <= 1e-12:
                    continue
                vx = (-c[r, p] * G[r, q, 1] + c[r, q] * gy) / det  # g_p . v = -c_p, g_q . v = -c_q
                vy = (-gx * c[r, q] + G[r, q, 0] * c[r, p]) / det
                _planar_candidate(G, c, order, count, r, vx, vy, rx, ry, eps, best)
        y[r, 0], y[r, 1], feasible[r] = best[2], best[3], best[4] == 1.0
    return y, feasible


@jit
def _share_binds(share, ax, ay, lox, loy, hix, hiy, box):
    """Whether a share row share + (ax, ay) . u >= 0 may fail for some u in the box [lox, hix] x [loy, hiy] (always,
    without a ``box``): its least value there, share + sum_k min(a_k lo_k, a_k hi_k), is below zero."""
    return not box or share + min(ax * lox, ax * hix) + min(ay * loy, ay * hiy) < 0.0


@jit
def _share_counts(i, j, a, b, c, keep, w, n_robots, lo, hi, box, binds):
    """``shares``' first pass: which shares each robot gets (``binds`` (M, 2), robot i's then robot j's, written for
    every row), how many (N,) and each robot's largest |c| over every share (N,). With a ``box`` (lo, hi (N, 2)) a
    share that holds for every input in its robot's box is left out (``_share_binds``)."""
    count = np.zeros(n_robots, dtype=np.int64)
    size = np.zeros(n_robots)
    for r in range(i.shape[0]):
        binds[r, 0] = binds[r, 1] = False
        if not keep[r]:
            continue
        for side in range(2 if j[r] >= 0 else 1):
            q = i[r] if side == 0 else j[r]
            coefficient = a[r] if side == 0 else b[r]
            share = ((w[r] if j[r] >= 0 else 1.0) if side == 0 else 1.0 - w[r]) * c[r]
            size[q] = max(size[q], abs(share))
            if _share_binds(share, coefficient[0], coefficient[1], lo[q, 0], lo[q, 1], hi[q, 0], hi[q, 1], box):
                binds[r, side] = True
                count[q] += 1
    return count, size


@jit
def _share_entries(i, j, binds, count):
    """``share_index``'s second pass: each robot's offset into the entries (N + 1,) and the entries (2 M', int32),
    2 r + side for robot i's share of row r (side 0) or robot j's (side 1), in the numpy order: first the rows
    where the robot is i, then those where it is j, each in row order."""
    n_robots = count.shape[0]
    start = np.zeros(n_robots + 1, dtype=np.int64)
    for q in range(n_robots):
        start[q + 1] = start[q] + count[q]
    entries = np.empty(start[n_robots], dtype=np.int32)
    fill = start[:-1].copy()
    for side in range(2):
        for r in range(i.shape[0]):
            if binds[r, side]:
                q = i[r] if side == 0 else j[r]
                entries[fill[q]] = 2 * r + side
                fill[q] += 1
    return start, entries


@jit
def _gather(j, a, b, c, w, scale, start, entries, q, box, lo, hi, G, out):
    """Robot q's share rows into G (K, 2) and out (K,), then (with a ``box``) its box's four rows in y = scale u:
    y_0 - scale_0 lo_0 >= 0, -y_0 + scale_0 hi_0 >= 0, then the same for y_1. Returns how many rows.

    An entry 2 r + side is robot i's share of row r, w c + a . u_i >= 0 (all of c for an obstacle row, j < 0), or
    robot j's, (1 - w) c + b . u_j >= 0, the coefficients divided by ``scale``. (Written out here, not in a helper
    per row: a compiled call per row with array arguments cost 90 ns in reference counting, 40x the row's work.)"""
    count = 0
    for e in range(start[q], start[q + 1]):
        r, side = entries[e] >> 1, entries[e] & 1
        if side == 0:
            G[count, 0], G[count, 1], out[count] = a[r, 0] / scale[0], a[r, 1] / scale[1], c[r]
            if j[r] >= 0:
                out[count] *= w[r]
        else:
            G[count, 0], G[count, 1], out[count] = b[r, 0] / scale[0], b[r, 1] / scale[1], (1.0 - w[r]) * c[r]
        count += 1
    if box:
        for d in range(2):
            for sign in (1.0, -1.0):
                G[count, 0], G[count, 1] = (sign, 0.0) if d == 0 else (0.0, sign)
                out[count] = -scale[d] * lo[q, d] if sign > 0 else scale[d] * hi[q, d]
                count += 1
    return count


@jit
def _violated_first(G, out, count, rx, ry, spare_G, spare_out):
    """Robot's rows G (K, 2), out (K,) reordered in place for ``_planar_one``: those the reference (rx, ry) violates
    first, the most violated of them at the front, then the others in their order (spare_G, spare_out: scratch of
    the same size).

    Any order gives the same optimum (to rounding), but the incremental solve's cost is a pass over the earlier rows
    for each row it projects on: on the N = 1000 crossing's calm states (177 rows per robot, 33 violated at the
    reference) the natural order made 790,000 such steps, this one 65,000 (session 17)."""
    front, back, worst, at = 0, 0, 0.0, -1
    for k in range(count):
        gx, gy, ck = G[k, 0], G[k, 1], out[k]
        v = gx * rx + gy * ry + ck
        if v < 0.0:
            if v < worst:
                worst, at = v, front
            G[front, 0], G[front, 1], out[front] = gx, gy, ck  # front <= k: nothing unread is overwritten
            front += 1
        else:
            spare_G[back, 0], spare_G[back, 1], spare_out[back] = gx, gy, ck
            back += 1
    for k in range(back):
        G[front + k, 0], G[front + k, 1], out[front + k] = spare_G[k, 0], spare_G[k, 1], spare_out[k]
    if at > 0:
        for d in range(2):
            G[0, d], G[at, d] = G[at, d], G[0, d]
        out[0], out[at] = out[at], out[0]


@jit
def _box_sizes(lo, hi, scale, size):
    """Each robot's size (its tolerance's scale) grown to its box rows' |c| (in place)."""
    for q in range(size.shape[0]):
        for d in range(2):
            size[q] = max(size[q], abs(scale[d] * lo[q, d]), abs(scale[d] * hi[q, d]))


@jit
def _planar_shares(reference, j, a, b, c, w, scale, start, entries, box, lo, hi, tol, size):
    """``planar_qps`` on the rows of a ``ShareIndex``, each robot's gathered into a buffer in turn (``_gather``)
    rather than into (N, K) arrays, the rows its reference violates first (``_violated_first``): the same optimum
    as on the padded rows, to rounding."""
    n = reference.shape[0]
    k_max = 4 if box else 0
    for q in range(n):
        k_max = max(k_max, start[q + 1] - start[q] + (4 if box else 0))
    rows, values = np.empty((max(k_max, 1), 2)), np.empty(max(k_max, 1))
    spare_rows, spare_values = np.empty_like(rows), np.empty_like(values)
    y = reference.copy()
    feasible = np.empty(n, dtype=np.bool_)  # _planar_one writes every robot
    for q in range(n):
        count = _gather(j, a, b, c, w, scale, start, entries, q, box, lo, hi, rows, values)
        _violated_first(rows, values, count, reference[q, 0], reference[q, 1], spare_rows, spare_values)
        _planar_one(reference[q, 0], reference[q, 1], rows, values, count, tol * (1 + size[q]), y, feasible, q)
    return y, feasible


@jit
def _padded(j, a, b, c, w, scale, start, entries, robots, box, lo, hi):
    """The share rows of ``robots`` as padded arrays: G (R, K, 2), c (R, K), mask (R, K)."""
    k_max = 1
    for p in range(robots.shape[0]):
        q = robots[p]
        k_max = max(k_max, start[q + 1] - start[q] + (4 if box else 0))
    G, out = np.zeros((robots.shape[0], k_max, 2)), np.zeros((robots.shape[0], k_max))
    mask = np.zeros((robots.shape[0], k_max), dtype=np.bool_)
    for p in range(robots.shape[0]):
        count = _gather(j, a, b, c, w, scale, start, entries, robots[p], box, lo, hi, G[p], out[p])
        mask[p, :count] = True
    return G, out, mask


@jit
def _capability_split(i, j, a, b, c, lo, hi):
    """``capability_split`` row by row: kappa_i, kappa_j = max of a . u_i, b . u_j over their robots' boxes,
    clipped at 0."""
    w = np.empty(i.shape[0])
    for r in range(i.shape[0]):
        if c[r] >= 0.0:
            w[r] = 0.5
            continue
        p, q = i[r], max(j[r], 0)
        kappa_i, kappa_j = 0.0, 0.0
        for k in range(2):
            kappa_i += max(a[r, k] * lo[p, k], a[r, k] * hi[p, k])
            kappa_j += max(b[r, k] * lo[q, k], b[r, k] * hi[q, k])
        kappa_i, kappa_j = max(kappa_i, 0.0), max(kappa_j, 0.0)
        total = kappa_i + kappa_j
        w[r] = kappa_i / total if total > 0.0 else 0.5
    return w


def capability_split(cons, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Robot i's fraction w (M,) of each row's c: half of a surplus, a deficit in proportion to reach."""
    return _capability_split(cons.i, cons.j, cons.a, cons.b, cons.c, lo, hi)


class ShareIndex(NamedTuple):
    """Every robot's share rows (``share_index``), by reference into the pair rows rather than copied out.

    Robot q's rows are ``entries[start[q]:start[q + 1]]``, each 2 r + side of pair row r (``_gather``), then,
    when ``bounded``, its box's four rows (``_gather``). ``size`` (N,): its largest |c| over every row it was
    given (those left out and the box's too), which its feasibility tolerance scales by."""

    cons: PairConstraints
    split: np.ndarray  # (M,) robot i's fraction of c
    scale: np.ndarray  # (2,) the coefficients come divided by it (y = scale u)
    start: np.ndarray  # (N + 1,)
    entries: np.ndarray  # (S,) int32
    size: np.ndarray  # (N,)
    bounded: bool
    lo: np.ndarray  # (N, 2) the box in u, read only when bounded
    hi: np.ndarray

    def padded(self, robots: np.ndarray | None = None):
        """The rows of ``robots`` (default: all) as padded arrays (G (R, K, 2), c (R, K), mask (R, K)), the box's four
        rows last."""
        robots = np.arange(self.size.shape[0]) if robots is None else np.asarray(robots, dtype=np.int64)
        cons = self.cons
        args = (cons.j, cons.a, cons.b, cons.c, self.split, self.scale, self.start, self.entries)
        return _padded(*args, robots, self.bounded, self.lo, self.hi)

    def solve(self, reference, least_violating: bool = True):
        """``solve_planar_qps`` on these rows: y (N, 2) and feasible (N,), the same optimum as on ``padded()`` (to
        rounding: the rows go in another order, ``_planar_shares``)."""
        cons = self.cons
        args = (cons.j, cons.a, cons.b, cons.c, self.split, self.scale, self.start, self.entries)
        y, feasible = _planar_shares(reference, *args, self.bounded, self.lo, self.hi, _TOL, self.size)
        stuck = np.flatnonzero(~feasible)
        if stuck.size and not least_violating:
            y[stuck] = reference[stuck]
        elif stuck.size:
            G, c, mask = self.padded(stuck)
            y[stuck], feasible[stuck] = planar_enumerate(reference[stuck], G, c, mask, _TOL)
        return y, feasible


def share_index(
    cons,
    n_robots: int,
    communication: np.ndarray | None = None,
    split: np.ndarray | None = None,
    scale: np.ndarray | None = None,
    box: tuple[np.ndarray, np.ndarray] | None = None,
) -> ShareIndex:
    """Split pair rows into per-robot rows, as a ``ShareIndex``.

    ``cons`` is a ``PairConstraints``; ``communication`` (M,) bool marks the rows both robots can
    see (robot pairs only; obstacle rows are always kept); ``split`` (M,) is robot i's fraction of c
    (default 1/2). ``scale`` (2,): the coefficients come divided by it (a change of variables y = scale u).
    ``box`` (lo, hi), each (N, 2) in u: the planar QP's own bounds (QP2's). A robot's rows that hold for every input in
    its box are then left out, which leaves its QP's feasible set and optimum as they are, and the box's four rows
    come last (in y).

    The rows are referenced, not copied: in the N = 1000 crossing's calm phase (177 rows per robot) the padded
    (N, K) arrays were 6 MB of fresh pages per call, whose page faults cost more than the kernels (session 17).
    """
    robot = cons.j >= 0
    m = cons.c.shape[0]
    keep = np.ones(m, dtype=bool) if communication is None else (communication | ~robot)
    w = np.full(m, 0.5) if split is None else np.ascontiguousarray(split, dtype=float)
    scale = np.ones(2) if scale is None else np.asarray(scale, dtype=float)
    bounded = box is not None
    lo, hi = (np.zeros((n_robots, 2)), np.zeros((n_robots, 2))) if box is None else box  # read only when bounded
    binds = np.empty((m, 2), dtype=bool)
    count, size = _share_counts(cons.i, cons.j, cons.a, cons.b, cons.c, keep, w, n_robots, lo, hi, bounded, binds)
    start, entries = _share_entries(cons.i, cons.j, binds, count)
    if bounded:
        _box_sizes(lo, hi, scale, size)
    return ShareIndex(cons, w, scale, start, entries, size, bounded, lo, hi)


def shares(cons, n_robots: int, communication=None, split=None, scale=None, box=None):
    """``share_index``'s rows as padded arrays: (G (N, K, 2), c (N, K), mask (N, K), size (N,)), each robot's rows
    in the numpy order (those where it is i, then those where it is j), the box's four rows last."""
    index = share_index(cons, n_robots, communication, split, scale, box)
    return (*index.padded(), index.size)


class Decentralized:
    """Mode "decentralized" as a strategy of ``CascadedCBFShield``: per-robot QP1 and QP2 on each robot's share.

    It has the centralized strategy's contract (``solve`` returns a ``passes.Pass``); a robot's rows are the
    ones it sees within ``communication_radius`` (obstacle rows always).
    """

    def __init__(self, config: ShieldConfig) -> None:
        self.config = config
        self._joint = CBFQP(config.H, config.solver, config.relax_penalty)  # rounds 2-3, cold every time
        self.work = Workspace()  # the rows' arrays of QP1 and QP2, reused from call to call

    def reset(self) -> None:  # nothing that shapes an answer is kept between calls (the workspace: scratch only)
        return None

    def solve(self, states, u_nominal, rows, alpha_h, bounds) -> Pass:
        cfg = self.config
        n = states.shape[0]
        robot = rows.j >= 0
        seen = robot & (rows.distance <= cfg.communication_radius)  # the pairs both robots see
        u_qp1, ok1 = share_index(double_integrator_constraints(rows, alpha_h, self.work), n, seen).solve(u_nominal)
        t_qp1 = time.perf_counter()
        u_fl = feedback_linearize(states, u_qp1, cfg)
        t_fl = time.perf_counter()
        lo, hi = bounds
        cons2 = unicycle_constraints(rows, states, alpha_h, self.work)
        scale = np.sqrt(np.asarray(cfg.H, dtype=float))  # y = sqrt(H) u turns H into the identity
        split = capability_split(cons2, lo, hi)
        qp2 = share_index(cons2, n, seen, split, scale, bounds)  # the box's 4 rows last
        y, ok2 = qp2.solve(u_fl * scale, least_violating=False)  # rounds 2-3 re-solve ~ok2
        u = np.clip(y / scale, lo, hi)
        qp2_status = "optimal"
        if not ok2.all():
            # round 2 stops at its exact rung: when it is infeasible round 3 re-solves every robot it did
            u, qp2_status = self._second_round(cons2, seen, ~ok2, u, u_fl, states, bounds, relax=False)
            if qp2_status != "optimal":  # third round: the stuck robots and their neighbours together
                near = _neighbourhood(cons2.i, cons2.j, seen, ~ok2)
                u, qp2_status = self._second_round(cons2, seen, near, u, u_fl, states, bounds)
        unshielded = unshielded_input(states, u_nominal, cfg, bounds)
        qp1_status = "optimal" if ok1.all() else "relaxed"
        extra = {"infeasible_robots": ~ok2}
        return Pass(u_qp1, qp1_status, 0.0, u_fl, u, qp2_status, 0.0, unshielded, t_qp1, t_fl, extra)

    def _second_round(self, cons, seen, stuck, u, u_fl, states, bounds, relax=True):
        """The robots ``stuck`` re-solve QP2 jointly against the planned inputs of everyone else.

        A row between a re-solving robot i and a settled robot j becomes i's alone with c + b . u_j
        (j's planned input met j's share, so this asks no more of i than its own share did); rows
        between two re-solving robots stay joint. It is one call of the centralized ladder over the
        re-solving robots (relaxed with the box hard, then braking), so a pair is safe whenever that
        QP is feasible. Round 2 re-solves the robots whose share was infeasible; round 3, if still
        needed, those robots together with their neighbours. Without ``relax`` the joint QP stops at its exact
        rung (round 2: round 3 replaces every input a relaxed round 2 would have given).
        """
        local = PairConstraints(*_joint_rows(cons.i, cons.j, cons.a, cons.b, cons.c, seen, stuck, u))
        lo, hi = bounds
        result = self._joint.solve(local, u_fl, lo, hi, relax=relax)
        u = u.copy()
        if result.x is None:
            if relax:  # the last rung; a failed round 2 leaves its robots to round 3
                u[stuck] = braking_input(states[stuck], self.config, (lo[stuck], hi[stuck]))
            return u, "failed"
        u[stuck] = result.x[stuck]
        return u, "optimal" if result.status == "optimal" else "relaxed"


@jit
def _neighbourhood(i, j, seen, stuck):
    """The ``stuck`` robots and every robot in a pair row with one of them that both see (N,) bool."""
    near = stuck.copy()
    for r in range(i.shape[0]):
        p, q = i[r], j[r]
        if q >= 0 and seen[r]:
            if stuck[p]:
                near[q] = True
            if stuck[q]:
                near[p] = True
    return near


@jit
def _joint_rows(i, j, a, b, c, seen, stuck, u):
    """``Decentralized._second_round``'s rows (i, j, a, b, c), compacted: every row of a ``stuck`` robot (a robot
    pair's only when both robots see each other, ``seen``), the stuck robot first; a row whose partner is settled
    becomes the stuck robot's alone (j = -1) with c + b . u_partner."""
    m = i.shape[0]
    keep = np.zeros(m, dtype=np.bool_)
    for r in range(m):
        robot = j[r] >= 0
        keep[r] = (stuck[i[r]] or (robot and stuck[j[r]])) and (seen[r] or not robot)
    count = np.count_nonzero(keep)
    oi, oj, oa, ob, oc = (np.empty(count, dtype=i.dtype), np.empty(count, dtype=j.dtype), np.empty((count, 2)),
                          np.empty((count, 2)), np.empty(count))  # fmt: skip
    k = 0
    for r in range(m):
        if not keep[r]:
            continue
        p, q, first, second = i[r], j[r], a[r], b[r]
        if q >= 0 and not stuck[p]:  # the partner is the stuck one: it goes first
            p, q, first, second = q, p, second, first
        value = c[r]
        if q >= 0 and not stuck[q]:  # a settled partner: its planned input is fixed
            value += second[0] * u[q, 0] + second[1] * u[q, 1]
            q = -1
        oi[k], oj[k], oc[k] = p, q, value
        oa[k, 0], oa[k, 1], ob[k, 0], ob[k, 1] = first[0], first[1], second[0], second[1]
        k += 1
    return oi, oj, oa, ob, oc


@registers_warm_up
def _warm_up() -> None:
    i, j = np.array([0, 0], dtype=np.intp), np.array([1, -1], dtype=np.intp)
    u, keep = np.ones((2, 2)), np.ones(2, dtype=np.bool_)
    cons = PairConstraints(i, j, np.ones((2, 2)), -np.ones((2, 2)), -np.ones(2))
    for box in (None, (-u, u)):
        index = share_index(cons, 2, keep, None, None, box)
        index.solve(u)  # the enumeration too: the rows are infeasible at 0 . u - 1 >= 0 for the obstacle row
        G, c, mask = index.padded()
    planar_qps(u, G, c, mask, _TOL, _row_sizes(c, mask))
    planar_enumerate(u, G, c, mask, _TOL)
    _capability_split(i, j, np.ones((2, 2)), -np.ones((2, 2)), -np.ones(2), -u, u)
    _joint_rows(i, j, np.ones((2, 2)), -np.ones((2, 2)), np.ones(2), keep, keep, u)
    _neighbourhood(i, j, keep, keep)
