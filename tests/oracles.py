"""numpy references of the shield's and the simulator's compiled kernels: the oracles ``test_kernels.py``
checks production against. Written out vectorized, the way the equations read; never imported by the
packages."""

from __future__ import annotations

import itertools

import numpy as np

from shields.barriers import _EPS_DISTANCE, _FALLBACK_NORMAL, BarrierRows


def relative(dp):
    """Distance (M,) and unit normal (M, 2) of relative positions dp (M, 2); coincident -> fixed normal."""
    dist = np.hypot(dp[:, 0], dp[:, 1])
    coincident = dist < _EPS_DISTANCE
    dist = np.where(coincident, _EPS_DISTANCE, dist)
    normal = dp / dist[:, None]
    normal[coincident] = _FALLBACK_NORMAL
    return dist, normal


def stack_rows(positions, velocities, i, j, obstacles, safe_distance, obstacle_pairs=None):
    """Rows (i, j) of the robot pairs, then (robot, obstacle) rows (default every robot x every obstacle, robot by
    robot), with their relative positions, velocities (obstacles are static) and the distance each must keep."""
    if obstacles is None or not len(obstacles):
        return i, j, positions[i] - positions[j], velocities[i] - velocities[j], safe_distance
    n, m = positions.shape[0], obstacles.shape[0]
    oi, oc = (np.repeat(np.arange(n), m), np.tile(np.arange(m), n)) if obstacle_pairs is None else obstacle_pairs
    rows_i, rows_j = np.concatenate((i, oi)), np.concatenate((j, np.full(len(oi), -1)))
    dp = np.concatenate((positions[i] - positions[j], positions[oi] - obstacles[oc, :2]))
    dv = np.concatenate((velocities[i] - velocities[j], velocities[oi]))
    keep = np.concatenate((np.full(len(i), safe_distance), safe_distance / 2 + obstacles[oc, 2]))
    return rows_i, rows_j, dp, dv, keep


def headway_rows(positions, velocities, i, j, obstacles, safe_distance, headway, obstacle_pairs=None):
    """(14): h = |dp| - D_s + tau n.dv, h_dot = n.dv + tau (|dv|^2 - (n.dv)^2)/|dp| + tau n.(p_ddot_i - p_ddot_j)."""
    i, j, dp, dv, keep = stack_rows(positions, velocities, i, j, obstacles, safe_distance, obstacle_pairs)
    dist, normal = relative(dp)
    ndv = np.einsum("mk,mk->m", normal, dv)
    h = dist - keep + headway * ndv
    drift = ndv + headway * (np.einsum("mk,mk->m", dv, dv) - ndv**2) / dist
    return BarrierRows(i=i, j=j, h=h, drift=drift, normal=normal, gain=headway, distance=dist)


def cartesian_velocities(states):
    return states[:, 2:3] * np.column_stack((np.cos(states[:, 3]), np.sin(states[:, 3])))


def unicycle_coefficients(rows, states, unit_speed=False):
    """gain [n . e_k, v_k n . e_k_perp] per row for robot i (a) and, negated, robot j (b)."""
    c, s = np.cos(states[:, 3]), np.sin(states[:, 3])
    v = np.ones(states.shape[0]) if unit_speed else states[:, 2]
    nx, ny = rows.normal[:, 0], rows.normal[:, 1]

    def coefficients(k):
        return rows.gain * np.column_stack((nx * c[k] + ny * s[k], v[k] * (ny * c[k] - nx * s[k])))

    return coefficients(rows.i), -coefficients(np.maximum(rows.j, 0))


def residual(cons, u):
    out = cons.c + np.einsum("mk,mk->m", cons.a, u[cons.i])
    robot = cons.j >= 0
    out[robot] += np.einsum("mk,mk->m", cons.b[robot], u[cons.j[robot]])
    return out


def dense(cons, n):
    out = np.zeros((cons.c.shape[0], n, 2))
    r = np.arange(cons.c.shape[0])
    out[r, cons.i] = cons.a
    robot = cons.j >= 0
    out[r[robot], cons.j[robot]] = cons.b[robot]
    return out.reshape(-1, 2 * n)


def wrap_angle(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


def feedback_linearize(states, accel, config):
    """(10) for |v| >= singular_speed; (18)-(19) inside the band (see ``shields.linearization``)."""
    phi, v = states[:, 3], states[:, 2]
    c, s = np.cos(phi), np.sin(phi)
    ax, ay = accel[:, 0], accel[:, 1]
    out = np.empty((states.shape[0], 2))
    out[:, 0] = c * ax + s * ay
    singular = np.abs(v) < config.singular_speed
    regular = ~singular
    out[regular, 1] = (c[regular] * ay[regular] - s[regular] * ax[regular]) / v[regular]
    if singular.any():
        sax, say, sv = ax[singular], ay[singular], v[singular]
        error = wrap_angle(np.arctan2(say, sax) - phi[singular])
        commanded = np.hypot(sax, say) > 1e-9
        aligned = np.abs(error) <= config.align_tolerance
        out[singular, 0] = np.where(aligned | ~commanded, out[singular, 0], -sv / config.dt)
        out[singular, 1] = np.where(commanded, config.align_gain * error, 0.0)
    return out


def input_bounds(states, config):
    v = states[:, 2]
    a_lo = np.maximum(-config.a_max, (-config.v_max - v) / config.dt)
    a_hi = np.minimum(config.a_max, (config.v_max - v) / config.dt)
    a_hi = np.maximum(a_hi, -config.a_max)
    a_lo = np.minimum(a_lo, config.a_max)
    a_lo, a_hi = np.minimum(a_lo, a_hi), np.maximum(a_lo, a_hi)
    n = v.shape[0]
    return np.column_stack((a_lo, np.full(n, -config.omega_max))), np.column_stack((a_hi, np.full(n, config.omega_max)))


def to_heading_frame(states, u):
    c, s = np.cos(states[:, 3]), np.sin(states[:, 3])
    return np.column_stack((c * u[:, 0] + s * u[:, 1], c * u[:, 1] - s * u[:, 0]))


def to_world_frame(states, y):
    c, s = np.cos(states[:, 3]), np.sin(states[:, 3])
    return np.column_stack((c * y[:, 0] - s * y[:, 1], s * y[:, 0] + c * y[:, 1]))


def reachable_half_widths(states, config):
    return np.column_stack(
        (np.full(states.shape[0], config.a_max), np.maximum(config.omega_max * np.abs(states[:, 2]), config.a_max))
    )


def redundant(cons, lo, hi):
    def least(coeff, k):
        return np.minimum(coeff * lo[k], coeff * hi[k]).sum(axis=1)

    robot = cons.j >= 0
    worst = cons.c + least(cons.a, cons.i) + np.where(robot, least(cons.b, np.maximum(cons.j, 0)), 0.0)
    return worst >= 0.0


def capability_split(cons, lo, hi):
    def reach(coeff, k):  # max of coeff . u over the box of robot k, clipped at 0
        return np.maximum(np.maximum(coeff * lo[k], coeff * hi[k]).sum(axis=1), 0.0)

    jr = np.maximum(cons.j, 0)
    kappa_i, kappa_j = reach(cons.a, cons.i), reach(cons.b, jr)
    total = kappa_i + kappa_j
    by_reach = np.where(total > 0, kappa_i / np.where(total > 0, total, 1.0), 0.5)
    return np.where(cons.c < 0, by_reach, 0.5)


def row_keys(i, j, n, obstacle=None):
    keys = i.astype(np.int64) * n + j
    rows = j < 0
    if obstacle is None:
        keys[rows] = n * n + np.arange(int(rows.sum()))
    else:
        keys[rows] = n * n + obstacle[rows].astype(np.int64) * n + i[rows]
    return keys


def sense_flags(lam):
    return np.where(lam < 0, 3, np.where(lam > 0, 1, 0)).astype(np.intc)


def violation(x, A, c, lb, ub):
    rows = A @ x + c
    worst = float((-rows / (1 + np.abs(c))).max(initial=0.0))
    with np.errstate(invalid="ignore"):
        for excess, bound in ((lb - x, lb), (x - ub, ub)):
            finite = np.isfinite(bound)
            if finite.any():
                worst = max(worst, float((excess[finite] / (1 + np.abs(bound[finite]))).max()))
    return max(0.0, worst)


def components(i, j, n):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    pair = j >= 0
    graph = coo_matrix((np.ones(int(pair.sum())), (i[pair], j[pair])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def shares(cons, n_robots, communication=None, split=None):
    robot = cons.j >= 0
    keep = np.ones(cons.c.shape[0], dtype=bool) if communication is None else (communication | ~robot)
    owner = np.concatenate((cons.i[keep], cons.j[keep & robot]))
    coeff = np.concatenate((cons.a[keep], cons.b[keep & robot]))
    w = np.full(cons.c.shape[0], 0.5) if split is None else split
    mine = np.where(robot, w, 1.0)
    offset = np.concatenate(((mine * cons.c)[keep], ((1.0 - w) * cons.c)[keep & robot]))
    order = np.argsort(owner, kind="stable")
    owner, coeff, offset = owner[order], coeff[order], offset[order]
    counts = np.bincount(owner, minlength=n_robots)
    k = max(int(counts.max(initial=0)), 1)
    slot = np.arange(owner.shape[0]) - np.repeat(np.cumsum(counts) - counts, counts)
    G, c, mask = np.zeros((n_robots, k, 2)), np.zeros((n_robots, k)), np.zeros((n_robots, k), dtype=bool)
    G[owner, slot], c[owner, slot], mask[owner, slot] = coeff, offset, True
    return G, c, mask


def joint_rows(cons, seen, stuck, u):
    """The decentralized second round's rows, as its numpy form before ``decentralized._joint_rows``."""
    robot = cons.j >= 0
    jr = np.maximum(cons.j, 0)
    touches = (stuck[cons.i] | (robot & stuck[jr])) & (seen | ~robot)
    flip = robot & ~stuck[cons.i] & stuck[jr]  # put the stuck robot first
    i, j = np.where(flip, jr, cons.i), np.where(flip, cons.i, cons.j)
    a, b = np.where(flip[:, None], cons.b, cons.a), np.where(flip[:, None], cons.a, cons.b)
    settled_partner = robot & ~stuck[np.maximum(j, 0)]
    c = cons.c + np.where(settled_partner, np.einsum("mk,mk->m", b, u[np.maximum(j, 0)]), 0.0)
    j = np.where(settled_partner, -1, j)
    return i[touches], j[touches], a[touches], b[touches], c[touches]


PLANAR_TOL = 1e-9


def solve_planar_qps(reference, G, c, mask, rounds=8):
    """min |y - r|^2 s.t. G_k . y + c_k >= 0 per robot, by constraint generation over an exact enumeration."""
    n = reference.shape[0]
    active = mask & (np.einsum("nkd,nd->nk", G, reference) + c < 0)
    y, feasible = reference.copy(), np.ones(n, dtype=bool)
    todo = np.flatnonzero(active.any(axis=1))
    for _ in range(rounds):
        if todo.size == 0:
            break
        y[todo], feasible[todo] = _enumerate_bucketed(reference[todo], G[todo], c[todo], active[todo])
        value = np.einsum("nkd,nd->nk", G[todo], y[todo]) + c[todo]
        missed = mask[todo] & (value < -PLANAR_TOL) & ~active[todo]
        active[todo] |= missed
        todo = todo[missed.any(axis=1)]
    else:
        if todo.size:
            y[todo], feasible[todo] = _enumerate_bucketed(reference[todo], G[todo], c[todo], mask[todo])
    return y, feasible


def _enumerate_bucketed(reference, G, c, active):
    counts = active.sum(axis=1)
    y, feasible = np.empty_like(reference), np.empty(reference.shape[0], dtype=bool)
    for low, high in itertools.pairwise([0, 2, 4, 8, 16, 32, np.inf]):
        group = np.flatnonzero((counts > low) & (counts <= high)) if low else np.flatnonzero(counts <= high)
        if group.size:
            y[group], feasible[group] = _enumerate(reference[group], G[group], c[group], active[group])
    return y, feasible


def _enumerate(reference, G, c, active):
    """The reference, its projection on each active line, each crossing of two: the closest feasible one."""
    order = np.argsort(~active, axis=1, kind="stable")
    k = max(int(active.sum(axis=1).max()), 1)
    take = order[:, :k]
    g = np.take_along_axis(G, take[:, :, None], axis=1)
    b = np.take_along_axis(c, take, axis=1)
    on = np.take_along_axis(active, take, axis=1)
    norm2 = np.maximum(np.einsum("nkd,nkd->nk", g, g), 1e-300)
    ref_value = np.einsum("nkd,nd->nk", g, reference) + b
    projections = reference[:, None, :] - (ref_value / norm2)[:, :, None] * g
    p, q = np.triu_indices(k, 1)
    det = g[:, p, 0] * g[:, q, 1] - g[:, p, 1] * g[:, q, 0]
    ok_det = np.abs(det) > 1e-12
    safe = np.where(ok_det, det, 1.0)
    vx = (-b[:, p] * g[:, q, 1] + b[:, q] * g[:, p, 1]) / safe
    vy = (-g[:, p, 0] * b[:, q] + g[:, q, 0] * b[:, p]) / safe
    candidates = np.concatenate((reference[:, None, :], projections, np.stack((vx, vy), axis=2)), axis=1)
    valid = np.concatenate((np.ones((len(reference), 1), bool), on, on[:, p] & on[:, q] & ok_det), axis=1)
    values = np.einsum("nkd,ncd->nck", g, candidates) + b[:, None, :]
    worst = np.where(on[:, None, :], np.maximum(-values, 0.0), 0.0).max(axis=2)
    worst = np.where(valid, worst, np.inf)
    distance = np.einsum("ncd,ncd->nc", candidates - reference[:, None, :], candidates - reference[:, None, :])
    scale = np.where(on, np.abs(b), 0.0).max(axis=1, keepdims=True)
    ok = worst <= PLANAR_TOL * (1 + scale)
    best = np.argmin(np.where(ok, distance, np.inf), axis=1)
    feasible = ok[np.arange(len(best)), best]
    best = np.where(feasible, best, np.argmin(worst + 1e-12 * distance, axis=1))
    return candidates[np.arange(len(best)), best], feasible


_SERIES_TERMS = 14


def unicycle_step(states, inputs, dt, disturbance=None):
    """The exact zero-order-hold step of (11) (``safe_swarm_env.dynamics``), vectorized."""
    from math import factorial

    a, omega = inputs[:, 0], inputs[:, 1]
    drift_xy = np.zeros((states.shape[0], 2))
    if disturbance is not None:
        a, omega, drift_xy = a + disturbance[:, 2], omega + disturbance[:, 3], disturbance[:, :2] * dt
    x, y, v, phi = states.T
    theta = omega * dt
    small = np.abs(theta) < 0.5
    k = np.arange(_SERIES_TERMS)
    fact = np.array([float(factorial(m)) for m in range(_SERIES_TERMS + 2)])
    powers = (1j * theta[:, None]) ** k
    e1_series = (powers / fact[k + 1]).sum(-1)
    e2_series = (powers / (fact[k] * (k + 2))).sum(-1)
    ith = 1j * np.where(small, 1.0, theta)
    eith = np.exp(ith)
    e1 = np.where(small, e1_series, (eith - 1) / ith)
    e2 = np.where(small, e2_series, eith / ith - (eith - 1) / ith**2)
    move = np.exp(1j * phi) * (v * dt * e1 + a * dt**2 * e2)
    new_phi = (phi + omega * dt + np.pi) % (2 * np.pi) - np.pi
    return np.stack([x + move.real + drift_xy[:, 0], y + move.imag + drift_xy[:, 1], v + a * dt, new_phi], axis=1)


def full_qp(weights, reference, cons, lb, ub, solver, relax_penalty=1e6):
    """The layer's QP with every row at once through one backend (no shortcut, certificate or generation): the
    reference optimum, exact, else relaxed with ``relax_penalty``; a ``shields.qp.QPResult``."""
    from shields.qp import QPResult
    from shields.qp.backends import solve_matrix

    n = reference.shape[0]
    A = dense(cons, n)
    for penalty, status in ((None, "optimal"), (relax_penalty, "relaxed")):
        x = solve_matrix(A, cons.c, weights.ravel(), reference.ravel(), lb.ravel(), ub.ravel(), solver, penalty)
        if x is not None:
            return QPResult(x.reshape(n, 2), status, float(max(0.0, -(A @ x + cons.c).min())))
    return QPResult(None, "failed", float("inf"))


def orca_command(planner, states):
    """``agents.orca.ORCAPlanner(states)`` written out in numpy: the preferred velocity towards the goal, turned
    clockwise by ``right_bias`` when a neighbour is ahead and not beyond the goal, RVO2's half-planes
    (``orca_half_planes``) and the speed polygon, the planar QPs (again, turned by ``blocked_turn``, for a blocked
    robot), then k_v (v_orca - v) norm-limited to max_accel. Returns (command, v_orca)."""
    from agents.orca import _POLYGON_NORMALS, BLOCKED_FRACTION, orca_half_planes
    from shields.decentralized import solve_planar_qps as planar

    n = states.shape[0]
    positions, velocities = np.ascontiguousarray(states[:, :2]), cartesian_velocities(states)
    to_goal = planner.goals - positions
    distance = np.hypot(to_goal[:, 0], to_goal[:, 1])
    speed = np.minimum(planner.max_speed, planner.goal_gain * distance)
    preferred = to_goal * (speed / np.maximum(distance, 1e-12))[:, None]
    k = int(min(planner.max_neighbors, max(n - 1, 0)))
    G = np.zeros((n, k + len(_POLYGON_NORMALS), 2))
    c = np.zeros((n, k + len(_POLYGON_NORMALS)))
    mask = np.zeros(c.shape, dtype=bool)
    G[:, k:], c[:, k:], mask[:, k:] = -_POLYGON_NORMALS, planner.max_speed, True
    index, count = planner.neighbors(positions, k) if k else (np.zeros((n, 0), dtype=int), np.zeros(n, dtype=int))
    rows = np.repeat(np.arange(n), count)
    slots = np.concatenate([np.arange(m) for m in count]) if n else np.zeros(0, dtype=int)
    G[rows, slots], c[rows, slots] = orca_half_planes(
        positions, velocities, rows, index[rows, slots], planner.radius, planner.time_horizon, planner.dt
    )
    mask[rows, slots] = True
    unit = preferred / np.maximum(np.hypot(preferred[:, 0], preferred[:, 1]), 1e-300)[:, None]
    along = np.einsum("md,md->m", positions[index[rows, slots]] - positions[rows], unit[rows])
    ahead = (along > 0) & (along < distance[rows] + 2 * planner.radius)  # in the way: not beyond the goal
    blocked = np.zeros(n, dtype=bool)
    blocked[rows[ahead]] = True
    blocked &= (distance > planner.bias_distance) & (planner.right_bias != 0)
    cos, sin = np.cos(planner.right_bias), np.sin(planner.right_bias)
    turned = preferred @ np.array([[cos, -sin], [sin, cos]])  # row-vector form of R(-bias)
    preferred = np.where(blocked[:, None], turned, preferred)
    v_orca = planar(preferred, G, c, mask)[0]
    if k and planner.blocked_turn:  # a robot ORCA blocks far from its goal re-plans turned by blocked_turn
        wanted, got = np.hypot(preferred[:, 0], preferred[:, 1]), np.hypot(v_orca[:, 0], v_orca[:, 1])
        stuck = (distance > planner.blocked_distance) & (got < BLOCKED_FRACTION * wanted)
        cos, sin = np.cos(planner.blocked_turn), np.sin(planner.blocked_turn)
        again = planar(preferred @ np.array([[cos, -sin], [sin, cos]]), G, c, mask)[0]
        v_orca = np.where(stuck[:, None], again, v_orca)
    u = planner.velocity_gain * (v_orca - velocities)
    norm = np.hypot(u[:, 0], u[:, 1])
    return u * np.minimum(1.0, planner.max_accel / np.maximum(norm, 1e-12))[:, None], v_orca
