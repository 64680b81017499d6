"""Compiled kernels for the shield's hot loops, each beside the numpy reference it must match.

The profile of one cascaded call at N = 6 (``benchmarks/results/profile.md``) has no single hot
spot: the time is some 150 numpy calls of 1-2 us each on arrays of 15-40 rows. These numba
kernels fuse each stage (barrier rows, the dense row matrix, the QP2 row coefficients, feedback
linearization, the input box, row residuals) into one loop. Every kernel computes exactly what the
vectorized numpy function named in its docstring computes; ``tests/test_kernels.py`` checks each
pair on random inputs and the whole shield with and without kernels.

``ENABLED`` is False when numba is not installed or ``SAFE_SWARM_NUMBA=0`` is set in the
environment; the callers then run the numpy references. Compiled code is cached on disk
(``cache=True``), so only the first import on a machine pays the compilation (a few seconds).
"""

from __future__ import annotations

import math
import os

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; this keeps the numpy path usable
    numba = None

ENABLED = numba is not None and os.environ.get("SAFE_SWARM_NUMBA", "1") != "0"


def _jit(function):
    return numba.njit(cache=True, nogil=True)(function) if numba is not None else function


@_jit
def headway_rows(states, obstacles, i, j, oi, oc, safe_distance, headway, eps_distance):
    """Rows of ``barriers.headway_rows``: robot pairs (i, j), then robot-obstacle pairs (oi, oc).

    Returns (h, drift, normal, distance); an obstacle is a static point with keep distance D_s/2 + r.
    """
    m_pairs, m_obst = i.shape[0], oi.shape[0]
    m = m_pairs + m_obst
    h = np.empty(m)
    distance = np.empty(m)
    drift = np.empty(m)
    normal = np.empty((m, 2))
    n = states.shape[0]
    vx, vy = np.empty(n), np.empty(n)  # Cartesian velocities, one cos and sin per robot
    for k in range(n):
        vx[k], vy[k] = states[k, 2] * math.cos(states[k, 3]), states[k, 2] * math.sin(states[k, 3])
    for r in range(m):
        a = i[r] if r < m_pairs else oi[r - m_pairs]
        vxa, vya = vx[a], vy[a]
        if r < m_pairs:
            b = j[r]
            dx, dy = states[a, 0] - states[b, 0], states[a, 1] - states[b, 1]
            dvx, dvy = vxa - vx[b], vya - vy[b]
            keep = safe_distance
        else:
            o = oc[r - m_pairs]
            dx, dy = states[a, 0] - obstacles[o, 0], states[a, 1] - obstacles[o, 1]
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


@_jit
def pair_dense(i, j, a, b, n_robots):
    """``PairConstraints.dense()`` over every robot: rows (M, 2N) with a at u_i and b at u_j."""
    m = i.shape[0]
    out = np.zeros((m, 2 * n_robots))
    for r in range(m):
        out[r, 2 * i[r]] = a[r, 0]
        out[r, 2 * i[r] + 1] = a[r, 1]
        if j[r] >= 0:
            out[r, 2 * j[r]] = b[r, 0]
            out[r, 2 * j[r] + 1] = b[r, 1]
    return out


@_jit
def _row_value(c, a0, a1, b0, b1, ui0, ui1, uj0, uj1, pair):
    """One row of ``PairConstraints.residual``: c + a . u_i (+ b . u_j for a robot pair).

    Scalars in, not the arrays and a row index: a helper taking arrays is not hoisted by LLVM and
    made every row kernel about 5x slower (measured, 190 rows: 7.4 us against 1.3 us).
    """
    value = c + a0 * ui0 + a1 * ui1
    if pair:
        value += b0 * uj0 + b1 * uj1
    return value


@_jit
def pair_residual(i, j, a, b, c, u):
    """``PairConstraints.residual(u)``: c + a . u_i + b . u_j per row (M,)."""
    out = np.empty(i.shape[0])
    for r in range(i.shape[0]):
        p, q = i[r], max(j[r], 0)
        out[r] = _row_value(c[r], a[r, 0], a[r, 1], b[r, 0], b[r, 1], u[p, 0], u[p, 1], u[q, 0], u[q, 1], j[r] >= 0)
    return out


@_jit
def any_violated(i, j, a, b, c, u):
    """``(PairConstraints.residual(u) < 0).any()``, stopping at the first violated row."""
    for r in range(i.shape[0]):
        p, q = i[r], max(j[r], 0)
        if _row_value(c[r], a[r, 0], a[r, 1], b[r, 0], b[r, 1], u[p, 0], u[p, 1], u[q, 0], u[q, 1], j[r] >= 0) < 0.0:
            return True
    return False


@_jit
def _unicycle_row(nx, ny, x, y, v, gain):
    """gain [n . e, v n . e_perp] for one robot of heading (x, y) = (cos phi, sin phi) and speed v."""
    return gain * (nx * x + ny * y), gain * v * (ny * x - nx * y)


@_jit
def unicycle_coefficients(i, j, normal, states, gain):
    """The (a, b) of ``barriers.unicycle_constraints``: gain [n . e_k, v_k n . e_k_perp], b negated."""
    m, n = i.shape[0], states.shape[0]
    a = np.empty((m, 2))
    b = np.empty((m, 2))
    cos, sin = np.empty(n), np.empty(n)  # one cos and sin per robot, not per row
    for k in range(n):
        cos[k], sin[k] = math.cos(states[k, 3]), math.sin(states[k, 3])
    for r in range(m):
        nx, ny = normal[r, 0], normal[r, 1]
        p, q = i[r], max(j[r], 0)
        a0, a1 = _unicycle_row(nx, ny, cos[p], sin[p], states[p, 2], gain)
        b0, b1 = _unicycle_row(nx, ny, cos[q], sin[q], states[q, 2], gain)
        a[r, 0], a[r, 1], b[r, 0], b[r, 1] = a0, a1, -b0, -b1
    return a, b


@_jit
def reachable_qp1(i, j, normal, states, gain, u_nominal, a_max, omega_max):
    """``mass_point.mass_point_problem`` for qp1_bounds "reachable": the rows' heading-frame coefficients
    (a, b) = gain [n . e_k, n . e_k_perp] (b negated), the nominal in each robot's heading frame y (N, 2) and the
    rectangle's half-widths (N, 2) [a_max, max(omega_max |v|, a_max)]."""
    m, n = i.shape[0], states.shape[0]
    cos, sin = np.empty(n), np.empty(n)
    y, half = np.empty((n, 2)), np.empty((n, 2))
    for k in range(n):
        c, s = math.cos(states[k, 3]), math.sin(states[k, 3])
        cos[k], sin[k] = c, s
        y[k, 0] = c * u_nominal[k, 0] + s * u_nominal[k, 1]
        y[k, 1] = c * u_nominal[k, 1] - s * u_nominal[k, 0]
        half[k, 0] = a_max
        half[k, 1] = max(omega_max * abs(states[k, 2]), a_max)
    a = np.empty((m, 2))
    b = np.empty((m, 2))
    for r in range(m):
        nx, ny = normal[r, 0], normal[r, 1]
        p, q = i[r], max(j[r], 0)
        a0, a1 = _unicycle_row(nx, ny, cos[p], sin[p], 1.0, gain)
        b0, b1 = _unicycle_row(nx, ny, cos[q], sin[q], 1.0, gain)
        a[r, 0], a[r, 1], b[r, 0], b[r, 1] = a0, a1, -b0, -b1
    return a, b, y, half


@_jit
def heading_to_world(states, y):
    """``mass_point.to_world_frame``: y (N, 2) [along e_k, along e_k_perp] -> Cartesian (N, 2)."""
    n = states.shape[0]
    out = np.empty((n, 2))
    for k in range(n):
        c, s = math.cos(states[k, 3]), math.sin(states[k, 3])
        out[k, 0] = c * y[k, 0] - s * y[k, 1]
        out[k, 1] = s * y[k, 0] + c * y[k, 1]
    return out


@_jit
def feedback_linearize(states, accel, singular_speed, dt, align_gain, align_tolerance):
    """``linearization.feedback_linearize``: (10) for |v| >= singular_speed, else (18)-(19)."""
    n = states.shape[0]
    out = np.empty((n, 2))
    for k in range(n):
        phi, v = states[k, 3], states[k, 2]
        c, s = math.cos(phi), math.sin(phi)
        ax, ay = accel[k, 0], accel[k, 1]
        a = c * ax + s * ay
        if abs(v) >= singular_speed:
            out[k, 0], out[k, 1] = a, (c * ay - s * ax) / v
            continue
        error = (math.atan2(ay, ax) - phi + math.pi) % (2 * math.pi) - math.pi
        commanded = math.hypot(ax, ay) > 1e-9
        aligned = abs(error) <= align_tolerance
        out[k, 0] = a if (aligned or not commanded) else -v / dt
        out[k, 1] = align_gain * error if commanded else 0.0
    return out


@_jit
def input_bounds(states, a_max, v_max, omega_max, dt):
    """``unicycle.input_bounds``: the box (lo, hi), each (N, 2), of [a, omega]."""
    n = states.shape[0]
    lo = np.empty((n, 2))
    hi = np.empty((n, 2))
    for k in range(n):
        v = states[k, 2]
        a_lo = max(-a_max, (-v_max - v) / dt)
        a_hi = min(a_max, (v_max - v) / dt)
        a_hi = max(a_hi, -a_max)
        a_lo = min(a_lo, a_max)
        lo[k, 0], hi[k, 0] = min(a_lo, a_hi), max(a_lo, a_hi)
        lo[k, 1], hi[k, 1] = -omega_max, omega_max
    return lo, hi


@_jit
def daqp_dense(i, j, a, b, c, w, r, lb, ub, n_robots, infinity):
    """The dense problem ``qp._solve_matrix`` hands daqp, in daqp's form lower <= [x; A x] <= upper.

    min 1/2 (x - r)^T diag(w) (x - r) s.t. A x + c >= 0, lb <= x <= ub over x = u.ravel() (2N,):
    returns (H, f, A, upper, lower) with bounds clamped to daqp's infinity.
    """
    n, m = 2 * n_robots, i.shape[0]
    H = np.zeros((n, n))
    f = np.empty(n)
    for k in range(n):
        H[k, k] = w[k]
        f[k] = -w[k] * r[k]
    A = pair_dense(i, j, a, b, n_robots)
    upper = np.empty(n + m)
    lower = np.empty(n + m)
    for k in range(n):
        upper[k] = min(ub[k], infinity)
        lower[k] = max(lb[k], -infinity)
    for k in range(m):
        upper[n + k] = infinity
        lower[n + k] = -c[k]
    return H, f, A, upper, lower


@_jit
def accept(i, j, a, b, c, x, lb, ub, tol_rel):
    """A backend's flat answer x (2N,) checked and clipped (``qp._solve_matrix``'s acceptance test).

    Returns (ok, x clipped to [lb, ub]): ok when x is finite and its ``max_violation`` is at most
    tol_rel (row r violated by at most tol_rel (1 + |c_r|)).
    """
    out = np.empty(x.shape[0])
    for k in range(x.shape[0]):
        if not np.isfinite(x[k]):
            return False, out
        out[k] = min(max(x[k], lb[k]), ub[k])
    return max_violation(i, j, a, b, c, x, lb, ub) <= tol_rel, out


@_jit
def tightest_rows(i, j, order, per_robot):
    """Rows taken in ``order`` (tightest first) while one of their robots has fewer than per_robot of them.

    The guess of QP1/QP2's active set that seeds daqp (``qp._WarmStart``): mask (M,).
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


@_jit
def row_keys(i, j, n_robots):
    """``qp.row_keys``: one stable key per row, i N + j for a robot pair, N^2 + k for the k-th obstacle row."""
    out = np.empty(i.shape[0], dtype=np.int64)
    k = 0
    for r in range(i.shape[0]):
        if j[r] >= 0:
            out[r] = i[r] * n_robots + j[r]
        else:
            out[r] = n_robots * n_robots + k
            k += 1
    return out


@_jit
def recall_flags(keys, stored_keys, stored_flags):
    """``qp.ActiveSetMemory.recall``'s lookup: the stored flag of each key (0 where not stored).

    ``stored_keys`` is sorted; one binary search per row.
    """
    out = np.zeros(keys.shape[0], dtype=np.int32)
    if stored_keys.shape[0] == 0:
        return out
    pos = np.searchsorted(stored_keys, keys)
    for r in range(keys.shape[0]):
        p = pos[r]
        if p < stored_keys.shape[0] and stored_keys[p] == keys[r]:
            out[r] = stored_flags[p]
    return out


@_jit
def sense_flags(lam, upper, lower):
    """``qp._WarmStart.flags``: daqp's sense flag per multiplier, ``upper`` for lam > 0, ``lower`` for lam < 0."""
    out = np.zeros(lam.shape[0], dtype=np.int32)
    for k in range(lam.shape[0]):
        if lam[k] > 0:
            out[k] = upper
        elif lam[k] < 0:
            out[k] = lower
    return out


@_jit
def active_keys(keys, flags):
    """``qp.ActiveSetMemory.store``'s selection: the keys of the rows with a flag, sorted, and their flags."""
    active = np.flatnonzero(flags)
    order = np.argsort(keys[active])
    chosen = active[order]
    return keys[chosen], flags[chosen].astype(np.int32)


@_jit
def redundant_rows(i, j, a, b, c, lo, hi):
    """``unicycle.redundant``: rows with c + min over the box of a . u_i + b . u_j >= 0 (M,) bool."""
    out = np.empty(i.shape[0], dtype=np.bool_)
    for r in range(i.shape[0]):
        p = i[r]
        worst = c[r]
        for k in range(2):
            worst += min(a[r, k] * lo[p, k], a[r, k] * hi[p, k])
        q = j[r]
        if q >= 0:
            for k in range(2):
                worst += min(b[r, k] * lo[q, k], b[r, k] * hi[q, k])
        out[r] = worst >= 0.0
    return out


@_jit
def components(i, j, n):
    """Connected-component label (N,) of the graph with edges (i, j), j >= 0 (union-find, path halving).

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


@_jit
def _equality_point(i, j, a, b, c, w, r, lb, ub, row_flags, bound_flags):
    """``certify``'s step: the optimum with the flagged rows held with equality and the flagged variables
    at their bounds (3: lower, 1: upper). x = x0 + W^-1 A^T lam over the free variables, with
    (A W^-1 A^T) lam = -(c + A x0) solved by Cholesky. Returns (solved, x, row multipliers (M,),
    bound multipliers (2N,): w (x - r) - (A^T lam)_v, 0 for a free variable, and the multipliers' scale);
    solved False for a singular Gram matrix or more rows than free variables.
    """
    nv, m = w.shape[0], c.shape[0]
    x = r.copy()
    free = np.ones(nv, dtype=np.bool_)
    n_free = nv
    for v in range(nv):
        if bound_flags[v] == 3:
            x[v], free[v], n_free = lb[v], False, n_free - 1
        elif bound_flags[v] == 1:
            x[v], free[v], n_free = ub[v], False, n_free - 1
    active = np.flatnonzero(row_flags)
    k = active.shape[0]
    lam_rows, mu = np.zeros(m), np.zeros(nv)
    if k > n_free:
        return False, x, lam_rows, mu, 1.0
    # each active row's (up to) 4 entries: variable index and coefficient, -1 where absent
    var = np.full((k, 4), -1, dtype=np.int64)
    coef = np.zeros((k, 4))
    rhs = np.empty(k)
    for p in range(k):
        row = active[p]
        value = c[row]
        for d in range(2):
            var[p, d], coef[p, d] = 2 * i[row] + d, a[row, d]
            value += a[row, d] * x[2 * i[row] + d]
            if j[row] >= 0:
                var[p, 2 + d], coef[p, 2 + d] = 2 * j[row] + d, b[row, d]
                value += b[row, d] * x[2 * j[row] + d]
        rhs[p] = -value
    # Gram matrix A W^-1 A^T over the free variables: two rows meet only at a robot they share, so
    # it is summed robot by robot over the (row, slot) entries of each robot (counting sort)
    n_robots = nv // 2
    start = np.zeros(n_robots + 1, dtype=np.int64)
    for p in range(k):
        for s in (0, 2):
            if var[p, s] >= 0:
                start[var[p, s] // 2 + 1] += 1
    for robot in range(n_robots):
        start[robot + 1] += start[robot]
    fill = start[:-1].copy()
    entry_row = np.empty(start[n_robots], dtype=np.int64)
    entry_slot = np.empty(start[n_robots], dtype=np.int64)
    for p in range(k):
        for s in (0, 2):
            if var[p, s] >= 0:
                robot = var[p, s] // 2
                entry_row[fill[robot]], entry_slot[fill[robot]] = p, s
                fill[robot] += 1
    gram = np.zeros((k, k))
    for robot in range(n_robots):
        for e in range(start[robot], start[robot + 1]):
            p, s = entry_row[e], entry_slot[e]
            for f in range(start[robot], e + 1):
                q, t = entry_row[f], entry_slot[f]
                total = 0.0
                for d in range(2):
                    v = 2 * robot + d
                    if free[v]:
                        total += coef[p, s + d] * coef[q, t + d] / w[v]
                gram[max(p, q), min(p, q)] += total
    first = np.empty(k, dtype=np.int64)  # each row's first non-zero column: Cholesky keeps this envelope
    for p in range(k):
        first[p] = p
        for q in range(p):
            if gram[p, q] != 0.0:
                first[p] = q
                break
    for p in range(k):  # Cholesky, lower triangle in place, inside the envelope
        for q in range(first[p], p):
            total = gram[p, q]
            for s in range(max(first[p], first[q]), q):
                total -= gram[p, s] * gram[q, s]
            gram[p, q] = total / gram[q, q]
        total = gram[p, p]
        for s in range(first[p], p):
            total -= gram[p, s] * gram[p, s]
        if total <= 1e-12 * (1.0 + abs(gram[p, p])):
            return False, x, lam_rows, mu, 1.0
        gram[p, p] = math.sqrt(total)
    lam = rhs.copy()
    for p in range(k):  # L y = rhs
        for s in range(first[p], p):
            lam[p] -= gram[p, s] * lam[s]
        lam[p] /= gram[p, p]
    for p in range(k - 1, -1, -1):  # L^T lam = y
        lam[p] /= gram[p, p]
        for s in range(first[p], p):
            lam[s] -= gram[p, s] * lam[p]
    scale = 1.0
    for p in range(k):
        scale = max(scale, abs(lam[p]))
    pull = np.zeros(nv)  # A^T lam
    for p in range(k):
        lam_rows[active[p]] = lam[p]
        for s in range(4):
            if var[p, s] >= 0:
                pull[var[p, s]] += coef[p, s] * lam[p]
    for v in range(nv):
        if free[v]:
            x[v] = r[v] + pull[v] / w[v]
        else:
            mu[v] = w[v] * (x[v] - r[v]) - pull[v]
    return True, x, lam_rows, mu, scale


@_jit
def certify(i, j, a, b, c, w, r, lb, ub, row_flags, bound_flags, tol_rel, repairs):
    """The optimum of a guessed active set, and whether it is the QP's: a KKT test with at most
    ``repairs`` corrections of the guess, never a replacement for the solver.

    QP: min 1/2 sum_k w_k (x_k - r_k)^2  s.t.  c + a . x_i + b . x_j >= 0 per row, lb <= x <= ub
    (x = u.ravel(), as ``daqp_dense`` poses it). The guess (daqp's sense flags of the last call):
    rows with a flag hold with equality, variables with a bound flag sit at their bound (3: lower,
    1: upper). ``_equality_point`` gives that set's optimum; it is the QP's optimum when the KKT
    conditions hold: every row and bound multiplier has the right sign (within 1e-9 of their
    scale) and ``max_violation(x) <= tol_rel`` (the acceptance test of every backend answer).
    Consecutive control steps mostly change the set by a row or a bound, so a failed test is
    corrected up to ``repairs`` times: first every wrong-sign row or bound is released, else every
    violated row or bound is added. Returns (ok, x (2N,) clipped to the box, row flags, bound
    flags); ok False means the caller asks daqp.
    """
    m, nv = c.shape[0], w.shape[0]
    rows, bounds = row_flags.copy(), bound_flags.copy()
    for _ in range(repairs + 1):
        solved, x, lam, mu, scale = _equality_point(i, j, a, b, c, w, r, lb, ub, rows, bounds)
        if not solved:
            break
        wrong = False
        for row in range(m):
            if rows[row] != 0 and lam[row] < -1e-9 * scale:
                rows[row], wrong = 0, True
        for v in range(nv):
            if (bounds[v] == 3 and mu[v] < -1e-9 * scale) or (bounds[v] == 1 and mu[v] > 1e-9 * scale):
                bounds[v], wrong = 0, True
        if wrong:
            continue
        if max_violation(i, j, a, b, c, x, lb, ub) <= tol_rel:
            for row in range(m):
                rows[row] = 3 if lam[row] > 0.0 else 0  # daqp's ACTIVE | LOWER: the row's lower bound -c binds
            for v in range(nv):
                x[v] = min(max(x[v], lb[v]), ub[v])
            return True, x, rows, bounds
        residual = pair_residual(i, j, a, b, c, x.reshape(-1, 2))
        for row in range(m):
            if -residual[row] / (1.0 + abs(c[row])) > tol_rel:
                rows[row] = 3
        for v in range(nv):
            if np.isfinite(lb[v]) and (lb[v] - x[v]) / (1.0 + abs(lb[v])) > tol_rel:
                bounds[v] = 3
            elif np.isfinite(ub[v]) and (x[v] - ub[v]) / (1.0 + abs(ub[v])) > tol_rel:
                bounds[v] = 1
    return False, r.copy(), rows, bounds


@_jit
def row_distance(u, v):
    """``cascade._distance``: per-robot Euclidean distance (N,) between two input arrays (N, 2)."""
    out = np.empty(u.shape[0])
    for k in range(u.shape[0]):
        out[k] = math.sqrt((u[k, 0] - v[k, 0]) ** 2 + (u[k, 1] - v[k, 1]) ** 2)
    return out


@_jit
def pair_columns(i, j):
    """``np.column_stack((i, j))`` (M, 2) of two index arrays."""
    out = np.empty((i.shape[0], 2), dtype=np.int64)
    for r in range(i.shape[0]):
        out[r, 0], out[r, 1] = i[r], j[r]
    return out


@_jit
def max_violation(i, j, a, b, c, x, lb, ub):
    """Largest scaled row or bound violation of the flat solution x (2N,), 0 when feasible (``qp._violation``).

    Row r's violation is divided by 1 + |c_r|, a bound's by 1 + |bound|: each against its own size.
    """
    worst = 0.0
    residual = pair_residual(i, j, a, b, c, x.reshape(-1, 2))
    for r in range(residual.shape[0]):
        worst = max(worst, -residual[r] / (1.0 + abs(c[r])))
    for k in range(x.shape[0]):
        if np.isfinite(lb[k]):
            worst = max(worst, (lb[k] - x[k]) / (1.0 + abs(lb[k])))
        if np.isfinite(ub[k]):
            worst = max(worst, (x[k] - ub[k]) / (1.0 + abs(ub[k])))
    return worst


@_jit
def unicycle_step(states, inputs, dt, drift, series_below, series_terms):
    """``safe_swarm_env.dynamics.step``: the exact zero-order-hold step of (11), drift (N, 4) the additive w.

    With th = omega dt, the position moves by e^{i phi} (v dt E1(th) + a dt^2 E2(th)); E1, E2 by
    their power series for |th| < series_below and in closed form above.
    """
    n = states.shape[0]
    out = np.empty((n, 4))
    for k in range(n):
        a = inputs[k, 0] + drift[k, 2]
        omega = inputs[k, 1] + drift[k, 3]
        x, y, v, phi = states[k, 0], states[k, 1], states[k, 2], states[k, 3]
        theta = omega * dt
        if abs(theta) < series_below:
            e1, e2 = 0j, 0j
            power, factorial = 1.0 + 0j, 1.0  # (i th)^m and m!
            for m in range(series_terms):
                e1 += power / (factorial * (m + 1))
                e2 += power / (factorial * (m + 2))
                power *= 1j * theta
                factorial *= m + 1
        else:
            ith = 1j * theta
            eith = np.exp(ith)
            e1 = (eith - 1) / ith
            e2 = eith / ith - (eith - 1) / (ith * ith)
        move = np.exp(1j * phi) * (v * dt * e1 + a * dt * dt * e2)
        out[k, 0] = x + move.real + drift[k, 0] * dt
        out[k, 1] = y + move.imag + drift[k, 1] * dt
        out[k, 2] = v + a * dt
        out[k, 3] = (phi + omega * dt + math.pi) % (2 * math.pi) - math.pi
    return out


_WARM = False


def warm_up() -> None:
    """Load (or, on a new machine, compile) every kernel once, so no control-loop call pays for it.

    Called by the first ``CascadedCBFShield``; loading from the disk cache takes about 0.2 s once
    per process. The arguments have the types the shield passes (C-contiguous float64, intp indices).
    """
    global _WARM
    if _WARM or not ENABLED:
        return
    _WARM = True
    states = np.array([[0.0, 0.0, 0.5, 0.0], [1.0, 0.0, 0.02, 3.0]])
    obstacles = np.array([[0.0, 1.0, 0.2]])
    i, j, one = np.array([0], dtype=np.intp), np.array([1], dtype=np.intp), np.array([0], dtype=np.intp)
    h, _, normal, _ = headway_rows(states, obstacles, i, j, one, one, 0.3, 0.8, 1e-9)
    rows_i, rows_j = np.array([0, 0], dtype=np.intp), np.array([1, -1], dtype=np.intp)
    a, b = unicycle_coefficients(rows_i, rows_j, normal, states, 0.8)
    u = np.ones((2, 2))
    pair_residual(rows_i, rows_j, a, b, h, u)
    any_violated(rows_i, rows_j, a, b, h, u)
    lo, hi = input_bounds(states, 1.0, 1.0, 6.0, 0.02)
    daqp_dense(rows_i, rows_j, a, b, h, np.ones(4), u.ravel(), lo.ravel(), hi.ravel(), 2, 1e30)
    pair_dense(rows_i, rows_j, a, b, 2)
    max_violation(rows_i, rows_j, a, b, h, u.ravel(), lo.ravel(), hi.ravel())
    accept(rows_i, rows_j, a, b, h, u.ravel(), lo.ravel(), hi.ravel(), 1e-6)
    keep = np.ones(2, dtype=np.bool_)
    G, c, mask = shares(rows_i, rows_j, a, b, h, keep, np.full(2, 0.5), 2)
    planar_qps(u, G, c, mask, 1e-9)
    planar_enumerate(u, G, c, mask, 1e-9)
    tightest_rows(rows_i, rows_j, np.argsort(h), 2)
    keys = row_keys(rows_i, rows_j, 2)
    recall_flags(keys, keys, np.ones(2, dtype=np.int32))
    active_keys(keys, sense_flags(h, 1, 3))
    redundant_rows(rows_i, rows_j, a, b, h, lo, hi)
    components(rows_i, rows_j, 2)
    row_distance(u, u)
    pair_columns(rows_i, rows_j)
    flags, box = np.ones(2, dtype=np.int32), np.zeros(4, dtype=np.int32)
    certify(rows_i, rows_j, a, b, h, np.ones(4), u.ravel(), lo.ravel(), hi.ravel(), flags, box, 1e-6, 2)
    feedback_linearize(states, u, 0.05, 0.02, 5.0, 0.1)
    heading_to_world(states, reachable_qp1(rows_i, rows_j, normal, states, 0.8, u, 1.0, 6.0)[2])
    unicycle_step(states, u, 0.02, np.zeros((2, 4)), 0.5, 14)


@_jit
def _robot_tolerance(c, mask, r, tol):
    """Robot r's feasibility tolerance in the planar kernels: tol (1 + largest |c| of its own rows)."""
    scale = 0.0
    for k in range(c.shape[1]):
        if mask[r, k]:
            scale = max(scale, abs(c[r, k]))
    return tol * (1 + scale)


@_jit
def planar_qps(reference, G, c, mask, tol):
    """``decentralized.solve_planar_qps`` for the feasible robots: min |y - r|^2 s.t. G_k . y + c_k >= 0.

    Incremental: take the rows in order; when the optimum so far violates row k, the new optimum
    lies on row k's line (the objective is strictly convex), so it is the clipped projection of r
    onto that line, within the earlier rows: one 1-D interval per row, O(K^2) per robot instead of
    the enumeration's O(K^3). Returns y (N, 2) and feasible (N,); an infeasible robot's y is
    meaningless (the caller replaces it with the enumeration's least-violating candidate).
    """
    n, k_max = c.shape
    y = reference.copy()
    feasible = np.ones(n, dtype=np.bool_)
    for r in range(n):
        eps = _robot_tolerance(c, mask, r, tol)
        yx, yy = reference[r, 0], reference[r, 1]
        for k in range(k_max):
            if not mask[r, k]:
                continue
            gx, gy = G[r, k, 0], G[r, k, 1]
            if gx * yx + gy * yy + c[r, k] >= -eps:
                continue
            norm2 = gx * gx + gy * gy
            if norm2 < 1e-300:  # 0 . y + c < 0: no input satisfies the row
                feasible[r] = False
                break
            shift = (gx * reference[r, 0] + gy * reference[r, 1] + c[r, k]) / norm2
            px, py = reference[r, 0] - shift * gx, reference[r, 1] - shift * gy  # r projected on the line
            norm = math.sqrt(norm2)
            dx, dy = -gy / norm, gx / norm  # along the line
            lo, hi = -np.inf, np.inf
            for m in range(k):
                if not mask[r, m]:
                    continue
                s = G[r, m, 0] * dx + G[r, m, 1] * dy
                v = G[r, m, 0] * px + G[r, m, 1] * py + c[r, m]
                if abs(s) < 1e-12:
                    if v < -eps:
                        lo, hi = np.inf, -np.inf
                        break
                elif s > 0:
                    lo = max(lo, -v / s)
                else:
                    hi = min(hi, -v / s)
            if lo > hi + eps:
                feasible[r] = False
                break
            t = min(max(0.0, lo), hi) if lo <= hi else 0.5 * (lo + hi)
            yx, yy = px + t * dx, py + t * dy
        y[r, 0], y[r, 1] = yx, yy
    return y, feasible


@_jit
def _planar_candidate(G, c, mask, r, yx, yy, rx, ry, eps, best):
    """Score candidate (yx, yy) of robot r against best = [violation, distance, x, y, feasible]."""
    violation = 0.0
    for k in range(c.shape[1]):
        if mask[r, k]:
            violation = max(violation, -(G[r, k, 0] * yx + G[r, k, 1] * yy + c[r, k]))
    distance = (yx - rx) ** 2 + (yy - ry) ** 2
    ok = violation <= eps
    if ok:
        better = best[4] == 0.0 or distance < best[1]
    else:
        better = best[4] == 0.0 and violation + 1e-12 * distance < best[0] + 1e-12 * best[1]
    if better:
        best[0], best[1], best[2], best[3], best[4] = violation, distance, yx, yy, 1.0 if ok else 0.0


@_jit
def planar_enumerate(reference, G, c, mask, tol):
    """``decentralized._enumerate`` over every masked row: the closest feasible candidate (the reference,
    its projection on each line, each crossing of two lines), else the least-violating one."""
    n, k_max = c.shape
    y = np.empty((n, 2))
    feasible = np.empty(n, dtype=np.bool_)
    best = np.empty(5)
    for r in range(n):
        eps = _robot_tolerance(c, mask, r, tol)
        rx, ry = reference[r, 0], reference[r, 1]
        best[0], best[1], best[4] = np.inf, np.inf, 0.0
        _planar_candidate(G, c, mask, r, rx, ry, rx, ry, eps, best)
        for p in range(k_max):
            if not mask[r, p]:
                continue
            gx, gy = G[r, p, 0], G[r, p, 1]
            norm2 = max(gx * gx + gy * gy, 1e-300)
            shift = (gx * rx + gy * ry + c[r, p]) / norm2
            _planar_candidate(G, c, mask, r, rx - shift * gx, ry - shift * gy, rx, ry, eps, best)
            for q in range(p + 1, k_max):
                if not mask[r, q]:
                    continue
                det = gx * G[r, q, 1] - gy * G[r, q, 0]
                if abs(det) <= 1e-12:
                    continue
                vx = (-c[r, p] * G[r, q, 1] + c[r, q] * gy) / det  # g_p . v = -c_p, g_q . v = -c_q
                vy = (-gx * c[r, q] + G[r, q, 0] * c[r, p]) / det
                _planar_candidate(G, c, mask, r, vx, vy, rx, ry, eps, best)
        y[r, 0], y[r, 1], feasible[r] = best[2], best[3], best[4] == 1.0
    return y, feasible


@_jit
def shares(i, j, a, b, c, keep, w, n_robots):
    """``decentralized.shares``: pair rows split into per-robot rows (G (N, K, 2), c (N, K), mask (N, K)).

    Robot i gets w c + a . u_i >= 0 (all of c for an obstacle row, j < 0), robot j gets
    (1 - w) c + b . u_j >= 0; each robot's rows in the numpy order: first those where it is i, then
    those where it is j, each in row order.
    """
    m = i.shape[0]
    count = np.zeros(n_robots, dtype=np.int64)
    for r in range(m):
        if keep[r]:
            count[i[r]] += 1
            if j[r] >= 0:
                count[j[r]] += 1
    k = 1
    for q in range(n_robots):
        k = max(k, count[q])
    G = np.zeros((n_robots, k, 2))
    out = np.zeros((n_robots, k))
    mask = np.zeros((n_robots, k), dtype=np.bool_)
    fill = np.zeros(n_robots, dtype=np.int64)
    for r in range(m):
        if keep[r]:
            q, s = i[r], fill[i[r]]
            G[q, s, 0], G[q, s, 1] = a[r, 0], a[r, 1]
            out[q, s] = (w[r] if j[r] >= 0 else 1.0) * c[r]
            mask[q, s] = True
            fill[q] += 1
    for r in range(m):
        if keep[r] and j[r] >= 0:
            q, s = j[r], fill[j[r]]
            G[q, s, 0], G[q, s, 1] = b[r, 0], b[r, 1]
            out[q, s] = (1.0 - w[r]) * c[r]
            mask[q, s] = True
            fill[q] += 1
    return G, out, mask
