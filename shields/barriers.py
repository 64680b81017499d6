"""Barrier functions h and the rows of h_dot that are linear in the input, for both robot models.

A constraint row reads  drift + coeff . u + alpha(h) >= 0, where u is the stacked input of the
swarm. ``drift`` collects every term of h_dot that does not depend on the input (L_f h).
Pair arrays are ``(M,)``; an obstacle row has ``j == -1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from ._compile import jit, registers_warm_up
from .workspace import Workspace

_EPS_DISTANCE = 1e-9  # [m] below this two centres count as coincident
_FALLBACK_NORMAL = np.array([1.0, 0.0])  # separation direction used for coincident centres


@jit
def _headway_kernel(positions, velocities, obstacles, i, j, oi, oc, safe_distance, headway, eps_distance):
    """The rows of (14) (``headway_rows``): robot pairs (i, j), then robot-obstacle pairs (oi, oc).

    Returns (h, drift, normal, distance); an obstacle is a static point with keep distance D_s/2 + r.
    """
    m_pairs, m_obst = i.shape[0], oi.shape[0]
    m = m_pairs + m_obst
    h = np.empty(m)
    distance = np.empty(m)
    drift = np.empty(m)
    normal = np.empty((m, 2))
    for r in range(m):
        a = i[r] if r < m_pairs else oi[r - m_pairs]
        vxa, vya = velocities[a, 0], velocities[a, 1]
        if r < m_pairs:
            b = j[r]
            dx, dy = positions[a, 0] - positions[b, 0], positions[a, 1] - positions[b, 1]
            dvx, dvy = vxa - velocities[b, 0], vya - velocities[b, 1]
            keep = safe_distance
        else:
            o = oc[r - m_pairs]
            dx, dy = positions[a, 0] - obstacles[o, 0], positions[a, 1] - obstacles[o, 1]
            dvx, dvy = vxa, vya
            keep = safe_distance / 2 + obstacles[o, 2]
        dist = math.sqrt(dx * dx + dy * dy)  # hypot's overflow guard costs ~2x here; |dp| is far from overflow
        if dist < eps_distance:
            dist, nx, ny = eps_distance, 1.0, 0.0
        else:
            nx, ny = dx / dist, dy / dist
        ndv = nx * dvx + ny * dvy
        h[r] = dist - keep + headway * ndv
        drift[r] = ndv + headway * (dvx * dvx + dvy * dvy - ndv * ndv) / dist
        normal[r, 0], normal[r, 1] = nx, ny
        distance[r] = dist
    return h, drift, normal, distance


@jit
def _headway_of_states(states, obstacles, i, j, oi, oc, safe_distance, headway, eps_distance):
    """``_headway_kernel`` on unicycle states (N, 4): one cos and sin per robot for the velocities."""
    n = states.shape[0]
    velocities = np.empty((n, 2))
    for k in range(n):
        velocities[k, 0] = states[k, 2] * math.cos(states[k, 3])
        velocities[k, 1] = states[k, 2] * math.sin(states[k, 3])
    return _headway_kernel(states[:, :2], velocities, obstacles, i, j, oi, oc, safe_distance, headway, eps_distance)


@dataclass(frozen=True)
class BarrierRows:
    """Barrier values and input-affine derivative terms of M pair/obstacle constraints."""

    i: np.ndarray  # (M,) int, first robot of the row
    j: np.ndarray  # (M,) int, second robot, -1 for an obstacle
    h: np.ndarray  # (M,) barrier value
    drift: np.ndarray  # (M,) input-free part of h_dot
    normal: np.ndarray  # (M, 2) unit vector from j (or the obstacle) to i
    gain: float  # h_dot contains gain * normal . (p_ddot_i - p_ddot_j)
    distance: np.ndarray  # (M,) |dp| (the sampled-data margin of ``shields.sampled`` needs it)
    # (M,) int, the obstacle of an obstacle row (its index in ``obstacles``), -1 for a robot pair; None without
    # obstacle rows. It names an obstacle row across calls (``qp.row_keys``) whatever rows are posed
    obstacle: np.ndarray | None = None

    @property
    def unsafe(self) -> bool:
        """Whether some barrier is already below zero (an unsafe start: its QPs are likely infeasible, a hint for
        ``qp.CBFQP.solve``)."""
        return bool(self.h.shape[0] and self.h.min() < 0.0)

    def __len__(self) -> int:
        return self.h.shape[0]


def cartesian(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 2) and Cartesian velocities (N, 2) of unicycle states (N, 4) [x, y, v, phi]."""
    phi = states[:, 3]
    velocities = np.empty((states.shape[0], 2))
    np.multiply(states[:, 2], np.cos(phi), out=velocities[:, 0])
    np.multiply(states[:, 2], np.sin(phi), out=velocities[:, 1])
    return states[:, :2], velocities


def candidate_pairs(
    positions: np.ndarray, radius: float | None, dense_below: int, n_swarms: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs i < j that may interact: all of them for a small swarm, else those within ``radius``.

    ``positions`` (B * N, 2) may stack ``n_swarms`` swarms of N robots; pairs never cross swarms.
    The k-d tree keeps large swarms O(N) in memory and close to O(N log N) in time.
    """
    n = positions.shape[0] // n_swarms
    if n < dense_below or radius is None or not np.isfinite(radius):
        i, j = _all_pairs(n)
        if n_swarms == 1:
            return i, j
        offset = (n * np.arange(n_swarms))[:, None]
        return (i + offset).ravel(), (j + offset).ravel()
    points = positions
    if n_swarms > 1:  # a third coordinate puts each swarm out of the others' reach
        swarm = np.repeat(np.arange(n_swarms), n) * (2 * radius + 1.0)
        points = np.column_stack((positions, swarm))
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")  # (M, 2), i < j
    i, j = np.ascontiguousarray(pairs.T)  # C-contiguous, as every kernel is compiled (and warmed up) for
    return i, j


def batch_obstacle_pairs(n_swarms: int, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """(robot, obstacle) indices pairing each of B swarms' N robots with its own M obstacles.

    Robots are numbered swarm-major over B N, obstacles over the flattened (B M, 3) array.
    """
    robot = np.repeat(np.arange(n_swarms * n), m)
    return robot, (robot // n) * m + np.tile(np.arange(m), n_swarms * n)


@lru_cache(maxsize=64)
def _all_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    # shared between calls and never written; left writeable so the kernels see one array type
    return np.triu_indices(n, k=1)


def _relative(dp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (M,) and unit normal (M, 2) of relative positions dp (M, 2); coincident -> fixed normal."""
    dist = np.hypot(dp[:, 0], dp[:, 1])
    coincident = dist < _EPS_DISTANCE
    if coincident.any():
        dist = np.where(coincident, _EPS_DISTANCE, dist)
        normal = dp / dist[:, None]
        normal[coincident] = _FALLBACK_NORMAL
        return dist, normal
    return dist, dp / dist[:, None]


def _stack_rows(positions, velocities, layout, safe_distance):
    """Relative position/velocity and the distance each row must keep, for the rows of ``layout`` (``_row_layout``'s
    robot pairs, then obstacle rows). Obstacles are static points (zero velocity): keep = D_s/2 + (D_s/2 for a
    robot, r for an obstacle)."""
    rows_i, rows_j, oi, oc, obstacles = layout
    if not obstacles.shape[0]:
        dp, dv = positions[rows_i] - positions[rows_j], velocities[rows_i] - velocities[rows_j]
        return rows_i, rows_j, dp, dv, safe_distance
    n, pairs = positions.shape[0], rows_i.shape[0] - oi.shape[0]
    other = np.concatenate((rows_j[:pairs], n + oc))
    points = np.concatenate((positions, obstacles[:, :2]))
    speeds = np.concatenate((velocities, np.zeros((obstacles.shape[0], 2))))
    share = np.concatenate((np.full(n, safe_distance / 2), obstacles[:, 2]))
    dp = points[rows_i] - points[other]  # (M, 2)
    dv = speeds[rows_i] - speeds[other]
    return rows_i, rows_j, dp, dv, safe_distance / 2 + share[other]


def _obstacle_layout(n: int, m: int, i: np.ndarray, j: np.ndarray):
    """Row indices of the robot pairs (i, j) followed by every robot x every obstacle (cached for all pairs)."""
    if i.shape[0] == n * (n - 1) // 2 and n < 256:
        return _obstacle_layout_cached(n, m)
    oi = np.repeat(np.arange(n), m)
    other = np.concatenate((j, n + np.tile(np.arange(m), n)))
    return np.concatenate((i, oi)), other, np.where(other >= n, -1, other)


@lru_cache(maxsize=64)
def _obstacle_layout_cached(n: int, m: int):
    i, j = _all_pairs(n)
    oi = np.repeat(np.arange(n), m)
    other = np.concatenate((j, n + np.tile(np.arange(m), n)))
    return np.concatenate((i, oi)), other, np.where(other >= n, -1, other)  # shared: never written


def headway_rows(positions, velocities, i, j, obstacles, safe_distance, headway, obstacle_pairs=None) -> BarrierRows:
    """Headway-time ZCBF (14): h = |dp| - D_s - tau * (approach speed), and its derivative terms.

    With n = dp/|dp| the approach speed is -n.dv, so h = |dp| - D_s + tau n.dv and
    h_dot = n.dv + tau (|dv|^2 - (n.dv)^2) / |dp| + tau n.(p_ddot_i - p_ddot_j).
    """
    positions = np.ascontiguousarray(positions, dtype=float)
    velocities = np.ascontiguousarray(velocities, dtype=float)
    rows_i, rows_j, oi, oc, obstacles = _row_layout(positions.shape[0], i, j, obstacles, obstacle_pairs)
    out = _headway_kernel(positions, velocities, obstacles, i, j, oi, oc, safe_distance, headway, _EPS_DISTANCE)
    h, drift, normal, dist = out
    obstacle = _obstacle_index(i.shape[0], oc)
    return BarrierRows(rows_i, rows_j, h, drift, normal, headway, dist, obstacle)


_NO_OBSTACLES = np.zeros((0, 3))
_NO_INDEX = np.zeros(0, dtype=np.intp)


def _row_layout(n: int, i, j, obstacles, obstacle_pairs):
    """Rows' (i, j) for the robot pairs followed by the obstacle rows, the obstacle rows' (robot, obstacle)
    indices and the obstacles ((0, 3) when there are none), as the kernels take them."""
    if obstacles is None or not obstacles.shape[0]:
        return i, j, _NO_INDEX, _NO_INDEX, _NO_OBSTACLES
    obstacles = np.ascontiguousarray(obstacles, dtype=float)
    if obstacle_pairs is None:
        rows_i, other, rows_j = _obstacle_layout(n, obstacles.shape[0], i, j)
        return rows_i, rows_j, rows_i[i.shape[0] :], other[i.shape[0] :] - n, obstacles
    oi, oc = obstacle_pairs
    return np.concatenate((i, oi)), np.concatenate((j, np.full(oi.shape[0], -1))), oi, oc, obstacles


def _obstacle_index(n_pairs: int, oc: np.ndarray) -> np.ndarray | None:
    """``BarrierRows.obstacle``: -1 for the n_pairs robot pairs, then the obstacle rows' obstacles (None: none)."""
    if not oc.shape[0]:
        return None
    return np.concatenate((np.full(n_pairs, -1, dtype=np.intp), oc.astype(np.intp, copy=False)))


def headway_rows_of_states(states, i, j, obstacles, safe_distance, headway, obstacle_pairs=None) -> BarrierRows:
    """``headway_rows`` on unicycle states (N, 4): the same rows in the same order."""
    rows_i, rows_j, oi, oc, obstacles = _row_layout(states.shape[0], i, j, obstacles, obstacle_pairs)
    out = _headway_of_states(states, obstacles, i, j, oi, oc, safe_distance, headway, _EPS_DISTANCE)
    h, drift, normal, dist = out
    return BarrierRows(rows_i, rows_j, h, drift, normal, headway, dist, _obstacle_index(i.shape[0], oc))


def braking_rows(positions, velocities, i, j, obstacles, safe_distance, a_max, obstacle_pairs=None) -> BarrierRows:
    """Braking-distance CBF (12): h = n.dv + sqrt(2 da_max (|dp| - D_s)), da_max = 2 a_max for a pair.

    Undefined for |dp| < D_s; there the square root is evaluated at a tiny positive margin, so h
    stays finite and its derivative steep (the paper's point: h^I cannot recover from inside).
    """
    layout = _row_layout(positions.shape[0], i, j, obstacles, obstacle_pairs)
    obstacle = _obstacle_index(i.shape[0], layout[3])
    i, j, dp, dv, keep = _stack_rows(positions, velocities, layout, safe_distance)
    dist, normal = _relative(dp)
    da = np.where(j >= 0, 2 * a_max, a_max)  # an obstacle cannot brake
    margin = np.maximum(dist - keep, 1e-6)
    root = np.sqrt(2 * da * margin)
    ndv = np.einsum("mk,mk->m", normal, dv)
    h = ndv + np.where(dist - keep >= 0, root, -np.sqrt(2 * da * np.maximum(keep - dist, 0.0)))
    drift = (np.einsum("mk,mk->m", dv, dv) - ndv**2) / dist + da * ndv / root
    return BarrierRows(i=i, j=j, h=h, drift=drift, normal=normal, gain=1.0, distance=dist, obstacle=obstacle)


def barrier_rows(
    kind, positions, velocities, i, j, obstacles, safe_distance, headway, a_max, obstacle_pairs=None
) -> BarrierRows:
    """Dispatch to (14) or (12) by ``kind`` ("headway" or "braking")."""
    if kind == "headway":
        return headway_rows(positions, velocities, i, j, obstacles, safe_distance, headway, obstacle_pairs)
    return braking_rows(positions, velocities, i, j, obstacles, safe_distance, a_max, obstacle_pairs)


@jit
def pair_dense(i, j, a, b, n_robots):
    """The rows as a dense matrix over every robot (M, 2N): a at u_i and b at u_j (``PairConstraints.dense``)."""
    m = i.shape[0]
    out = np.zeros((m, 2 * n_robots))
    for r in range(m):
        out[r, 2 * i[r]] = a[r, 0]
        out[r, 2 * i[r] + 1] = a[r, 1]
        if j[r] >= 0:
            out[r, 2 * j[r]] = b[r, 0]
            out[r, 2 * j[r] + 1] = b[r, 1]
    return out


@jit
def pair_csc(i, j, a, b, scale, k, slack):
    """[scale A, slack I] in compressed sparse columns, A the rows' matrix over K robots (``PairConstraints.dense``)
    and, when ``slack`` is not 0, one more column per row holding ``slack`` at that row (the relaxed rung's slack
    variables): (data, row indices, column pointers) of the (M, 2K (+ M)) matrix, rows ascending in each column,
    a sparse backend's own format built without scipy's conversions."""
    m = i.shape[0]
    extra = m if slack != 0.0 else 0
    count = np.zeros(2 * k + extra + 1, dtype=np.int64)
    for r in range(m):
        count[2 * i[r] + 1] += 1
        count[2 * i[r] + 2] += 1
        if j[r] >= 0:
            count[2 * j[r] + 1] += 1
            count[2 * j[r] + 2] += 1
    for r in range(extra):
        count[2 * k + r + 1] = 1
    for col in range(2 * k + extra):
        count[col + 1] += count[col]
    fill = count[:-1].copy()
    data, rows = np.empty(count[-1]), np.empty(count[-1], dtype=np.int32)
    for r in range(m):
        for d in range(2):
            col = 2 * i[r] + d
            data[fill[col]], rows[fill[col]] = scale * a[r, d], r
            fill[col] += 1
            if j[r] >= 0:
                col = 2 * j[r] + d
                data[fill[col]], rows[fill[col]] = scale * b[r, d], r
                fill[col] += 1
    for r in range(extra):
        data[fill[2 * k + r]], rows[fill[2 * k + r]] = slack, r
    return data, rows, count.astype(np.int32)


@jit
def _row_value(c, a0, a1, b0, b1, ui0, ui1, uj0, uj1, pair):
    """One row of ``PairConstraints.residual``: c + a . u_i (+ b . u_j for a robot pair).

    Scalars in, not the arrays and a row index: a helper taking arrays is not hoisted by LLVM and
    made every row kernel about 5x slower (measured, 190 rows: 7.4 us against 1.3 us).
    """
    value = c + a0 * ui0 + a1 * ui1
    if pair:
        value += b0 * uj0 + b1 * uj1
    return value


@jit
def pair_residual(i, j, a, b, c, u):
    """c + a . u_i + b . u_j per row (M,) at inputs u (N, 2) (``PairConstraints.residual``)."""
    out = np.empty(i.shape[0])
    for r in range(i.shape[0]):
        p, q = i[r], max(j[r], 0)
        out[r] = _row_value(c[r], a[r, 0], a[r, 1], b[r, 0], b[r, 1], u[p, 0], u[p, 1], u[q, 0], u[q, 1], j[r] >= 0)
    return out


@jit
def pair_transpose(i, j, a, b, y, k):
    """A^T y (K, 2) for one value y (M,) per row, A the rows' matrix over K robots (``PairConstraints.dense``)."""
    out = np.zeros((k, 2))
    for r in range(i.shape[0]):
        p, q = i[r], j[r]
        out[p, 0] += a[r, 0] * y[r]
        out[p, 1] += a[r, 1] * y[r]
        if q >= 0:
            out[q, 0] += b[r, 0] * y[r]
            out[q, 1] += b[r, 1] * y[r]
    return out


@jit
def pair_normal(i, j, a, b, d, diagonal):
    """diag(diagonal) + A^T diag(d) A, dense (2K, 2K); only the lower triangle is written (Cholesky reads it).
    Each row adds d a a^T to its robot's 2 x 2 block, d b b^T to its partner's and d b a^T below the diagonal."""
    n = diagonal.shape[0]
    out = np.zeros((n, n))
    for k in range(n):
        out[k, k] = diagonal[k]
    for r in range(i.shape[0]):
        p, q, w = 2 * i[r], 2 * j[r], d[r]
        a0, a1 = a[r, 0], a[r, 1]
        out[p, p] += w * a0 * a0
        out[p + 1, p] += w * a1 * a0
        out[p + 1, p + 1] += w * a1 * a1
        if q < 0:
            continue
        b0, b1 = b[r, 0], b[r, 1]
        out[q, q] += w * b0 * b0
        out[q + 1, q] += w * b1 * b0
        out[q + 1, q + 1] += w * b1 * b1
        if q > p:  # the partner's rows are below the robot's
            out[q, p] += w * b0 * a0
            out[q, p + 1] += w * b0 * a1
            out[q + 1, p] += w * b1 * a0
            out[q + 1, p + 1] += w * b1 * a1
        else:
            out[p, q] += w * a0 * b0
            out[p, q + 1] += w * a0 * b1
            out[p + 1, q] += w * a1 * b0
            out[p + 1, q + 1] += w * a1 * b1
    return out


@jit
def any_violated(i, j, a, b, c, u):
    """Whether some row is negative at u (N, 2), stopping at the first violated one."""
    for r in range(i.shape[0]):
        p, q = i[r], max(j[r], 0)
        if _row_value(c[r], a[r, 0], a[r, 1], b[r, 0], b[r, 1], u[p, 0], u[p, 1], u[q, 0], u[q, 1], j[r] >= 0) < 0.0:
            return True
    return False


@jit
def unicycle_row(nx, ny, x, y, v, gain):
    """gain [n . e, v n . e_perp] for one robot of heading (x, y) = (cos phi, sin phi) and speed v."""
    return gain * (nx * x + ny * y), gain * v * (ny * x - nx * y)


@jit
def unicycle_coefficients(i, j, normal, states, gain, unit_speed, a, b):
    """The (a, b) of ``unicycle_constraints``, written into a and b (M, 2): gain [n . e_k, v_k n . e_k_perp], b
    negated; with ``unit_speed`` every v_k taken as 1 (QP1's heading-frame rows, ``mass_point``)."""
    n = states.shape[0]
    cos, sin = np.empty(n), np.empty(n)  # one cos and sin per robot, not per row
    for k in range(n):
        cos[k], sin[k] = math.cos(states[k, 3]), math.sin(states[k, 3])
    for r in range(i.shape[0]):
        nx, ny = normal[r, 0], normal[r, 1]
        p, q = i[r], max(j[r], 0)
        vp, vq = (1.0, 1.0) if unit_speed else (states[p, 2], states[q, 2])
        a0, a1 = unicycle_row(nx, ny, cos[p], sin[p], vp, gain)
        b0, b1 = unicycle_row(nx, ny, cos[q], sin[q], vq, gain)
        a[r, 0], a[r, 1], b[r, 0], b[r, 1] = a0, a1, -b0, -b1


class PairConstraints(NamedTuple):
    """M rows  c + a . u_i + b . u_j >= 0  on inputs u (N, 2); j = -1 means the row has no second robot.

    A NamedTuple (immutable, cheap to build: a few are built per shield call)."""

    i: np.ndarray  # (M,) int
    j: np.ndarray  # (M,) int, -1 for an obstacle row
    a: np.ndarray  # (M, 2) coefficients of u_i
    b: np.ndarray  # (M, 2) coefficients of u_j (ignored where j == -1)
    c: np.ndarray  # (M,) input-free part, drift + alpha(h)

    def residual(self, u: np.ndarray) -> np.ndarray:
        """Row values (M,) at inputs u (N, 2); a row holds where it is >= 0."""
        return pair_residual(self.i, self.j, self.a, self.b, self.c, u)

    def take(self, rows: np.ndarray) -> PairConstraints:
        """The rows selected by a mask or index array, as their own constraints."""
        return PairConstraints(self.i[rows], self.j[rows], self.a[rows], self.b[rows], self.c[rows])

    def dense(self, rows: np.ndarray | None = None, robots: np.ndarray | None = None, n_robots: int = 0) -> np.ndarray:
        """The chosen rows (default all) as a dense matrix over the chosen robots' inputs.

        Shape (len(rows), 2 len(robots)); ``robots`` None means robots 0 .. n_robots - 1.
        """
        if rows is None and robots is None:
            return pair_dense(self.i, self.j, self.a, self.b, n_robots)
        i, j, a, b = (
            (self.i, self.j, self.a, self.b)
            if rows is None
            else (self.i[rows], self.j[rows], self.a[rows], self.b[rows])
        )
        if robots is None:
            k = n_robots
        else:
            position = np.full(n_robots, -1)
            position[robots] = np.arange(robots.shape[0])
            i, j, k = position[i], np.where(j >= 0, position[np.maximum(j, 0)], -1), robots.shape[0]
        m = i.shape[0]
        out = np.zeros((m, k, 2))
        r = np.arange(m)
        out[r, i] = a
        robot = j >= 0
        out[r[robot], j[robot]] = b[robot]  # i != j: no cell written twice
        return out.reshape(m, 2 * k)

    def sparse(self, rows: np.ndarray, robots: np.ndarray, n_robots: int):
        """``dense`` as a scipy CSC matrix: at most 4 non-zeros per row, for large swarms."""
        from scipy.sparse import csc_matrix

        position = np.full(n_robots, -1)
        position[robots] = np.arange(robots.shape[0])
        i, j = self.i[rows], self.j[rows]
        robot = j >= 0
        r = np.arange(rows.shape[0])
        row_idx = np.concatenate((np.repeat(r, 2), np.repeat(r[robot], 2)))
        col_idx = np.concatenate(
            ((2 * position[i, None] + [0, 1]).ravel(), (2 * position[j[robot], None] + [0, 1]).ravel())
        )
        values = np.concatenate((self.a[rows].ravel(), self.b[rows][robot].ravel()))
        return csc_matrix((values, (row_idx, col_idx)), shape=(rows.shape[0], 2 * robots.shape[0]))


def _rows_arrays(work: Workspace | None, prefix: str, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arrays a, b (M, 2) and c (M,) for a layer's rows: fresh, or the ``work``space's under ``prefix``."""
    if work is None:
        return np.empty((m, 2)), np.empty((m, 2)), np.empty(m)
    return work.take(prefix + ".a", (m, 2)), work.take(prefix + ".b", (m, 2)), work.take(prefix + ".c", (m,))


def double_integrator_constraints(
    rows: BarrierRows, alpha_values: np.ndarray, work: Workspace | None = None
) -> PairConstraints:
    """Rows of QP1: drift + alpha(h) + gain n . (u_i - u_j) >= 0 on Cartesian accelerations. With ``work`` the
    arrays are that workspace's (valid until its owner's next call)."""
    a, b, c = _rows_arrays(work, "double_integrator", len(rows.i))
    np.multiply(rows.gain, rows.normal, out=a)
    np.negative(a, out=b)
    np.add(rows.drift, alpha_values, out=c)
    return PairConstraints(rows.i, rows.j, a, b, c)


def unicycle_constraints(
    rows: BarrierRows,
    states: np.ndarray,
    alpha_values: np.ndarray,
    work: Workspace | None = None,
    unit_speed: bool = False,
) -> PairConstraints:
    """Rows of QP2 on unicycle inputs [a, omega], via p_ddot = a e + v omega e_perp of (11).

    Robot k's coefficients in a row with normal n are gain * [n . e_k, v_k n . e_k_perp]; with ``unit_speed``
    gain * [n . e_k, n . e_k_perp] (QP1's rows on heading-frame accelerations, ``mass_point``). With ``work`` the
    arrays are that workspace's (valid until its owner's next call).
    """
    a, b, c = _rows_arrays(work, "unicycle_unit" if unit_speed else "unicycle", len(rows.i))
    unicycle_coefficients(rows.i, rows.j, rows.normal, states, rows.gain, unit_speed, a, b)
    np.add(rows.drift, alpha_values, out=c)
    return PairConstraints(rows.i, rows.j, a, b, c)


def double_integrator_matrix(rows: BarrierRows, n_robots: int) -> np.ndarray:
    """Input coefficients (M, 2N) of the rows for Cartesian accelerations u = [ax_0, ay_0, ax_1, ...]."""
    return double_integrator_constraints(rows, np.zeros(len(rows))).dense(n_robots=n_robots)


def unicycle_input_map(states: np.ndarray) -> np.ndarray:
    """B(x) (N, 2, 2) with p_ddot = B [a, omega]: columns v-direction and v * its normal."""
    c, s, v = np.cos(states[:, 3]), np.sin(states[:, 3]), states[:, 2]
    b = np.empty((states.shape[0], 2, 2))
    b[:, 0, 0], b[:, 0, 1], b[:, 1, 0], b[:, 1, 1] = c, -v * s, s, v * c
    return b


def unicycle_matrix(rows: BarrierRows, states: np.ndarray) -> np.ndarray:
    """Input coefficients (M, 2N) of the rows for unicycle inputs u = [a_0, omega_0, a_1, ...]."""
    n = states.shape[0]
    return unicycle_constraints(rows, states, np.zeros(len(rows))).dense(n_robots=n)


@registers_warm_up
def _warm_up() -> None:
    states = np.array([[0.0, 0.0, 0.5, 0.0], [1.0, 0.0, 0.02, 3.0]])
    i, j = _all_pairs(2)
    rows = headway_rows_of_states(states, i, j, np.array([[0.0, 1.0, 0.2]]), 0.3, 0.8)
    headway_rows(*cartesian(states), i, j, None, 0.3, 0.8)
    cons = unicycle_constraints(rows, states, rows.h)
    u = np.ones((2, 2))
    cons.residual(u)
    any_violated(cons.i, cons.j, cons.a, cons.b, cons.c, u)
    pair_transpose(cons.i, cons.j, cons.a, cons.b, cons.c, 2)
    pair_normal(cons.i, cons.j, cons.a, cons.b, cons.c, np.ones(4))
    pair_csc(cons.i, cons.j, cons.a, cons.b, -1.0, 2, -1.0)
    cons.dense(n_robots=2)
