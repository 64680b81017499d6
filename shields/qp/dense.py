"""The dense rung of a small CBF-QP: every row in one daqp problem, built, certified and checked by kernels.

A QP with few rows (``qp.layer.DENSE_ROWS_BELOW``), or one whose active set is remembered and whose rows x
robots are few (``qp.memory.dense_when_warm``), is solved here: first the remembered active set is tested
as the optimum's (``certify``: the KKT conditions with those rows and bounds held with equality), and only
if that fails does daqp run, warm-started from it.
"""

from __future__ import annotations

import math

import numpy as np

from .._compile import jit, registers_warm_up
from ..barriers import pair_dense, pair_residual
from .backends import DAQP_INFINITY, FEASIBILITY_TOL, scaled_violation
from .memory import ActiveSetMemory, sense_flags

# corrections of a remembered active set that fails its KKT test before daqp is asked (``certify``);
# measured on the N = 20 control-loop windows, median call: 0 -> 98 us, 1 -> 69, 2 -> 65, 3 -> 66. Session 12,
# paired calls on the same states (5 against 2): the crossing from rest at N = 1000 0.93x (certified groups 13 ->
# 33 per call), N = 10,000 0.97x, the N = 100 crossing 0.97x, the N = 6 / 20 / 100 loop windows 1.00x
CERTIFY_REPAIRS = 5


@jit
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


@jit
def max_violation(i, j, a, b, c, x, lb, ub):
    """``backends.scaled_violation`` of the flat solution x (2N,) for the pair rows (i, j, a, b, c)."""
    return scaled_violation(pair_residual(i, j, a, b, c, x.reshape(-1, 2)), c, x, lb, ub)


@jit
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


@jit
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


@jit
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


def daqp_dense_solve(i, j, a, b, c, w, r, lo, hi, n: int, sense=None):
    """The exact rung through daqp for rows (i, j, a, b, c) over n robots: flat x and multipliers, or None.

    The problem is built and the answer checked by kernels; it solves what ``backends.solve_matrix(A, c, w, r,
    lo, hi, "daqp", None)`` solves, with the same acceptance test, and returns x clipped to the box. ``sense``
    (bounds, then rows) warm-starts daqp from a guess of the active set.
    """
    import daqp

    H, f, A, upper, lower = daqp_dense(i, j, a, b, c, w, r, lo, hi, n, DAQP_INFINITY)
    warm = sense is not None and bool(sense.any())
    for guess in (sense, None) if warm else (None,):  # a failed warm start is retried cold
        if guess is None:
            guess = np.zeros(upper.shape[0], dtype=np.intc)  # daqp writes it
        try:
            x, _, exitflag, info = daqp.solve(H, f, A, upper, lower, guess)
        except Exception:  # any backend failure is a rung of the ladder, never a crash
            continue
        if exitflag <= 0 or not isinstance(x, np.ndarray) or x.shape != f.shape:
            continue
        ok, x = accept(i, j, a, b, c, x, lo, hi, FEASIBILITY_TOL)
        if ok:
            return x, info.get("lam") if isinstance(info, dict) else None
    return None, None


def daqp_remembered(i, j, a, b, c, w, r, lo, hi, n: int, memory: ActiveSetMemory | None, keys):
    """``daqp_dense_solve`` over every row, warm-started from ``memory`` (when given), which then holds
    this solve's active set (or nothing, when the solve failed). Returns flat x or None.

    Before daqp, ``certify`` tests whether the remembered active set is still the optimum's
    (the KKT conditions of the QP with those rows and bounds held with equality), correcting it up
    to ``CERTIFY_REPAIRS`` times: consecutive control steps mostly keep it or change it by a row or
    a bound, and each test costs about 9 us where daqp's set-up of the dense problem costs some 30
    (N = 20, 190 rows). Only a set that passes is used; anything else goes to daqp.
    """
    if memory is None:
        return daqp_dense_solve(i, j, a, b, c, w, r, lo, hi, n)[0]
    recalled = memory.recall(keys, n)
    if recalled is not None:  # the remembered set is often still exact: test it first
        ok, x, flags, bounds = certify(
            i, j, a, b, c, w, r, lo, hi, recalled[0], recalled[1], FEASIBILITY_TOL, CERTIFY_REPAIRS
        )
        if ok:
            memory.store(keys, n, flags, bounds)
            return x
    sense = None if recalled is None else np.concatenate((recalled[1], recalled[0]))
    x, lam = daqp_dense_solve(i, j, a, b, c, w, r, lo, hi, n, sense)
    if x is not None and lam is not None and lam.shape[0] == 2 * n + c.shape[0]:
        memory.store(keys, n, sense_flags(lam[2 * n :]), sense_flags(lam[: 2 * n]))
    else:
        memory.clear()
    return x


@registers_warm_up
def _warm_up() -> None:
    i, j = np.array([0, 0], dtype=np.intp), np.array([1, -1], dtype=np.intp)
    a, b, c = np.ones((2, 2)), -np.ones((2, 2)), np.ones(2)
    u, lo, hi = np.ones(4), -np.ones(4), np.ones(4)
    daqp_dense(i, j, a, b, c, np.ones(4), u, lo, hi, 2, DAQP_INFINITY)
    max_violation(i, j, a, b, c, u, lo, hi)
    accept(i, j, a, b, c, u, lo, hi, FEASIBILITY_TOL)
    flags, box = np.ones(2, dtype=np.int32), np.zeros(4, dtype=np.int32)
    certify(i, j, a, b, c, np.ones(4), u, lo, hi, flags, box, FEASIBILITY_TOL, CERTIFY_REPAIRS)
