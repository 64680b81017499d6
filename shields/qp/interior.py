"""The relaxed rung's QP by a primal-dual interior-point method on the robots' inputs alone.

The relaxed QP (``relaxed``): min 1/2 (x - r)^T W (x - r) + rho/2 |s|^2  s.t.  A x + c + s >= 0, lo <= x <= hi,
with one slack per pair row. A generic sparse backend sees 2N + M variables; here the slacks and the rows'
multipliers are eliminated from each Newton system, which leaves the 2N x 2N matrix
W + A^T D A + D_box (D diagonal, positive): it is formed row by row (four non-zeros per row) and factored
densely by a compiled Cholesky. One call costs 20-75 such factorizations whatever the number of rows, so every
row enters at once, without constraint-generation rounds: the layer takes it when the clipped reference violates
3 rows per variable or more (``relaxed.INTERIOR_FROM_VIOLATED``), where generation's slack QPs grow large.

Measured on the unsafe 200-robot 0.4 m grid of issue 14 (400 variables, 10,479 rows, 2,595 violated at the
clipped reference): generation over the slack QP through piqp took 5 rounds and 297 ms, this solver 36
iterations and 100-110 ms, to the same optimum (objectives equal to 1e-8, inputs to 7e-4: piqp's accuracy).
Its whole loop is one compiled kernel (``_mehrotra``; session 10), with the same iterates as the numpy loop before
it (inputs equal to 2e-14) and 0-11% faster (that QP: 71-81 ms before, 65-83 ms after, alternated in one process
with another job on the second core): the 36 Cholesky factorizations are most of the time. Session 12's blocked
Cholesky and 2 x 2-block normal matrix: that QP 52-56 ms, the denser crowds' QP1s (53-66 iterations) 137 -> 97-110
ms.

The method is Mehrotra's predictor-corrector on the KKT system of the slack form, started from a point
inside the box (rows may start violated: an infeasible start). It stops when the residuals, relative to the
data, and the complementarity gap are below ``TOLERANCE``, and returns None after ``MAX_ITERATIONS`` or on a
non-finite or non-positive-definite system: the caller then takes its other relaxed solvers.
"""

from __future__ import annotations

import numpy as np

from .._compile import jit, registers_warm_up
from ..barriers import PairConstraints, pair_normal, pair_residual, pair_transpose

MAX_VARIABLES = 800  # 2 x robots in the rows up to which this solver is used (400 robots: ~13 ms per factorization)
MAX_ITERATIONS = 100  # the tempered overlapping 200-robot crowds took up to 75
TOLERANCE = 1e-9  # relative residuals and gap at which the iteration stops
_STEP_TO_BOUNDARY = 0.99  # fraction of the way to the boundary of t, z >= 0 each step takes


@jit(fastmath=True)
def _dot(m, i, k, start, stop):
    """sum over p in [start, stop) of m[i, p] m[k, p]: two rows' inner product, contiguous."""
    total = 0.0
    for p in range(start, stop):
        total += m[i, p] * m[k, p]
    return total


@jit(fastmath=True)
def _block_products(m, i0, k0):
    """m[i0:i0 + 4, k0:k0 + 4] -= m[i0:i0 + 4, :k0] m[k0:k0 + 4, :k0]^T: sixteen inner products in one pass over
    the eight rows, each element loaded once for four products (registers, not memory, carry the sums)."""
    s00 = s01 = s02 = s03 = s10 = s11 = s12 = s13 = 0.0
    s20 = s21 = s22 = s23 = s30 = s31 = s32 = s33 = 0.0
    for p in range(k0):
        a0, a1, a2, a3 = m[i0, p], m[i0 + 1, p], m[i0 + 2, p], m[i0 + 3, p]
        b0, b1, b2, b3 = m[k0, p], m[k0 + 1, p], m[k0 + 2, p], m[k0 + 3, p]
        s00 += a0 * b0
        s01 += a0 * b1
        s02 += a0 * b2
        s03 += a0 * b3
        s10 += a1 * b0
        s11 += a1 * b1
        s12 += a1 * b2
        s13 += a1 * b3
        s20 += a2 * b0
        s21 += a2 * b1
        s22 += a2 * b2
        s23 += a2 * b3
        s30 += a3 * b0
        s31 += a3 * b1
        s32 += a3 * b2
        s33 += a3 * b3
    m[i0, k0], m[i0, k0 + 1], m[i0, k0 + 2], m[i0, k0 + 3] = (
        m[i0, k0] - s00, m[i0, k0 + 1] - s01, m[i0, k0 + 2] - s02, m[i0, k0 + 3] - s03,
    )  # fmt: skip
    m[i0 + 1, k0], m[i0 + 1, k0 + 1], m[i0 + 1, k0 + 2], m[i0 + 1, k0 + 3] = (
        m[i0 + 1, k0] - s10, m[i0 + 1, k0 + 1] - s11, m[i0 + 1, k0 + 2] - s12, m[i0 + 1, k0 + 3] - s13,
    )  # fmt: skip
    m[i0 + 2, k0], m[i0 + 2, k0 + 1], m[i0 + 2, k0 + 2], m[i0 + 2, k0 + 3] = (
        m[i0 + 2, k0] - s20, m[i0 + 2, k0 + 1] - s21, m[i0 + 2, k0 + 2] - s22, m[i0 + 2, k0 + 3] - s23,
    )  # fmt: skip
    m[i0 + 3, k0], m[i0 + 3, k0 + 1], m[i0 + 3, k0 + 2], m[i0 + 3, k0 + 3] = (
        m[i0 + 3, k0] - s30, m[i0 + 3, k0 + 1] - s31, m[i0 + 3, k0 + 2] - s32, m[i0 + 3, k0 + 3] - s33,
    )  # fmt: skip


@jit(fastmath=True)
def cholesky(m):
    """The lower Cholesky factor of m (K, K), from its lower triangle, written over it; False when m is not
    numerically positive definite. Compiled rather than LAPACK's: a threaded BLAS on a loaded 2-core machine took
    180-250 ms where this takes under 1 ms (K = 400).

    Row by row (each entry an inner product of two contiguous rows), in blocks of four rows against four columns
    (``_block_products``): at K = 400, 0.6 ms against 1.2-1.4 ms for one row at a time and 0.8-0.9 ms for
    single-threaded LAPACK ``dpotrf`` (session 12, this machine). Rows past the last multiple of four go one at a
    time."""
    n = m.shape[0]
    for i0 in range(0, n, 4):
        rows = min(4, n - i0)
        for k0 in range(0, i0, 4):  # i0 is a multiple of 4: every column block left of it is whole
            start = 0
            if rows == 4:
                _block_products(m, i0, k0)
                start = k0
            for i in range(i0, i0 + rows):
                for k in range(k0, k0 + 4):
                    m[i, k] = (m[i, k] - _dot(m, i, k, start, k)) / m[k, k]
        for i in range(i0, i0 + rows):  # the diagonal block
            for k in range(i0, i):
                m[i, k] = (m[i, k] - _dot(m, i, k, 0, k)) / m[k, k]
            d = m[i, i] - _dot(m, i, i, 0, i)
            if not d > 0.0:
                return False
            m[i, i] = np.sqrt(d)
    return True


@jit(fastmath=True)
def cholesky_solve(factor, rhs):
    """x with L L^T x = rhs for the lower factor L of ``cholesky``: forward along L's rows, then backward
    subtracting each solved x_p times L's row p (both passes read rows, contiguous)."""
    n = rhs.shape[0]
    y = rhs.copy()
    for k in range(n):
        y[k] = (y[k] - _dot_vector(factor, k, y, k)) / factor[k, k]
    for p in range(n - 1, -1, -1):
        y[p] /= factor[p, p]
        v = y[p]
        for k in range(p):
            y[k] -= factor[p, k] * v
    return y


@jit(fastmath=True)
def _dot_vector(m, i, y, stop):
    """sum over p < stop of m[i, p] y[p]."""
    total = 0.0
    for p in range(stop):
        total += m[i, p] * y[p]
    return total


@jit
def _direction(i, j, a, b, w, sign, var, live, penalty, t, z, d, factor, rp, rd, rs, rc, dx, dz, dt, ds, work):
    """The Newton step on the KKT system with complementarity residuals rc (t z - target) into dx, dz, dt, ds: the
    slacks and multipliers eliminated, (W + A^T D A + D_bounds) dx = rhs solved with the Cholesky ``factor``."""
    m = ds.shape[0]
    for e in range(t.shape[0]):  # b = -rp (+ rs / rho for a row) - rc / z, kept in dt until dt is written
        dt[e] = -rp[e] - rc[e] / z[e] if live[e] else 0.0
        if e < m:
            dt[e] += rs[e] / penalty
        work[e] = d[e] * dt[e]
    rhs = pair_transpose(i, j, a, b, work[:m], w.shape[0] // 2).ravel() - rd
    for e in range(m, t.shape[0]):
        rhs[var[e]] += sign[e] * work[e]
    dx[:] = cholesky_solve(factor, rhs)
    work[:m] = pair_residual(i, j, a, b, np.zeros(m), dx.reshape(-1, 2))  # A dx
    for e in range(t.shape[0]):
        if e >= m:
            work[e] = sign[e] * dx[var[e]]
        dz[e] = d[e] * (dt[e] - work[e]) if live[e] else 0.0
        dt[e] = -(rc[e] + t[e] * dz[e]) / z[e] if live[e] else 0.0
    for r in range(m):
        ds[r] = (dz[r] - rs[r]) / penalty


@jit
def _largest_step(t, dt, z, dz, live):
    """The largest step in (0, 1] that keeps every live pair (t, z) non-negative."""
    step = 1.0
    for e in range(t.shape[0]):
        if live[e]:
            if dt[e] < 0.0:
                step = min(step, -t[e] / dt[e])
            if dz[e] < 0.0:
                step = min(step, -z[e] / dz[e])
    return step


@jit
def _gap(t, z, live, step, dt, dz):
    """sum (t + step dt)(z + step dz) over the live pairs: the complementarity gap after a step."""
    total = 0.0
    for e in range(t.shape[0]):
        if live[e]:
            total += (t[e] + step * dt[e]) * (z[e] + step * dz[e])
    return total


@jit
def _bound_multipliers(residual, z, live, m):
    """Raise the bound multipliers z of the start by the inputs' dual residual (nv,) (W (x - r) - A^T z_rows): a
    positive one onto the lower bound's, a negative one onto the upper bound's, when that bound is finite.

    With every row's multiplier at sqrt(rho), A^T z is large where a robot is in many rows (1.3e5 on the 200 robots
    dropped at random into a 3.5 m square), and the first 25 steps of the start without this were 0.2-7% of the
    Newton step, blocked by the bounds' multipliers. With it, the unsafe 200-robot crowds' six relaxed QPs took
    34/27/45/29/59/47 iterations instead of 37/28/53/32/66/58 (session 18), to the same optimum within the stopping
    tolerance."""
    nv = residual.shape[0]
    for v in range(nv):
        if residual[v] > 0.0 and live[m + v]:
            z[m + v] += residual[v]
        elif residual[v] < 0.0 and live[m + nv + v]:
            z[m + nv + v] -= residual[v]


@jit
def _mehrotra(i, j, a, b, c, w, r, lo, hi, penalty, tolerance, iterations):
    """Mehrotra's predictor-corrector on the relaxed QP in local indices (flat inputs x, two per robot, box lo <= x
    <= hi with infinite sides): (x, True) on convergence, else (x, False) after ``iterations``, on a system that is
    not positive definite or on a non-finite iterate.

    The complementarity pairs (t, z) are the M rows' (A x + c + s = t), then each variable's lower bound
    (x - lo = t), then its upper one (hi - x = t), ``live`` where the bound is finite; ``sign`` and ``var`` map a
    bound pair to its variable."""
    m, nv = c.shape[0], w.shape[0]
    pairs = m + 2 * nv
    sign, var, live = np.zeros(pairs), np.zeros(pairs, dtype=np.int64), np.ones(pairs, dtype=np.bool_)
    bound = np.empty(pairs)  # lo, then hi, for the bound pairs
    for v in range(nv):
        sign[m + v], var[m + v], live[m + v], bound[m + v] = 1.0, v, np.isfinite(lo[v]), lo[v]
        sign[m + nv + v], var[m + nv + v], live[m + nv + v], bound[m + nv + v] = -1.0, v, np.isfinite(hi[v]), hi[v]
    root = np.sqrt(penalty)
    # the start: inside the box (the clipped reference moved off the bounds), the slack that makes every row hold,
    # the rows' slack variables 0.1 past their value and every multiplier sqrt(rho), a bound's raised by what
    # leaves the inputs' dual residual W (x - r) - A^T z - z_lo + z_hi at zero (``_bound_multipliers``)
    x = r.copy()
    for v in range(nv):
        margin = 0.01 * (hi[v] - lo[v]) if live[m + v] and live[m + nv + v] else 1.0
        if live[m + v]:
            x[v] = max(x[v], lo[v] + margin)
        if live[m + nv + v]:
            x[v] = min(x[v], hi[v] - margin)
    t, z, s = np.ones(pairs), np.where(live, root, 0.0), np.empty(m)
    t[:m] = pair_residual(i, j, a, b, c, x.reshape(-1, 2))
    for e in range(pairs):
        if e < m:
            s[e] = max(-t[e], 0.0)
            t[e] = max(t[e], 0.0) + 0.1
        elif live[e]:
            t[e] = sign[e] * (x[var[e]] - bound[e])
    _bound_multipliers(w * (x - r) - pair_transpose(i, j, a, b, z[:m], nv // 2).ravel(), z, live, m)
    count = np.count_nonzero(live)
    scale_primal = 1.0 + max(np.abs(c).max() if m else 0.0, np.abs(np.where(live[m : m + nv], lo, 0.0)).max())
    scale_primal += np.abs(np.where(live[m + nv :], hi, 0.0)).max()
    scale_dual = 1.0 + np.abs(w * r).max()
    rp, rs, rd, rc, d, work = (
        np.zeros(pairs),
        np.empty(m),
        np.empty(nv),
        np.empty(pairs),
        np.ones(pairs),
        np.empty(pairs),
    )
    dx, dz, dt, ds = np.empty(nv), np.empty(pairs), np.empty(pairs), np.empty(m)  # the predictor step
    cx, cz, ct, cs = np.empty(nv), np.empty(pairs), np.empty(pairs), np.empty(m)  # the corrected step
    diagonal = np.empty(nv)
    for _ in range(iterations):
        # the KKT residuals: the pairs' primal (A x + c + s - t; x - lo - t; hi - x - t), the inputs' dual
        # (W (x - r) - A^T z - z_lo + z_hi) and the slacks' (rho s - z)
        rp[:m] = pair_residual(i, j, a, b, c, x.reshape(-1, 2))
        primal, dual = 0.0, 0.0
        rd[:] = w * (x - r) - pair_transpose(i, j, a, b, z[:m], nv // 2).ravel()
        for e in range(pairs):
            if e < m:
                rp[e] += s[e] - t[e]
                rs[e] = penalty * s[e] - z[e]
                dual = max(dual, abs(rs[e]) / (1.0 + penalty))
            elif live[e]:
                rp[e] = sign[e] * (x[var[e]] - bound[e]) - t[e]
                rd[var[e]] -= sign[e] * z[e]
            primal = max(primal, abs(rp[e]))
        dual = max(dual, np.abs(rd).max())
        mu = _gap(t, z, live, 0.0, t, z) / count
        if primal <= tolerance * scale_primal and dual <= tolerance * scale_dual and mu <= tolerance * scale_dual:
            return x, True
        diagonal[:] = w
        for e in range(pairs):
            if e < m:
                d[e] = 1.0 / (1.0 / penalty + t[e] / z[e])
            elif live[e]:
                d[e] = z[e] / t[e]
                diagonal[var[e]] += d[e]
        factor = pair_normal(i, j, a, b, d[:m], diagonal)
        if not cholesky(factor):
            return x, False
        rc[:] = t * z
        _direction(i, j, a, b, w, sign, var, live, penalty, t, z, d, factor, rp, rd, rs, rc, dx, dz, dt, ds, work)
        step = _largest_step(t, dt, z, dz, live)
        sigma = (_gap(t, z, live, step, dt, dz) / count / mu) ** 3 if mu > 0 else 0.0  # Mehrotra's centring
        rc[:] = t * z + dt * dz - sigma * mu
        _direction(i, j, a, b, w, sign, var, live, penalty, t, z, d, factor, rp, rd, rs, rc, cx, cz, ct, cs, work)
        step = _STEP_TO_BOUNDARY * _largest_step(t, ct, z, cz, live)
        x += step * cx
        s += step * cs
        t += step * ct
        z += step * cz
        if not (np.isfinite(x).all() and np.isfinite(z).all()):
            return x, False
    return x, False


def relaxed_interior(cons: PairConstraints, weights, reference, lb, ub, penalty: float) -> np.ndarray | None:
    """The relaxed QP's optimum u (N, 2) (robots in no row keep their clipped reference), or None (see module)."""
    n = reference.shape[0]
    robots = np.unique(np.concatenate((cons.i, cons.j[cons.j >= 0])))
    k = robots.shape[0]
    if 2 * k > MAX_VARIABLES:
        return None
    position = np.full(n, -1)
    position[robots] = np.arange(k)
    i, j = position[cons.i], np.where(cons.j >= 0, position[np.maximum(cons.j, 0)], -1)
    lo, hi = lb[robots].ravel(), ub[robots].ravel()
    has_lo, has_hi = np.isfinite(lo), np.isfinite(hi)
    both = has_lo & has_hi
    if np.any(hi[both] - lo[both] <= 1e-12 * (1.0 + np.abs(lo[both]))):
        return None  # a box of no width has no interior to start from
    w, r = weights[robots].ravel(), reference[robots].ravel()
    a, b, c = (np.ascontiguousarray(v, dtype=float) for v in (cons.a, cons.b, cons.c))
    x, converged = _mehrotra(i, j, a, b, c, w, r, lo, hi, float(penalty), TOLERANCE, MAX_ITERATIONS)
    if not converged:
        return None
    u = np.minimum(np.maximum(reference, lb), ub)
    u[robots] = np.clip(x, lo, hi).reshape(k, 2)
    return u


@registers_warm_up
def _warm_up() -> None:
    spd = np.eye(2)
    cholesky(spd)
    cholesky_solve(spd, np.ones(2))
    i, j, box = np.array([0], dtype=np.intp), np.array([-1], dtype=np.intp), np.ones(2)
    _mehrotra(i, j, np.ones((1, 2)), np.zeros((1, 2)), np.array([-3.0]), box, 0 * box, -box, box, 1e6, TOLERANCE, 9)
