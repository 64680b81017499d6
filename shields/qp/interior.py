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

The method is Mehrotra's predictor-corrector on the KKT system of the slack form, started from a point
inside the box (rows may start violated: an infeasible start). It stops when the residuals, relative to the
data, and the complementarity gap are below ``TOLERANCE``, and returns None after ``MAX_ITERATIONS`` or on a
non-finite or non-positive-definite system: the caller then takes its other relaxed solvers.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._compile import jit, registers_warm_up
from ..barriers import PairConstraints, pair_normal, pair_residual, pair_transpose

MAX_VARIABLES = 800  # 2 x robots in the rows up to which this solver is used (400 robots: ~13 ms per factorization)
MAX_ITERATIONS = 100  # the tempered overlapping 200-robot crowds took up to 75
TOLERANCE = 1e-9  # relative residuals and gap at which the iteration stops
_STEP_TO_BOUNDARY = 0.99  # fraction of the way to the boundary of t, z >= 0 each step takes


@jit
def _gap(t, z, t_lo, z_lo, t_hi, z_hi, step, dt, dz, dt_lo, dz_lo, dt_hi, dz_hi):
    """sum (t + step dt)(z + step dz) over rows and bounds: the complementarity gap after a step (compiled: a
    BLAS dot product of 10,000 entries is threaded, and slow on a loaded machine)."""
    total = 0.0
    for k in range(t.shape[0]):
        total += (t[k] + step * dt[k]) * (z[k] + step * dz[k])
    for k in range(t_lo.shape[0]):
        total += (t_lo[k] + step * dt_lo[k]) * (z_lo[k] + step * dz_lo[k])
    for k in range(t_hi.shape[0]):
        total += (t_hi[k] + step * dt_hi[k]) * (z_hi[k] + step * dz_hi[k])
    return total


@jit(fastmath=True)
def cholesky(m):
    """The lower Cholesky factor of m (K, K), from its lower triangle, written over it (row by row, so each inner
    product runs along contiguous rows); False when m is not numerically positive definite. Compiled rather than
    LAPACK's: a threaded BLAS on a loaded 2-core machine took 180-250 ms where this takes 1.7 ms (K = 400)."""
    n = m.shape[0]
    for k in range(n):
        d = m[k, k]
        for p in range(k):
            d -= m[k, p] * m[k, p]
        if not d > 0.0:
            return False
        d = np.sqrt(d)
        m[k, k] = d
        for i in range(k + 1, n):
            v = m[i, k]
            for p in range(k):
                v -= m[i, p] * m[k, p]
            m[i, k] = v / d
    return True


@jit(fastmath=True)
def cholesky_solve(factor, rhs):
    """x with L L^T x = rhs for the lower factor L of ``cholesky``."""
    n = rhs.shape[0]
    y = rhs.copy()
    for k in range(n):
        v = y[k]
        for p in range(k):
            v -= factor[k, p] * y[p]
        y[k] = v / factor[k, k]
    for k in range(n - 1, -1, -1):
        v = y[k]
        for p in range(k + 1, n):
            v -= factor[p, k] * y[p]
        y[k] = v / factor[k, k]
    return y


@jit
def _largest_step(t, dt, z, dz, t_lo, dt_lo, z_lo, dz_lo, t_hi, dt_hi, z_hi, dz_hi):
    """The largest step in (0, 1] that keeps every pair (t, z) of rows and bounds non-negative."""
    step = 1.0
    for value, change in ((t, dt), (z, dz), (t_lo, dt_lo), (z_lo, dz_lo), (t_hi, dt_hi), (z_hi, dz_hi)):
        for k in range(value.shape[0]):
            if change[k] < 0.0:
                step = min(step, -value[k] / change[k])
    return step


class _Rows(NamedTuple):
    """The relaxed QP in local indices: rows (i, j, a, b, c) over k robots, W's diagonal w, reference r, the box
    (finite sides ``has_lo``, ``has_hi``) and rho."""

    i: np.ndarray
    j: np.ndarray
    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    k: int
    w: np.ndarray
    r: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    has_lo: np.ndarray
    has_hi: np.ndarray
    penalty: float
    zero: np.ndarray  # (M,) zeros: the rows' c when a step, not a point, is evaluated

    def rows_at(self, x: np.ndarray, c: np.ndarray | None = None) -> np.ndarray:
        """A x + c (M,) at flat x (2k,); ``c``: another input-free part (``zero`` for A x)."""
        return pair_residual(self.i, self.j, self.a, self.b, self.c if c is None else c, x.reshape(self.k, 2))

    def transpose(self, y: np.ndarray) -> np.ndarray:
        """A^T y, flat (2k,)."""
        return pair_transpose(self.i, self.j, self.a, self.b, y, self.k).ravel()


class _Point(NamedTuple):
    """An iterate (or a step): inputs x, row slacks s, the rows' slack variables t and multipliers z, and the
    bounds' (t_lo, z_lo on finite lower bounds, t_hi, z_hi on finite upper ones)."""

    x: np.ndarray
    s: np.ndarray
    t: np.ndarray
    z: np.ndarray
    t_lo: np.ndarray
    z_lo: np.ndarray
    t_hi: np.ndarray
    z_hi: np.ndarray

    def moved(self, step: float, by: _Point) -> _Point:
        return _Point(*(v + step * dv for v, dv in zip(self, by, strict=True)))

    def largest_step(self, by: _Point) -> float:
        return _largest_step(self.t, by.t, self.z, by.z, self.t_lo, by.t_lo, self.z_lo, by.z_lo, self.t_hi,
                             by.t_hi, self.z_hi, by.z_hi)  # fmt: skip

    def gap(self, step: float = 0.0, by: _Point | None = None) -> float:
        """sum t z over rows and bounds at self + step by."""
        by = self if by is None else by
        return _gap(self.t, self.z, self.t_lo, self.z_lo, self.t_hi, self.z_hi, step, by.t, by.z, by.t_lo, by.z_lo,
                    by.t_hi, by.z_hi)  # fmt: skip


def _start(q: _Rows) -> _Point:
    """Inside the box (the clipped reference moved off the bounds), the slack that makes every row hold, the
    rows' slack variables 0.1 past their value and every multiplier sqrt(rho): of a dozen starts measured on
    the issue-14 crowds, the fewest iterations (24-36)."""
    both = q.has_lo & q.has_hi
    margin = np.where(both, 0.01 * (q.hi - q.lo), 1.0)
    x = np.clip(q.r, np.where(q.has_lo, q.lo + margin, -np.inf), np.where(q.has_hi, q.hi - margin, np.inf))
    g = q.rows_at(x)
    t_lo, t_hi = (x - q.lo)[q.has_lo], (q.hi - x)[q.has_hi]
    root = np.sqrt(q.penalty)
    return _Point(x, np.maximum(-g, 0.0), np.maximum(g, 0.0) + 0.1, np.full(g.shape[0], root), t_lo,
                  np.full(t_lo.shape[0], root), t_hi, np.full(t_hi.shape[0], root))  # fmt: skip


def _residuals(q: _Rows, p: _Point):
    """The KKT residuals at p: rows' primal (A x + c + s - t), the bounds' (x - lo - t_lo, hi - x - t_hi), the
    inputs' dual (W (x - r) - A^T z - z_lo + z_hi) and the slacks' (rho s - z)."""
    rp = q.rows_at(p.x) + p.s - p.t
    rp_lo, rp_hi = (p.x - q.lo)[q.has_lo] - p.t_lo, (q.hi - p.x)[q.has_hi] - p.t_hi
    rd = q.w * (p.x - q.r) - q.transpose(p.z)
    rd[q.has_lo] -= p.z_lo
    rd[q.has_hi] += p.z_hi
    return rp, rp_lo, rp_hi, rd, q.penalty * p.s - p.z


def _direction(q: _Rows, p: _Point, residuals, factor, weights, rc, rc_lo, rc_hi) -> _Point:
    """The Newton step on the KKT system with complementarity residuals rc (t z - target, rows and bounds): the
    slacks and multipliers eliminated, (W + A^T D A + D_lo + D_hi) dx = rhs solved with the ``factor`` of it;
    ``weights`` = (D, D_lo, D_hi)."""
    rp, rp_lo, rp_hi, rd, rs = residuals
    d, d_lo, d_hi = weights
    b_r = -rp + rs / q.penalty - rc / p.z
    b_lo, b_hi = -rp_lo - rc_lo / p.z_lo, -rp_hi - rc_hi / p.z_hi
    rhs = -rd + q.transpose(d * b_r)
    rhs[q.has_lo] += d_lo * b_lo
    rhs[q.has_hi] -= d_hi * b_hi
    dx = cholesky_solve(factor, rhs)
    dz = d * (b_r - q.rows_at(dx, q.zero))
    dz_lo, dz_hi = d_lo * (b_lo - dx[q.has_lo]), d_hi * (b_hi + dx[q.has_hi])
    dt, dt_lo, dt_hi = -(rc + p.t * dz) / p.z, -(rc_lo + p.t_lo * dz_lo) / p.z_lo, -(rc_hi + p.t_hi * dz_hi) / p.z_hi
    return _Point(dx, (dz - rs) / q.penalty, dt, dz, dt_lo, dz_lo, dt_hi, dz_hi)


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
    q = _Rows(i, j, cons.a, cons.b, cons.c, k, w, r, lo, hi, has_lo, has_hi, penalty, np.zeros(cons.c.shape[0]))
    p = _start(q)
    count = cons.c.shape[0] + p.t_lo.shape[0] + p.t_hi.shape[0]
    scale_primal = 1.0 + max(np.abs(cons.c).max(initial=0.0), np.abs(lo[has_lo]).max(initial=0.0))
    scale_primal += np.abs(hi[has_hi]).max(initial=0.0)
    scale_dual = 1.0 + np.abs(w * r).max(initial=0.0)
    for _ in range(MAX_ITERATIONS):
        residuals = _residuals(q, p)
        rp, rp_lo, rp_hi, rd, rs = residuals
        mu = p.gap() / count
        primal = max(np.abs(rp).max(initial=0.0), np.abs(rp_lo).max(initial=0.0), np.abs(rp_hi).max(initial=0.0))
        dual = max(np.abs(rd).max(initial=0.0), np.abs(rs).max(initial=0.0) / (1.0 + penalty))
        if primal <= TOLERANCE * scale_primal and dual <= TOLERANCE * scale_dual and mu <= TOLERANCE * scale_dual:
            u = np.minimum(np.maximum(reference, lb), ub)
            u[robots] = np.clip(p.x, lo, hi).reshape(k, 2)
            return u
        d = 1.0 / (1.0 / penalty + p.t / p.z)
        d_lo, d_hi = p.z_lo / p.t_lo, p.z_hi / p.t_hi
        diagonal = w.copy()
        diagonal[has_lo] += d_lo
        diagonal[has_hi] += d_hi
        factor = pair_normal(i, j, cons.a, cons.b, d, diagonal)
        if not cholesky(factor):
            return None
        scaling = (d, d_lo, d_hi)
        affine = _direction(q, p, residuals, factor, scaling, p.t * p.z, p.t_lo * p.z_lo, p.t_hi * p.z_hi)
        sigma = (p.gap(p.largest_step(affine), affine) / count / mu) ** 3 if mu > 0 else 0.0  # Mehrotra's centring
        target = sigma * mu
        step = _direction(q, p, residuals, factor, scaling, p.t * p.z + affine.t * affine.z - target,
                          p.t_lo * p.z_lo + affine.t_lo * affine.z_lo - target,
                          p.t_hi * p.z_hi + affine.t_hi * affine.z_hi - target)  # fmt: skip
        p = p.moved(_STEP_TO_BOUNDARY * p.largest_step(step), step)
        if not (np.isfinite(p.x).all() and np.isfinite(p.z).all()):
            return None
    return None


@registers_warm_up
def _warm_up() -> None:
    spd = np.eye(2)
    cholesky(spd)
    cholesky_solve(spd, np.ones(2))
    one, none = np.ones(2), np.zeros(0)
    _largest_step(one, -one, one, one, none, none, none, none, one, one, one, -one)
    _gap(one, one, none, none, one, one, 0.5, one, one, none, none, one, one)
