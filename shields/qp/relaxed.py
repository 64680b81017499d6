"""The relaxed rung of a large CBF-QP: rows softened by a quadratic penalty.

Three solvers of the same QP: constraint generation over the slack QP through the sparse backend
(``relaxed_generation``), an interior-point method on the robots' inputs (``interior.relaxed_interior``) and finite
Newton steps over the inputs (``relaxed_newton``). ``relaxed_large`` orders them by what the QP looks like; the
layer hands it the ``tempered`` rows (``qp.layer``).
"""

from __future__ import annotations

import numpy as np

from .._compile import jit, registers_warm_up
from ..barriers import PairConstraints, pair_normal, pair_residual, pair_transpose
from .backends import (
    DAQP_ACTIVE_LOWER,
    DAQP_ACTIVE_UPPER,
    DAQP_INFINITY,
    FEASIBILITY_TOL,
    LARGE_SOLVER,
    backend_solve,
    piqp_pairs,
    solve_matrix,
)
from .generation import MAX_ROUNDS, components
from .interior import cholesky, cholesky_solve, relaxed_interior

# rows the clipped reference violates, per variable, from which the relaxed rung starts with the interior-point
# solver rather than generation over the slack QP. Unsafe 200-robot crowds (400 variables), interior point against
# generation: QP1s with 2,595-5,666 violated rows 180-217 against 447-985 ms; QP2s with 1,038-1,052, 118-182
# against 87-115 ms; with 349, 82 against 37 ms
INTERIOR_FROM_VIOLATED = 3.0

# finite Newton steps of the relaxed rung before it gives up, as its last resort: 5-15 suffice on most relaxed QPs,
# the 200 robots of an unsafe 0.4 m grid (its QP2) took 73-129; each step is a box QP, so the cap bounds the cost of
# a failure (the interior-point solver and generation come first)
NEWTON_ITERATIONS = 150
# steps of finite Newton when it goes first (``relaxed_large``): a coincident crowd's relaxed QP takes one. Those
# steps take no backend (``fallback=False``): on a 200-robot crowd half on one point (its QP2) they failed in 54 ms,
# two box QPs handed to piqp, before generation took it; without the backend they fail in 5 ms (session 12)
NEWTON_FIRST_STEPS = 2
NEWTON_STEP_TOL = 1e-9  # a Newton step shorter than this (relative to 1 + |u|) ends the relaxed rung: converged
NEWTON_DENSE_ROBOTS = 256  # robots in violated rows up to which a Newton step is one dense box QP, else per cluster
# variables from which a Newton step's dense box QP goes to piqp (its dense interface) rather than daqp: the
# coincident crowd's H (every pair row violated) at 240 variables took daqp 22-79 ms, piqp 16 ms; at 400,
# 326 against 45 ms; at 120, 0.9-4.8 against 1.1 ms
BOX_DENSE_LARGE_FROM = 200
# active-set iterations of a Newton step's box QP before it goes to daqp or piqp (``_box_qp``): the coincident
# crowd's took 5; on the 0.4 m grid's pieces the method cycles, and each iteration costs a Cholesky
BOX_ACTIVE_SET_ITERATIONS = 12


@jit
def _line_minimum(x, d, w, r, g, delta, penalty):
    """argmin over t in [0, 1] of f(x + t d), f(x) = 1/2 (x - r)^T W (x - r) + rho/2 sum min(0, g_m)^2 along the
    line (g = A x + c, delta = A d). f' is piecewise linear and nondecreasing: Newton steps on it, each exact on
    the piece it starts from, kept inside a shrinking bracket (bisection when a step leaves it)."""
    base, curve = 0.0, 0.0
    for k in range(x.shape[0]):
        base += d[k] * w[k] * (x[k] - r[k])
        curve += d[k] * w[k] * d[k]
    lo, hi, t = 0.0, 1.0, 1.0
    for _ in range(60):
        gd, dd = 0.0, 0.0
        for m in range(g.shape[0]):
            if g[m] + t * delta[m] < 0.0:  # rows violated at t
                gd += g[m] * delta[m]
                dd += delta[m] * delta[m]
        slope = base + t * curve + penalty * (gd + t * dd)
        if t == 1.0 and slope <= 0.0:
            return 1.0
        if slope < 0.0:
            lo = t
        else:
            hi = t
        second = curve + penalty * dd
        root = t - slope / second if second > 0 else 0.5 * (lo + hi)
        if abs(root - t) <= 1e-15 * (1.0 + t) or hi - lo <= 1e-15:
            return min(max(root, lo), hi)
        t = root if lo < root < hi else 0.5 * (lo + hi)
    return lo


@jit
def _box_active_set(lower, f, lo, hi, start, iterations):
    """min 1/2 x^T H x + f^T x  s.t.  lo <= x <= hi, H positive definite given by its ``lower`` triangle, by the
    primal-dual active-set method (Hintermueller, Ito and Kunisch 2002): with the bounds held fixed, solve for
    the free inputs (a Cholesky of their block), then take as active the bounds x - mu crosses, mu = H x + f
    (the bounds' multiplier). When the sets repeat, x is the exact optimum. ``start``: the bounds it starts
    holding. Returns (x, converged)."""
    n = f.shape[0]
    state = np.zeros(n, dtype=np.int8)  # -1 at lo, +1 at hi, 0 free
    for k in range(n):
        if start[k] <= lo[k]:
            state[k] = -1
        elif start[k] >= hi[k]:
            state[k] = 1
    x = np.empty(n)
    mu = np.empty(n)
    for _ in range(iterations):
        free = np.flatnonzero(state == 0)
        for k in range(n):
            if state[k] < 0:
                x[k] = lo[k]
            elif state[k] > 0:
                x[k] = hi[k]
            else:
                x[k] = 0.0
        # the free block's system H_FF x_F = -(f_F + H_FA x_A)
        rhs = np.empty(free.shape[0])
        block = np.empty((free.shape[0], free.shape[0]))
        for u in range(free.shape[0]):
            p = free[u]
            v = -f[p]
            for q in range(n):
                if state[q] != 0:
                    v -= (lower[p, q] if p >= q else lower[q, p]) * x[q]
            rhs[u] = v
            for t in range(u + 1):
                block[u, t] = lower[p, free[t]]
        if free.shape[0]:
            if not cholesky(block):
                return x, False
            y = cholesky_solve(block, rhs)
            for u in range(free.shape[0]):
                x[free[u]] = y[u]
        changed = False
        for p in range(n):
            v = f[p]
            for q in range(n):
                v += (lower[p, q] if p >= q else lower[q, p]) * x[q]
            mu[p] = v
        for p in range(n):
            y = x[p] - mu[p] if state[p] != 0 else x[p]
            new = -1 if y < lo[p] else (1 if y > hi[p] else 0)
            if new != state[p]:
                state[p] = new
                changed = True
        if not changed:
            return x, True
    return x, False


def _box_qp(H, f, lo, hi, start) -> np.ndarray | None:
    """min 1/2 x^T H x + f^T x  s.t.  lo <= x <= hi (H dense positive definite), by daqp, its working set seeded
    with the bounds ``start`` holds (the last Newton step's), or from ``BOX_DENSE_LARGE_FROM`` variables by the
    large-QP backend on the dense H; None on failure."""
    import daqp

    n = f.shape[0]
    if n >= BOX_DENSE_LARGE_FROM and LARGE_SOLVER == "piqp":
        x = backend_solve(H, f, None, None, lo, hi, LARGE_SOLVER)
        return x if x is not None and np.isfinite(x).all() else None
    upper, lower = np.minimum(hi, DAQP_INFINITY), np.maximum(lo, -DAQP_INFINITY)
    sense = np.where(start <= lo, DAQP_ACTIVE_LOWER, np.where(start >= hi, DAQP_ACTIVE_UPPER, 0)).astype(np.intc)
    try:
        x, _, exitflag, _ = daqp.solve(H, f, np.zeros((0, n)), upper, lower, sense)
    except Exception:  # any backend failure is a rung of the ladder, never a crash
        return None
    return x if exitflag > 0 and isinstance(x, np.ndarray) and np.isfinite(x).all() else None


def relaxed_newton(
    cons: PairConstraints,
    weights,
    reference,
    lb,
    ub,
    penalty: float,
    iterations: int = NEWTON_ITERATIONS,
    fallback: bool = True,
) -> np.ndarray | None:
    """The relaxed rung, min 1/2 sum_k (u_k - r_k)^T W_k (u_k - r_k) + rho/2 |s|^2 s.t. rows + s >= 0, lb <= u <= ub,
    by the finite Newton method on its slack-free form (the optimal slack is s_m = max(0, -row_m(u))):
    f(u) = 1/2 (u - r)^T W (u - r) + rho/2 sum_m min(0, row_m(u))^2, strongly convex and piecewise quadratic.

    Each step fixes the set V of rows violated at u, minimises f's quadratic on that piece over the box
    (H = W + rho A_V^T A_V over the robots in V's rows: one box QP, or one per cluster of robots linked by V's
    rows, by the active-set method ``_box_active_set``, else daqp or piqp), and line-searches f exactly from u
    towards it. It stops when a full step keeps V: the piece's
    box-constrained minimiser is then f's. Variables are the N robots' inputs only, never one slack per row
    (the generic backends failed on 19,315 rows + 19,715 variables: the coincident 200-robot crowd).
    Returns u (N, 2), or None when it does not converge within ``iterations`` steps or a box QP fails. Without
    ``fallback`` a box QP the active-set method does not solve fails the call instead of going to daqp or piqp:
    the few steps tried first (``relaxed_large``) then cost a few Cholesky factorizations when they do not fit.
    """
    n = reference.shape[0]
    w, r, lo, hi = weights.ravel(), reference.ravel(), lb.ravel(), ub.ravel()
    x = np.minimum(np.maximum(r, lo), hi)
    zero = np.zeros(cons.c.shape[0])
    g = cons.residual(x.reshape(n, 2))
    violated = g < 0.0
    for _ in range(iterations):
        rows = np.flatnonzero(violated)
        target = np.minimum(np.maximum(r, lo), hi)  # a robot in no violated row: its own optimum
        if rows.shape[0]:
            i, j = cons.i[rows], cons.j[rows]
            label = components(i, j, n)
            robots = np.unique(np.concatenate((i, j[j >= 0])))
            groups = [robots] if robots.shape[0] <= NEWTON_DENSE_ROBOTS else [
                robots[label[robots] == k] for k in np.unique(label[robots])
            ]  # fmt: skip
            row_label = label[i]
            for group in groups:
                # a group is whole clusters of V's rows (or all of V's robots): its rows are those of its robots
                mine = rows if len(groups) == 1 else rows[row_label == label[group[0]]]
                y = _newton_target(cons.take(mine), group, n, w, r, lo, hi, x, penalty, fallback)
                if y is None:
                    return None
                target[(2 * group[:, None] + np.arange(2)).ravel()] = y
        d = target - x
        if np.abs(d).max(initial=0.0) <= NEWTON_STEP_TOL * (1.0 + np.abs(x).max(initial=0.0)):
            return x.reshape(n, 2)  # the piece's minimiser is where we stand (to rounding): f's minimiser
        delta = pair_residual(cons.i, cons.j, cons.a, cons.b, zero, d.reshape(n, 2))
        t = _line_minimum(x, d, w, r, g, delta, penalty)
        x = np.minimum(np.maximum(x + t * d, lo), hi)
        g = cons.residual(x.reshape(n, 2))
        now = g < 0.0
        if t == 1.0 and np.array_equal(now, violated):
            return x.reshape(n, 2)
        violated = now
    return None


def _newton_target(rows: PairConstraints, group, n, w, r, lo, hi, x, penalty, fallback=True):
    """The minimiser over the box of f's quadratic piece on the violated ``rows`` for the robots of ``group``:
    H = W + rho A_V^T A_V, f = rho A_V^T c_V - W r (flat, 2 per robot), or None when the box QP fails (without
    ``fallback``: when the active-set method does not converge)."""
    position = np.full(n, -1)
    position[group] = np.arange(group.shape[0])
    i, j = position[rows.i], np.where(rows.j >= 0, position[np.maximum(rows.j, 0)], -1)
    cols = (2 * group[:, None] + np.arange(2)).ravel()
    lower = pair_normal(i, j, rows.a, rows.b, np.full(rows.c.shape[0], penalty), w[cols])
    f = penalty * pair_transpose(i, j, rows.a, rows.b, rows.c, group.shape[0]).ravel() - w[cols] * r[cols]
    y, converged = _box_active_set(lower, f, lo[cols], hi[cols], x[cols], BOX_ACTIVE_SET_ITERATIONS)
    if converged and np.isfinite(y).all():
        return np.minimum(np.maximum(y, lo[cols]), hi[cols])
    if not fallback:
        return None
    H = lower + np.tril(lower, -1).T  # the backends read the whole matrix
    return _box_qp(H, f, lo[cols], hi[cols], x[cols])


def relaxed_generation(cons: PairConstraints, weights, reference, lb, ub, penalty: float) -> np.ndarray | None:
    """The relaxed rung's QP (``relaxed_newton``'s) by constraint generation over its slack form: solve
    min 1/2 sum_k (u_k - r_k)^T W_k (u_k - r_k) + rho/2 |s_S|^2 s.t. rows S + s_S >= 0, lb <= u <= ub with the
    sparse backend, starting from S = the rows the clipped reference violates, and add the rows its answer
    violates until none is. The answer is then the full relaxed QP's optimum: the omitted rows hold there, so
    their penalty is zero, and the restricted objective never exceeds the full one.

    Measured on the unsafe 200-robot 0.4 m grid (issue 14): 4-6 rounds and the same optimum as Newton's 72-130
    steps, 5-20x sooner. Returns u (N, 2), or None when the backend fails or the rounds run out.
    """
    n, m = reference.shape[0], cons.c.shape[0]
    w, r, lo, hi = weights.ravel(), reference.ravel(), lb.ravel(), ub.ravel()
    tol = FEASIBILITY_TOL * (1.0 + np.abs(cons.c))
    x = np.minimum(np.maximum(r, lo), hi)
    chosen = cons.residual(x.reshape(n, 2)) < -tol
    A = None if LARGE_SOLVER == "piqp" else cons.sparse(np.arange(m), np.arange(n), n).tocsr()  # (M, 2N)
    for _ in range(MAX_ROUNDS):
        rows = np.flatnonzero(chosen)
        if A is None:  # piqp takes the pair rows natively
            x = piqp_pairs(cons.i[rows], cons.j[rows], cons.a[rows], cons.b[rows], cons.c[rows], w, r, lo, hi, penalty)
            x = None if x is None else np.clip(x, lo, hi)
        else:
            x = solve_matrix(A[rows].tocsc(), cons.c[rows], w, r, lo, hi, LARGE_SOLVER, penalty)
        if x is None:
            return None
        fresh = (cons.residual(x.reshape(n, 2)) < -tol) & ~chosen
        if not fresh.any():
            return x.reshape(n, 2)
        chosen |= fresh
    return None


def certifies_infeasible(cons: PairConstraints, u: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> bool:
    """Whether the slacks of inputs u (N, 2), y_m = max(0, -row_m(u)), prove that no input in the box lb <= u <= ub
    (N, 2, finite) meets every row within the acceptance test's tolerance (Farkas' lemma over a box).

    For every u' in the box, sum_m y_m row_m(u') = y . c + g . u' <= y . c + sum_k max(g_k lb_k, g_k ub_k) with
    g = A^T y. When that bound is below -FEASIBILITY_TOL y . (1 + |c|), some row is below -FEASIBILITY_TOL (1 +
    |c_m|) at every u' in the box: the exact rung (which accepts no more violation than that) cannot succeed. A QP
    with a solution within that tolerance never passes, whatever u. The relaxed rung's answer gives such a y on
    the unsafe 200-robot crowds (the bound -0.02 to -0.05 times y . (1 + |c|) on the 0.4 m grid's QPs)."""
    if not (np.isfinite(lb).all() and np.isfinite(ub).all()):
        return False
    y = np.maximum(0.0, -cons.residual(u))
    if not y.any():
        return False
    g = pair_transpose(cons.i, cons.j, cons.a, cons.b, y, u.shape[0])
    bound = float(y @ cons.c) + float(np.maximum(g * lb, g * ub).sum())
    return bound < -FEASIBILITY_TOL * float(y @ (1.0 + np.abs(cons.c)))


def relaxed_large(cons: PairConstraints, weights, reference, lb, ub, penalty: float, violated: int, newton_first: bool):
    """The relaxed rung of a large QP: its optimum u (N, 2) by the first of its solvers that succeeds, or None.

    The order, by measurement (issue 14's unsafe crowds): with ``newton_first`` (a coincident crowd, whose rows fail
    on the whole box) a few steps of finite Newton (one suffices there); then, when the clipped reference violates
    ``violated`` >= ``INTERIOR_FROM_VIOLATED`` rows per variable, the interior-point solver (every row at once) before
    generation over the slack QP, otherwise generation first, whose slack QPs stay small. Finite Newton with its full
    step budget is the last resort.
    """
    many = violated >= INTERIOR_FROM_VIOLATED * 2 * reference.shape[0]
    order = [relaxed_interior, relaxed_generation] if many else [relaxed_generation, relaxed_interior]
    if newton_first:
        order.insert(0, lambda *args: relaxed_newton(*args, iterations=NEWTON_FIRST_STEPS, fallback=False))
    for solver in (*order, relaxed_newton):
        u = solver(cons, weights, reference, lb, ub, penalty)
        if u is not None:
            return u
    return None


@registers_warm_up
def _warm_up() -> None:
    one = np.ones(2)
    _line_minimum(one, -one, one, one, one, -one, 1.0)
    _box_active_set(np.eye(2), one, -one, one, one, BOX_ACTIVE_SET_ITERATIONS)
