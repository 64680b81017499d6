"""Which rows the shield poses: every pair of a small swarm, else only the pairs (and obstacles) within reach.

A row whose pair is farther apart than the sum of the robots' reaches holds for every input the layers may
choose (``interaction_reach``), so leaving it out changes no answer; this is what keeps large swarms near
O(N) rows.
"""

from __future__ import annotations

import math

import numpy as np

from ._compile import jit, registers_warm_up
from .barriers import BarrierRows, barrier_rows, candidate_pairs, cartesian, headway_rows_of_states
from .config import ShieldConfig
from .mass_point import reachable_half_widths
from .sampled import far_margin

# robot x obstacle rows from which only the obstacles within each robot's reach get rows (``near_obstacles``);
# below, every robot is paired with every obstacle (a cached layout, cheaper than the search for a few obstacles)
OBSTACLE_TREE_FROM = 2_000
# cells per robot (per robot and obstacle for ``near_obstacles``) of the grids beyond which ``reach_pairs`` and
# ``near_obstacles`` take the k-d tree instead (a swarm spread far wider than its reach: the grid would be mostly
# empty)
CELLS_PER_ROBOT = 4


def box_acceleration(states: np.ndarray, cfg: ShieldConfig) -> np.ndarray:
    """A_k (N,): the bound on |p_ddot_k| over QP2's box and QP1's reachable rectangle (``interaction_reach``),
    sqrt(a_max^2 + max(omega_max |v_k|, a_max)^2)."""
    half = reachable_half_widths(states, cfg)
    return np.hypot(half[:, 0], half[:, 1])


@jit
def answer_acceleration(states, u_qp1, u):
    """|p_ddot_k| (N,) of each robot at the cascade's answer: QP2's, |a e_k + v_k omega e_k_perp| = sqrt(a^2 +
    (v_k omega)^2), and, when ``u_qp1`` (N, 2) has rows (the cascaded mode), the larger of that and QP1's |u_qp1|."""
    out = np.empty(states.shape[0])
    for k in range(states.shape[0]):
        out[k] = math.hypot(u[k, 0], states[k, 2] * u[k, 1])
        if u_qp1.shape[0]:
            out[k] = max(out[k], math.hypot(u_qp1[k, 0], u_qp1[k, 1]))
    return out


def interaction_reach(states: np.ndarray, cfg: ShieldConfig, accel: np.ndarray | None = None) -> np.ndarray | None:
    """Per-robot reach rho (N,) [m]: a robot pair farther apart than rho_i + rho_j has a row that holds for
    every input QP2 (and the reachable QP1) may choose, so dropping it changes neither answer. None for the
    braking barrier (no such bound is derived for (12)).

    ``accel`` (N,): bounds A_k on |p_ddot_k| to use instead of the box's (``box_acceleration``; the smaller of
    the two is taken). The argument below then covers only inputs within those bounds: a row dropped by that
    reach holds at any answer whose accelerations stay within them, which the cascade checks after solving
    (``answer_acceleration``; ``CascadedCBFShield._posed``).

    Proof, for the headway barrier (14) and a pair row r = drift + alpha(h) + tau n . (p_ddot_i - p_ddot_j)
    at distance d. Let S = |v_i| + |v_j| >= |dv|. Then h = d - D_s + tau n . dv >= d - D_s - tau S, and
    drift = n . dv + tau (|dv|^2 - (n . dv)^2) / d >= -S. Inside QP2's box, p_ddot_k = a e_k + v_k omega e_k_perp
    with |a| <= a_max, |omega| <= omega_max, so |n . p_ddot_k| <= sqrt(a_max^2 + (omega_max v_k)^2) <= A_k =
    sqrt(a_max^2 + max(omega_max |v_k|, a_max)^2), which also bounds it on QP1's reachable rectangle
    (``mass_point.reachable_half_widths``). Hence r >= -S + alpha(d - D_s - tau S) - tau (A_i + A_j), and with
    alpha(x) = c x^p increasing, r >= 0 once d >= D_s + tau S + ((S + tau (A_i + A_j)) / c)^(1/p). As
    (x + y)^(1/p) <= x^(1/p) + y^(1/p) for p >= 1 (equality at p = 1), that distance is at most rho_i + rho_j
    with rho_k = D_s / 2 + tau |v_k| + ((|v_k| + tau A_k) / c)^(1/p). Only rows that hold for every input in
    the box are dropped, so the QP restricted to the kept rows has the same feasible set and optimum
    (as ``qp.redundant`` tests). The paper's unbounded QP1 (qp1_bounds "none" or "scaled") may still
    violate a dropped row; QP2 enforces it.

    With the sampled-data rows (``shields.sampled``) the row's constant is min(alpha(h'), h'/T_s - mu) with
    h' = h - tau w, w = 2 |w_p| for a pair (|w_p| for an obstacle). The same argument then needs h' >= the
    alpha part above and h' >= T_s (S + tau (A_i + A_j) + mu); with mu <= mu_bar for every pair beyond the
    reach (``sampled.far_margin`` at the smallest alpha-reach, mu falling with the gap), each robot adds
    tau |w_p| and takes the larger of its alpha part and T_s (|v_k| + tau A_k + mu_bar). A reach rho is kept
    only when ``far_margin`` at min(rho) is at most the mu_bar it was built with (then every row beyond it is
    covered); a few such steps tighten mu_bar from its value at the smallest alpha-reach.
    """
    if cfg.barrier != "headway":
        return None
    speed = np.abs(states[:, 2])
    reach = box_acceleration(states, cfg)  # |n . p_ddot_k| <= A_k (the docstring's bound)
    if accel is not None:
        reach = np.minimum(reach, accel)
    need = ((speed + cfg.headway * reach) / cfg.alpha) ** (1 / cfg.alpha_exponent)
    if not cfg.sampled_data:
        return cfg.safe_distance / 2 + cfg.headway * speed + need
    base = cfg.safe_distance / 2 + cfg.headway * (speed + math.hypot(*cfg.disturbance[:2]))
    top = float(speed.max(initial=0.0))

    def bound(distance: float) -> float:  # mu_bar for rows at least ``distance`` apart
        return far_margin(distance, top, cfg)

    def reach_for(mu_bar: float) -> np.ndarray:
        return base + np.maximum(need, cfg.dt * (speed + cfg.headway * reach + mu_bar))

    mu_bar = bound(float((base + need).min(initial=cfg.safe_distance)))  # every row beyond is at least this far
    rho = reach_for(mu_bar)
    for _ in range(3):  # tighten: rows beyond a reach are at least min(rho) apart, where mu is smaller
        tighter = bound(float(rho.min(initial=cfg.safe_distance)))
        candidate = reach_for(tighter)
        if bound(float(candidate.min(initial=cfg.safe_distance))) > tighter:
            break  # the smaller reach would let closer rows through than ``tighter`` covers
        rho, mu_bar = candidate, tighter
    return rho


@jit
def _grid(positions, start, n, side, max_cells):
    """Robots start .. start + n - 1 binned (a counting sort) into square cells of ``side`` over their bounding box:
    (ok, x0, y0, nx, ny, cell, first, order), robot start + k in cell[k] = cx ny + cy, cell c holding the robots
    start + order[first[c] : first[c + 1]]. ok is False (and the rest empty) when the box needs more than
    ``max_cells`` cells."""
    x0, y0 = positions[start, 0], positions[start, 1]
    x1, y1 = x0, y0
    for k in range(start, start + n):
        x0, x1 = min(x0, positions[k, 0]), max(x1, positions[k, 0])
        y0, y1 = min(y0, positions[k, 1]), max(y1, positions[k, 1])
    empty = np.empty(0, dtype=np.int64)
    if not side > 0.0 or (x1 - x0) / side + 1 > max_cells or (y1 - y0) / side + 1 > max_cells:
        return False, x0, y0, 0, 0, empty, empty, empty
    nx, ny = int((x1 - x0) / side) + 1, int((y1 - y0) / side) + 1
    if nx * ny > max_cells:
        return False, x0, y0, 0, 0, empty, empty, empty
    cell = np.empty(n, dtype=np.int64)
    first = np.zeros(nx * ny + 1, dtype=np.int64)
    for k in range(n):
        cx = min(int((positions[start + k, 0] - x0) / side), nx - 1)
        cy = min(int((positions[start + k, 1] - y0) / side), ny - 1)
        cell[k] = cx * ny + cy
        first[cell[k] + 1] += 1
    for c in range(nx * ny):
        first[c + 1] += first[c]
    order, put = np.empty(n, dtype=np.int64), first[:-1].copy()
    for k in range(n):
        order[put[cell[k]]] = k
        put[cell[k]] += 1
    return True, x0, y0, nx, ny, cell, first, order


@jit
def _reach_pairs(positions, reach, cap, n, max_cells):
    """Pairs i < j within each block of n robots with |p_i - p_j| <= min(reach_i + reach_j, cap): (ok, i, j).

    Each block's robots are binned (a counting sort) into square cells of side min(2 max reach, cap), so a pair
    within reach lies in adjacent cells, and each robot is tested against the robots of its 3 x 3 cells; counted,
    then written. ok is False, with no pairs, when a block needs more than ``max_cells`` cells."""
    total = positions.shape[0]
    out_i, out_j = np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64)
    for fill in range(2):  # pass 0 counts, pass 1 writes
        count = 0
        for start in range(0, total, n):
            side = 0.0
            for k in range(start, start + n):
                side = max(side, 2.0 * reach[k])
            ok, _, _, nx, ny, cell, first, order = _grid(positions, start, n, min(side, cap), max_cells)
            if not ok:
                return False, out_i, out_j
            for a in range(n):
                pa = start + a
                cx, cy = cell[a] // ny, cell[a] % ny
                for gx in range(max(cx - 1, 0), min(cx + 2, nx)):
                    for gy in range(max(cy - 1, 0), min(cy + 2, ny)):
                        c = gx * ny + gy
                        for q in range(first[c], first[c + 1]):
                            b = order[q]
                            if b <= a:
                                continue
                            pb = start + b
                            ex, ey = positions[pa, 0] - positions[pb, 0], positions[pa, 1] - positions[pb, 1]
                            limit = min(reach[pa] + reach[pb], cap)
                            if ex * ex + ey * ey <= limit * limit:
                                if fill:
                                    out_i[count], out_j[count] = pa, pb
                                count += 1
        if not fill:
            out_i, out_j = np.empty(count, dtype=np.int64), np.empty(count, dtype=np.int64)
    return True, out_i, out_j


def reach_pairs(positions: np.ndarray, reach: np.ndarray, cap: float = np.inf, n_swarms: int = 1):
    """Robot pairs i < j within each other's reach, |p_i - p_j| <= rho_i + rho_j (``interaction_reach``), and
    within ``cap`` [m] (decentralized mode's communication radius), never across the ``n_swarms`` stacked swarms:
    (i, j) index arrays (M,). A compiled grid of cells (``_reach_pairs``); a swarm spread over more than
    ``CELLS_PER_ROBOT`` cells per robot takes the k-d tree over the largest pair distance, then each pair's own."""
    positions = np.ascontiguousarray(positions, dtype=float)
    reach = np.ascontiguousarray(reach, dtype=float)
    n = positions.shape[0] // n_swarms
    if n < 2:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    ok, i, j = _reach_pairs(positions, reach, float(cap), n, CELLS_PER_ROBOT * n + 16)
    if ok:
        return i.astype(np.intp, copy=False), j.astype(np.intp, copy=False)
    i, j = candidate_pairs(positions, min(2 * float(reach.max()), cap), 0, n_swarms)
    d = positions[i] - positions[j]
    keep = d[:, 0] ** 2 + d[:, 1] ** 2 <= np.minimum(reach[i] + reach[j], cap) ** 2
    return i[keep], j[keep]


@jit
def _obstacle_pairs(positions, reach, obstacles, max_cells):
    """(robot, obstacle) pairs with |p_i - o_k| <= reach_i + r_k, robot-major and by obstacle within a robot:
    (ok, robot, obstacle).

    The robots are binned (a counting sort) into square cells of side max reach + max r over their bounding box,
    so a robot within reach of an obstacle lies in one of the 3 x 3 cells around the obstacle's; the obstacles are
    taken in order and each pair is written at its robot's offset (counted per robot first), which leaves the
    pairs sorted by robot, then obstacle. ok is False, with no pairs, when the box needs more than ``max_cells``
    cells."""
    n, m = positions.shape[0], obstacles.shape[0]
    none = np.empty(0, dtype=np.int64)
    side, radius = 0.0, 0.0
    for k in range(n):
        side = max(side, reach[k])
    for k in range(m):
        radius = max(radius, obstacles[k, 2])
    side += radius
    ok, x0, y0, nx, ny, _, first, order = _grid(positions, 0, n, side, max_cells)
    if not ok:
        return False, none, none
    offset = np.zeros(n + 1, dtype=np.int64)
    robot, obstacle = none, none
    for fill in range(2):  # pass 0 counts per robot, pass 1 writes at each robot's offset
        for k in range(m):
            ox, oy = obstacles[k, 0], obstacles[k, 1]
            cx, cy = math.floor((ox - x0) / side), math.floor((oy - y0) / side)  # may lie outside the box
            for gx in range(max(cx - 1, 0), min(cx + 2, nx)):
                for gy in range(max(cy - 1, 0), min(cy + 2, ny)):
                    c = gx * ny + gy
                    for q in range(first[c], first[c + 1]):
                        a = order[q]
                        ex, ey, limit = positions[a, 0] - ox, positions[a, 1] - oy, reach[a] + obstacles[k, 2]
                        if ex * ex + ey * ey <= limit * limit:
                            if fill:
                                robot[offset[a]], obstacle[offset[a]] = a, k
                                offset[a] += 1
                            else:
                                offset[a + 1] += 1
        if not fill:
            for a in range(n):
                offset[a + 1] += offset[a]
            robot, obstacle = np.empty(offset[n], dtype=np.int64), np.empty(offset[n], dtype=np.int64)
    return True, robot, obstacle


def near_obstacles(states: np.ndarray, obstacles: np.ndarray, reach: np.ndarray):
    """(robot, obstacle) index pairs (robot-major, as the full layout) within rho_i + r of each other.

    A farther obstacle row holds for every admissible input: ``interaction_reach``'s argument with the
    obstacle at rest (S = |v_i|, A_j = 0) and D_s / 2 + r in place of D_s / 2 + rho_j. A compiled grid of cells
    over the robots (``_obstacle_pairs``); a swarm spread over more than ``CELLS_PER_ROBOT`` cells per robot and
    obstacle takes the k-d tree instead.
    """
    if obstacles.shape[0] == 0 or states.shape[0] == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    positions = np.ascontiguousarray(states[:, :2], dtype=float)
    reach = np.ascontiguousarray(reach, dtype=float)
    cells = CELLS_PER_ROBOT * (states.shape[0] + obstacles.shape[0]) + 16
    ok, robot, obstacle = _obstacle_pairs(positions, reach, np.ascontiguousarray(obstacles, dtype=float), cells)
    if ok:
        return robot.astype(np.intp, copy=False), obstacle.astype(np.intp, copy=False)
    from scipy.spatial import cKDTree

    limit = float(reach.max(initial=0.0) + obstacles[:, 2].max(initial=0.0))
    near = cKDTree(states[:, :2]).sparse_distance_matrix(
        cKDTree(obstacles[:, :2]), limit, output_type="ndarray"
    )  # (K,) records i, j, v
    robot, obstacle, dist = near["i"].astype(np.intp), near["j"].astype(np.intp), near["v"]
    keep = dist <= reach[robot] + obstacles[obstacle, 2]
    robot, obstacle = robot[keep], obstacle[keep]
    order = np.argsort(robot * obstacles.shape[0] + obstacle, kind="stable")
    return robot[order], obstacle[order]


def shield_rows(
    states, obstacles, cfg: ShieldConfig, n_swarms: int = 1, obstacle_pairs=None, reach=None
) -> BarrierRows:
    """The rows the shield poses for states (B N, 4) of ``n_swarms`` swarms: every pair of a small swarm, else the
    pairs within each other's reach (``reach_pairs``), and the obstacle rows (those within reach when many);
    ``reach`` (B N,): the robots' reaches when the caller has them (at least ``interaction_reach``'s for the
    accelerations its answer is checked against), else the box's."""
    dense = states.shape[0] // n_swarms < cfg.dense_below
    many_obstacles = obstacles is not None and states.shape[0] * obstacles.shape[0] >= OBSTACLE_TREE_FROM
    near = obstacle_pairs is None and many_obstacles and cfg.barrier == "headway"  # obstacles within reach
    if reach is None and (near or not dense):
        reach = interaction_reach(states, cfg)  # None for the braking barrier
    if near:
        obstacle_pairs = near_obstacles(states, obstacles, reach)
    if dense or reach is None:
        i, j = candidate_pairs(states[:, :2], None, cfg.dense_below, n_swarms)
    else:
        cap = cfg.communication_radius if cfg.mode == "decentralized" else np.inf
        i, j = reach_pairs(states[:, :2], reach, cap, n_swarms)
    if cfg.barrier == "headway":
        return headway_rows_of_states(states, i, j, obstacles, cfg.safe_distance, cfg.headway, obstacle_pairs)
    positions, velocities = cartesian(states)
    return barrier_rows(
        cfg.barrier,
        positions,
        velocities,
        i,
        j,
        obstacles,
        cfg.safe_distance,
        cfg.headway,
        cfg.a_max,
        obstacle_pairs,
    )


@registers_warm_up
def _warm_up() -> None:
    reach_pairs(np.array([[0.0, 0.0], [0.5, 0.0], [9.0, 9.0]]), np.array([0.3, 0.3, 0.3]))
    near_obstacles(np.zeros((2, 4)), np.array([[0.5, 0.0, 0.1], [9.0, 9.0, 0.1]]), np.array([0.3, 0.3]))
    answer_acceleration(np.zeros((2, 4)), np.ones((2, 2)), np.ones((2, 2)))
    answer_acceleration(np.zeros((2, 4)), np.zeros((0, 2)), np.ones((2, 2)))
