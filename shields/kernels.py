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

    Returns (h, drift, normal); an obstacle is a static point with keep distance D_s/2 + r.
    """
    m_pairs, m_obst = i.shape[0], oi.shape[0]
    m = m_pairs + m_obst
    h = np.empty(m)
    drift = np.empty(m)
    normal = np.empty((m, 2))
    for r in range(m):
        a = i[r] if r < m_pairs else oi[r - m_pairs]
        va = states[a, 2]
        vxa, vya = va * math.cos(states[a, 3]), va * math.sin(states[a, 3])
        if r < m_pairs:
            b = j[r]
            vb = states[b, 2]
            dx, dy = states[a, 0] - states[b, 0], states[a, 1] - states[b, 1]
            dvx, dvy = vxa - vb * math.cos(states[b, 3]), vya - vb * math.sin(states[b, 3])
            keep = safe_distance
        else:
            o = oc[r - m_pairs]
            dx, dy = states[a, 0] - obstacles[o, 0], states[a, 1] - obstacles[o, 1]
            dvx, dvy = vxa, vya
            keep = safe_distance / 2 + obstacles[o, 2]
        dist = math.hypot(dx, dy)
        if dist < eps_distance:
            dist, nx, ny = eps_distance, 1.0, 0.0
        else:
            nx, ny = dx / dist, dy / dist
        ndv = nx * dvx + ny * dvy
        h[r] = dist - keep + headway * ndv
        drift[r] = ndv + headway * (dvx * dvx + dvy * dvy - ndv * ndv) / dist
        normal[r, 0], normal[r, 1] = nx, ny
    return h, drift, normal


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
def _row_value(i, j, a, b, c, u, r):
    """Row r of ``PairConstraints.residual``: c + a . u_i + b . u_j, u (N, 2)."""
    value = c[r] + a[r, 0] * u[i[r], 0] + a[r, 1] * u[i[r], 1]
    if j[r] >= 0:
        value += b[r, 0] * u[j[r], 0] + b[r, 1] * u[j[r], 1]
    return value


@_jit
def any_violated(i, j, a, b, c, u):
    """``(PairConstraints.residual(u) < 0).any()`` without the residual array."""
    for r in range(i.shape[0]):
        if _row_value(i, j, a, b, c, u, r) < 0.0:
            return True
    return False


@_jit
def pair_residual(i, j, a, b, c, u):
    """``PairConstraints.residual(u)``: c + a . u_i + b . u_j per row (M,)."""
    out = np.empty(i.shape[0])
    for r in range(i.shape[0]):
        out[r] = _row_value(i, j, a, b, c, u, r)
    return out


@_jit
def _unicycle_row(out, r, nx, ny, state, gain, sign):
    """out[r] = sign * gain [n . e, v n . e_perp] for one robot's state [x, y, v, phi]."""
    c, s = math.cos(state[3]), math.sin(state[3])
    out[r, 0] = sign * (gain * (nx * c + ny * s))
    out[r, 1] = sign * (gain * state[2] * (ny * c - nx * s))


@_jit
def unicycle_coefficients(i, j, normal, states, gain):
    """The (a, b) of ``barriers.unicycle_constraints``: gain [n . e_k, v_k n . e_k_perp], b negated."""
    m = i.shape[0]
    a = np.empty((m, 2))
    b = np.empty((m, 2))
    for r in range(m):
        nx, ny = normal[r, 0], normal[r, 1]
        _unicycle_row(a, r, nx, ny, states[i[r]], gain, 1.0)
        _unicycle_row(b, r, nx, ny, states[j[r] if j[r] >= 0 else 0], gain, -1.0)
    return a, b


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

    Returns (ok, x clipped to [lb, ub]): ok when x is finite and violates no row or bound by more
    than tol_rel * (1 + max |c|).
    """
    scale = 0.0
    for r in range(c.shape[0]):
        scale = max(scale, abs(c[r]))
    out = np.empty(x.shape[0])
    for k in range(x.shape[0]):
        if not np.isfinite(x[k]):
            return False, out
        out[k] = min(max(x[k], lb[k]), ub[k])
    return max_violation(i, j, a, b, c, x, lb, ub) <= tol_rel * (1 + scale), out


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
def max_violation(i, j, a, b, c, x, lb, ub):
    """Largest row or bound violation of the flat solution x (2N,), 0 when feasible (``qp._violation``)."""
    worst = 0.0
    u = x.reshape(-1, 2)
    for r in range(i.shape[0]):
        worst = max(worst, -_row_value(i, j, a, b, c, u, r))
    for k in range(x.shape[0]):
        worst = max(worst, lb[k] - x[k], x[k] - ub[k])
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
    h, _, normal = headway_rows(states, obstacles, i, j, one, one, 0.3, 0.8, 1e-9)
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
    feedback_linearize(states, u, 0.05, 0.02, 5.0, 0.1)
    unicycle_step(states, u, 0.02, np.zeros((2, 4)), 0.5, 14)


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
        scale = 0.0
        for k in range(k_max):
            if mask[r, k]:
                scale = max(scale, abs(c[r, k]))
        eps = tol * (1 + scale)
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
        scale = 0.0
        for k in range(k_max):
            if mask[r, k]:
                scale = max(scale, abs(c[r, k]))
        eps = tol * (1 + scale)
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
