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

Each robot's QP has two variables, so all N of them are solved at once, exactly, by enumeration:
the optimum of  min |y - r|^2  s.t.  g_k . y + c_k >= 0  in the plane is the reference itself,
its projection onto one constraint line, or the crossing of two lines; the feasible candidate
closest to r is the optimum. QP2's weight H is made the identity by scaling y = sqrt(H) u, and
its box becomes four more half-planes. Rows are added by constraint generation (start from the
rows the reference violates, add those the solution violates) so the candidate sets stay small.
A robot whose QP1 is infeasible takes its least-violating candidate. The robots whose QP2 share is
infeasible re-solve in a second round against their neighbours' first-round inputs
(``CascadedCBFShield._second_round``), all together through the ladder of ``shields.qp``.
"""

from __future__ import annotations

import itertools

import numpy as np

from . import kernels

_TOL = 1e-9  # row violation accepted in the enumeration


def solve_planar_qps(reference, G, c, mask, rounds: int = 8, least_violating: bool = True):
    """Solve N independent QPs  min |y - r|^2  s.t.  G_k . y + c_k >= 0 (k where mask), y in R^2.

    reference (N, 2), G (N, K, 2), c (N, K), mask (N, K) bool (padding rows False).
    Returns y (N, 2) and feasible (N,) bool; an infeasible robot gets its least-violating candidate,
    or, with ``least_violating=False`` (a caller that re-solves those robots), its reference.
    """
    if kernels.ENABLED:  # exact incremental kernel; the enumeration only for infeasible robots
        y, feasible = kernels.planar_qps(reference, G, c, mask, _TOL)
        stuck = np.flatnonzero(~feasible)
        if stuck.size and not least_violating:
            y[stuck] = reference[stuck]
        elif stuck.size:
            args = (reference[stuck], G[stuck], c[stuck], mask[stuck])
            y[stuck], feasible[stuck] = kernels.planar_enumerate(*args, _TOL)
        return y, feasible
    return _solve_by_enumeration(reference, G, c, mask, rounds)


def _solve_by_enumeration(reference, G, c, mask, rounds):
    """The numpy reference of ``solve_planar_qps``: constraint generation over ``_enumerate``."""
    n = reference.shape[0]
    value = np.einsum("nkd,nd->nk", G, reference) + c  # (N, K)
    active = mask & (value < 0)
    y = reference.copy()
    feasible = np.ones(n, dtype=bool)
    todo = np.flatnonzero(active.any(axis=1))
    for _ in range(rounds):
        if todo.size == 0:
            break
        y[todo], feasible[todo] = _enumerate_bucketed(reference[todo], G[todo], c[todo], active[todo])
        value = np.einsum("nkd,nd->nk", G[todo], y[todo]) + c[todo]
        missed = mask[todo] & (value < -_TOL) & ~active[todo]
        active[todo] |= missed
        todo = todo[missed.any(axis=1)]  # only robots whose row set grew are solved again
    else:
        if todo.size:  # did not settle: every row at once for those robots
            y[todo], feasible[todo] = _enumerate_bucketed(reference[todo], G[todo], c[todo], mask[todo])
    return y, feasible


def _enumerate_bucketed(reference, G, c, active):
    """``_enumerate`` on groups of robots with similar active-row counts (padding costs k^3)."""
    counts = active.sum(axis=1)
    y = np.empty_like(reference)
    feasible = np.empty(reference.shape[0], dtype=bool)
    edges = [0, 2, 4, 8, 16, 32, np.inf]
    for low, high in itertools.pairwise(edges):
        group = np.flatnonzero((counts > low) & (counts <= high)) if low else np.flatnonzero(counts <= high)
        if group.size:
            y[group], feasible[group] = _enumerate(reference[group], G[group], c[group], active[group])
    return y, feasible


def _enumerate(reference, G, c, active):
    """Exact planar QP over the ``active`` rows (the others are ignored)."""
    order = np.argsort(~active, axis=1, kind="stable")  # active rows first
    k = max(int(active.sum(axis=1).max()), 1)
    take = order[:, :k]
    g = np.take_along_axis(G, take[:, :, None], axis=1)  # (n, k, 2)
    b = np.take_along_axis(c, take, axis=1)  # (n, k)
    on = np.take_along_axis(active, take, axis=1)  # (n, k)
    norm2 = np.maximum(np.einsum("nkd,nkd->nk", g, g), 1e-300)
    ref_value = np.einsum("nkd,nd->nk", g, reference) + b
    projections = reference[:, None, :] - (ref_value / norm2)[:, :, None] * g  # (n, k, 2) onto each line
    p, q = np.triu_indices(k, 1)
    det = g[:, p, 0] * g[:, q, 1] - g[:, p, 1] * g[:, q, 0]  # (n, P)
    ok_det = np.abs(det) > 1e-12
    safe = np.where(ok_det, det, 1.0)
    vx = (-b[:, p] * g[:, q, 1] + b[:, q] * g[:, p, 1]) / safe  # Cramer: g_p . v = -b_p, g_q . v = -b_q
    vy = (-g[:, p, 0] * b[:, q] + g[:, q, 0] * b[:, p]) / safe
    vertices = np.stack((vx, vy), axis=2)
    candidates = np.concatenate((reference[:, None, :], projections, vertices), axis=1)  # (n, C, 2)
    valid = np.concatenate((np.ones((len(reference), 1), bool), on, on[:, p] & on[:, q] & ok_det), axis=1)
    values = np.einsum("nkd,ncd->nck", g, candidates) + b[:, None, :]  # (n, C, k)
    violation = np.where(on[:, None, :], np.maximum(-values, 0.0), 0.0).max(axis=2)  # (n, C)
    violation = np.where(valid, violation, np.inf)
    distance = np.einsum("ncd,ncd->nc", candidates - reference[:, None, :], candidates - reference[:, None, :])
    scale = np.where(on, np.abs(b), 0.0).max(axis=1, keepdims=True)  # per robot: no other robot loosens it
    feasible_candidate = violation <= _TOL * (1 + scale)
    score = np.where(feasible_candidate, distance, np.inf)
    best = np.argmin(score, axis=1)
    feasible = feasible_candidate[np.arange(len(best)), best]
    fallback = np.argmin(violation + 1e-12 * distance, axis=1)  # least violation, then closest
    best = np.where(feasible, best, fallback)
    return candidates[np.arange(len(best)), best], feasible


def capability_split(cons, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Robot i's fraction w (M,) of each row's c: half of a surplus, a deficit in proportion to reach."""

    def reach(coeff, k):  # max of coeff . u over the box of robot k, clipped at 0
        return np.maximum(np.maximum(coeff * lo[k], coeff * hi[k]).sum(axis=1), 0.0)

    jr = np.maximum(cons.j, 0)
    kappa_i, kappa_j = reach(cons.a, cons.i), reach(cons.b, jr)
    total = kappa_i + kappa_j
    by_reach = np.where(total > 0, kappa_i / np.where(total > 0, total, 1.0), 0.5)
    return np.where(cons.c < 0, by_reach, 0.5)


def shares(cons, n_robots: int, communication: np.ndarray | None = None, split: np.ndarray | None = None):
    """Split pair rows into per-robot rows: (G (N, K, 2), c (N, K), mask (N, K)).

    ``cons`` is a ``PairConstraints``; ``communication`` (M,) bool marks the rows both robots can
    see (robot pairs only; obstacle rows are always kept); ``split`` (M,) is robot i's fraction of c
    (default 1/2).
    """
    robot = cons.j >= 0
    keep = np.ones(cons.c.shape[0], dtype=bool) if communication is None else (communication | ~robot)
    if kernels.ENABLED:
        w = np.full(cons.c.shape[0], 0.5) if split is None else np.ascontiguousarray(split, dtype=float)
        return kernels.shares(cons.i, cons.j, cons.a, cons.b, cons.c, keep, w, n_robots)
    owner = np.concatenate((cons.i[keep], cons.j[keep & robot]))
    coeff = np.concatenate((cons.a[keep], cons.b[keep & robot]))
    w = np.full(cons.c.shape[0], 0.5) if split is None else split
    mine = np.where(robot, w, 1.0)  # obstacles: the whole row
    offset = np.concatenate(((mine * cons.c)[keep], ((1.0 - w) * cons.c)[keep & robot]))
    order = np.argsort(owner, kind="stable")
    owner, coeff, offset = owner[order], coeff[order], offset[order]
    counts = np.bincount(owner, minlength=n_robots)
    k = max(int(counts.max(initial=0)), 1)
    slot = np.arange(owner.shape[0]) - np.repeat(np.cumsum(counts) - counts, counts)
    G = np.zeros((n_robots, k, 2))
    c = np.zeros((n_robots, k))
    mask = np.zeros((n_robots, k), dtype=bool)
    G[owner, slot] = coeff
    c[owner, slot] = offset
    mask[owner, slot] = True
    return G, c, mask
