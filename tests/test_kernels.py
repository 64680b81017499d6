"""The compiled kernels against their numpy references (tests/oracles.py), and the shield against a reference QP."""

import dataclasses

import numpy as np
import pytest

from shields import CascadedCBFShield, ShieldConfig
from shields.barriers import (
    PairConstraints,
    _all_pairs,
    cartesian,
    headway_rows,
    headway_rows_of_states,
    unicycle_constraints,
)
from shields.linearization import feedback_linearize
from shields.mass_point import mass_point_problem, to_heading_frame, to_world_frame
from shields.qp import redundant, row_keys
from shields.qp.backends import violation
from shields.qp.dense import max_violation
from shields.qp.generation import components
from shields.qp.memory import ActiveSetMemory, sense_flags
from shields.unicycle import input_bounds
from tests import oracles


def scene(rng, n, m):
    """Random states (N, 4) with some robots in the singular band, at rest, reversing or too fast."""
    states = np.column_stack(
        [
            rng.uniform(-3, 3, (n, 2)),
            rng.choice([0.0, 0.01, -0.03, 0.4, -0.7, 1.0, 1.2], n) * rng.uniform(0.5, 1.0, n),
            rng.uniform(-4, 4, n),
        ]
    )
    states[1, :2] = states[0, :2]  # coincident centres: the fixed fallback normal
    obstacles = np.column_stack([rng.uniform(-3, 3, (m, 2)), rng.uniform(0, 0.5, m)])
    return states, obstacles


def close(a, b):
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_every_kernel_matches_its_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    n, m = 9, 3
    states, obstacles = scene(rng, n, m)
    config = ShieldConfig()
    i, j = _all_pairs(n)
    positions, velocities = states[:, :2], oracles.cartesian_velocities(states)
    for obs in (None, obstacles):
        want = oracles.headway_rows(positions, velocities, i, j, obs, 0.3, 0.8)
        for got in (
            headway_rows_of_states(states, i, j, obs, 0.3, 0.8),
            headway_rows(*cartesian(states), i, j, obs, 0.3, 0.8),
        ):
            np.testing.assert_array_equal(got.i, want.i)
            np.testing.assert_array_equal(got.j, want.j)
            for field in ("h", "drift", "normal", "distance"):
                close(getattr(got, field), getattr(want, field))
    rows = want
    alpha_h = config.alpha_fn(rows.h)
    cons = unicycle_constraints(rows, states, alpha_h)
    a, b = oracles.unicycle_coefficients(rows, states)
    close(cons.a, a)
    close(cons.b[rows.j >= 0], b[rows.j >= 0])
    u = rng.normal(size=(n, 2)) * 3
    u[2] = 0.0  # a zero command in the singular band
    np.testing.assert_array_equal(cons.dense(n_robots=n), oracles.dense(cons, n))
    close(cons.residual(u), oracles.residual(cons, u))
    close(feedback_linearize(states, u, config), oracles.feedback_linearize(states, u, config))
    lo, hi = input_bounds(states, config)
    want_lo, want_hi = oracles.input_bounds(states, config)
    np.testing.assert_array_equal(lo, want_lo)
    np.testing.assert_array_equal(hi, want_hi)
    reachable = dataclasses.replace(config, qp1_bounds="reachable")
    qp1 = mass_point_problem(rows, u, reachable, states, alpha_h)
    half = oracles.reachable_half_widths(states, config)
    close(qp1.reference, oracles.to_heading_frame(states, u))
    close(qp1.hi, half)
    close(qp1.lo, -half)
    a, b = oracles.unicycle_coefficients(rows, states, unit_speed=True)
    close(qp1.cons.a, a)
    close(qp1.cons.b[rows.j >= 0], b[rows.j >= 0])
    close(qp1.world(qp1.reference), oracles.to_world_frame(states, qp1.reference))
    close(to_world_frame(states, to_heading_frame(states, u)), u)  # the heading frame's inverse


def test_violation_is_the_largest_row_or_bound_violation_each_against_its_own_size():
    cons = PairConstraints(
        np.array([0, 1]), np.array([1, -1]), np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([[-1.0, 0.0], [0, 0]]),
        np.array([0.5, -2.0]),
    )  # fmt: skip
    x = np.array([0.0, 0.0, 1.0, 1.5])  # row 0: 0.5 - 1 = -0.5; row 1: -2 + 1.5 = -0.5; x_3 above ub by 0.7
    lb, ub = np.full(4, -1.0), np.array([1.0, 1.0, 1.0, 0.8])
    A = cons.dense(n_robots=2)
    # scaled: row 0 by 1 + 0.5, row 1 by 1 + 2, the bound by 1 + 0.8
    for x3, want in ((1.5, 0.7 / 1.8), (1.1, 0.5 / 1.5)):  # then row 0 is the worst (row 1: 0.9 / 3, bound 0.3 / 1.8)
        x[3] = x3
        assert max_violation(cons.i, cons.j, cons.a, cons.b, cons.c, x, lb, ub) == pytest.approx(want)
        assert violation(x, A, cons.c, lb, ub) == pytest.approx(want)
        assert oracles.violation(x, A, cons.c, lb, ub) == pytest.approx(want)
    assert max_violation(cons.i, cons.j, cons.a, cons.b, cons.c, np.array([1.0, 0, 0, 2.0]), lb - 9, ub + 9) == 0


def _reference_qp(weights, reference, cons, lo, hi):
    """The QP min 1/2 sum w (u - r)^2 s.t. the rows and the box, every row at once, by quadprog (Goldfarb-Idnani)."""
    import quadprog

    n = reference.shape[0]
    w = weights.ravel()
    C, b = oracles.dense(cons, n), -cons.c  # rows: A x >= -c
    finite = np.isfinite(lo.ravel())
    eye = np.eye(2 * n)
    C = np.vstack((C, eye[finite], -eye[finite]))
    b = np.concatenate((b, lo.ravel()[finite], -hi.ravel()[finite]))
    return quadprog.solve_qp(np.diag(w), w * reference.ravel(), C.T, b)[0].reshape(n, 2)


@pytest.mark.parametrize("qp1_bounds", ["none", "reachable"])
def test_shield_layers_match_a_reference_qp_on_numpy_rows(qp1_bounds):
    """Whole filter calls on random scenes, small (one dense QP) and large (constraint generation): QP1's and
    QP2's answers equal quadprog's on the rows the numpy references build, where the shield says optimal."""
    config = ShieldConfig(qp1_bounds=qp1_bounds)
    shield = CascadedCBFShield(config)
    checked = 0
    for seed in range(9):
        rng = np.random.default_rng(100 + seed)
        n = (4, 7, 30)[seed % 3]
        states, obstacles = scene(rng, n, 2)
        states[1, :2] += 0.5  # no coincident pair: quadprog needs a well-posed problem
        states[:, :2] *= np.sqrt(n) / 3  # about one robot per m^2 at every size
        u_nominal = rng.normal(size=(n, 2)) * 2
        for _ in range(2):  # the second call starts from the remembered active sets
            u, info = shield.filter(states, u_nominal, obstacles)
            if info["qp1_status"] != "optimal" or info["qp2_status"] != "optimal":
                continue
            i, j = _all_pairs(n)
            rows = oracles.headway_rows(states[:, :2], oracles.cartesian_velocities(states), i, j, obstacles, 0.3, 0.8)
            np.testing.assert_allclose(rows.h, info["barrier_values"], atol=1e-12)
            from shields.sampled import class_k_term

            alpha_h = class_k_term(rows, states, config)
            problem = mass_point_problem(rows, u_nominal, config, states, alpha_h)
            want_qp1 = problem.world(
                _reference_qp(np.ones((n, 2)), problem.reference, problem.cons, problem.lo, problem.hi)
            )
            np.testing.assert_allclose(info["u_qp1"], want_qp1, atol=1e-5)
            lo, hi = oracles.input_bounds(states, config)
            u_fl = oracles.feedback_linearize(states, info["u_qp1"], config)
            np.testing.assert_allclose(info["u_fl"], u_fl, atol=1e-9)
            a, b = oracles.unicycle_coefficients(rows, states)
            cons2 = PairConstraints(rows.i, rows.j, a, b, rows.drift + alpha_h)
            want = _reference_qp(np.tile(config.H, (n, 1)), info["u_fl"], cons2, lo, hi)
            np.testing.assert_allclose(u, want, atol=1e-5)
            checked += 1
    assert checked >= 10


def test_dynamics_kernel_matches_the_numpy_step():
    from safe_swarm_env import dynamics

    rng = np.random.default_rng(7)
    states, _ = scene(rng, 200, 0)
    inputs = np.column_stack([rng.uniform(-1, 1, 200), rng.choice([0.0, 1e-9, 3.0, 24.9, 25.1, -40.0], 200)])
    for w in (None, rng.uniform(-0.05, 0.05, (200, 4))):
        compiled = dynamics.step(states, inputs, 0.02, w)
        np.testing.assert_allclose(compiled, oracles.unicycle_step(states, inputs, 0.02, w), rtol=0, atol=1e-14)


def test_planar_kernels_match_the_enumeration():
    """The incremental planar solver and the compiled enumeration against the numpy enumeration."""
    from shields.decentralized import solve_planar_qps

    rng = np.random.default_rng(11)
    n, k = 300, 12
    ref = rng.normal(size=(n, 2))
    G = rng.normal(size=(n, k, 2))
    c = rng.normal(size=(n, k)) + 0.7
    mask = rng.random((n, k)) < 0.8
    G[0, 0] = 0.0  # a degenerate row: 0 . y + c >= 0
    y_k, ok_k = solve_planar_qps(ref, G, c, mask)
    y_n, ok_n = oracles.solve_planar_qps(ref, G, c, mask)
    np.testing.assert_array_equal(ok_k, ok_n)
    assert 20 < (~ok_n).sum() < n - 20
    np.testing.assert_allclose(y_k[ok_n], y_n[ok_n], atol=1e-8)

    def worst(y):  # largest row violation per robot
        return np.where(mask, np.maximum(-(np.einsum("nkd,nd->nk", G, y) + c), 0.0), 0.0).max(axis=1)

    # infeasible robots: the least-violating candidate, over every row (the numpy path looks at generated rows)
    assert np.all(worst(y_k)[~ok_n] <= worst(y_n)[~ok_n] + 1e-9)
    y_skip, ok_skip = solve_planar_qps(ref, G, c, mask, least_violating=False)
    np.testing.assert_array_equal(ok_skip, ok_n)
    np.testing.assert_array_equal(y_skip[~ok_n], ref[~ok_n])


def test_the_least_violating_candidate_is_the_exhaustive_enumerations():
    """The compiled enumeration scores each candidate only until it is out of the running, rows reordered as it goes;
    its choice must be the numpy enumeration's, which scores every candidate on every row (many rows, jam-like:
    most robots infeasible, so the early exits and the reordering are exercised)."""
    from shields.decentralized import _TOL, planar_enumerate

    rng = np.random.default_rng(5)
    n, k = 80, 60
    ref = rng.normal(size=(n, 2)) * 3.0
    G = rng.normal(size=(n, k, 2))
    c = rng.normal(size=(n, k)) - 0.5
    mask = rng.random((n, k)) < 0.9
    G[1, 3], c[1, 3] = G[1, 2], c[1, 2]  # a duplicate row: parallel lines, no crossing
    y_k, ok_k = planar_enumerate(ref, G, c, mask, _TOL)
    y_n, ok_n = oracles._enumerate(ref, G, c, mask)
    assert (~ok_n).sum() > n // 2
    np.testing.assert_array_equal(ok_k, ok_n)
    np.testing.assert_allclose(y_k, y_n, rtol=0, atol=1e-9)


def _random_pair_rows(rng, m, n):
    """m random rows over n robots, a fifth of them obstacle rows (j = -1)."""
    i = rng.integers(0, n, m)
    j = np.where(rng.random(m) < 0.2, -1, (i + rng.integers(1, n, m)) % n)
    return PairConstraints(i, j, rng.normal(size=(m, 2)), rng.normal(size=(m, 2)), rng.normal(size=m))


def test_shares_kernel_matches_numpy():
    from shields.decentralized import shares

    rng = np.random.default_rng(5)
    m, n = 400, 40
    cons = _random_pair_rows(rng, m, n)
    seen = rng.random(m) < 0.7
    for split in (None, rng.random(m)):
        G, c, mask, size = shares(cons, n, seen, split)
        for a, b in zip((G, c, mask), oracles.shares(cons, n, seen, split), strict=True):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(size, np.where(mask, np.abs(c), 0.0).max(axis=1))
    # QP2's form: coefficients divided by sqrt(H), a robot's rows that hold over its box left out, the box's four
    # rows last (in y = sqrt(H) u), the tolerance's size over every row it was given
    scale = np.sqrt([1.0, 0.07])
    lo = -rng.uniform(0.1, 1.0, (n, 2))
    hi = rng.uniform(0.1, 1.0, (n, 2))
    G, c, mask, size = shares(cons, n, seen, split, scale, (lo, hi))
    G_ref, c_ref, mask_ref = oracles.shares(cons, n, seen, split)
    least = c_ref + np.einsum("nkd,nd->nk", np.minimum(G_ref * lo[:, None], G_ref * hi[:, None]), np.ones((n, 2)))
    binds = mask_ref & (least < 0.0)
    assert 0 < binds.sum() < mask_ref.sum()  # both kinds occur
    box_G = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    box_c = np.column_stack((-scale[0] * lo[:, 0], scale[0] * hi[:, 0], -scale[1] * lo[:, 1], scale[1] * hi[:, 1]))
    for q in range(n):
        kept = binds[q].sum()
        np.testing.assert_array_equal(np.flatnonzero(mask[q]), np.arange(kept + 4))  # compacted, the box's rows last
        np.testing.assert_array_equal(G[q, :kept], G_ref[q, binds[q]] / scale)  # in the numpy order
        np.testing.assert_array_equal(c[q, :kept], c_ref[q, binds[q]])
        np.testing.assert_array_equal(G[q, kept : kept + 4], box_G)
        np.testing.assert_array_equal(c[q, kept : kept + 4], box_c[q])
    every = np.maximum(np.where(mask_ref, np.abs(c_ref), 0.0).max(axis=1), np.abs(box_c).max(axis=1))
    np.testing.assert_array_equal(size, every)


def test_rows_left_out_over_the_box_leave_each_planar_qp_as_it_was():
    """QP2's planar QPs with the rows that hold over each robot's box left out (``shares(..., box)``) against the
    same QPs with every row and the box as four more rows: the same feasibility, the same optimum."""
    from shields.decentralized import shares, solve_planar_qps

    rng = np.random.default_rng(12)
    m, n = 1200, 150
    cons = _random_pair_rows(rng, m, n)
    cons = PairConstraints(cons.i, cons.j, cons.a, cons.b, cons.c + rng.uniform(0.0, 4.0, m))  # many hold on the box
    seen, split = rng.random(m) < 0.8, rng.random(m)
    lo, hi = -rng.uniform(0.2, 1.0, (n, 2)), rng.uniform(0.2, 1.0, (n, 2))
    scale = np.sqrt([1.0, 0.3])
    ref = rng.normal(size=(n, 2)) * 2.0
    G, c, mask, size = shares(cons, n, seen, split, scale, (lo, hi))
    G_all, c_all, mask_all = oracles.shares(cons, n, seen, split)
    box_G = np.broadcast_to([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], (n, 4, 2))
    box_c = np.column_stack((-scale[0] * lo[:, 0], scale[0] * hi[:, 0], -scale[1] * lo[:, 1], scale[1] * hi[:, 1]))
    G_all = np.concatenate((G_all / scale, box_G), axis=1)
    c_all = np.concatenate((c_all, box_c), axis=1)
    mask_all = np.concatenate((mask_all, np.ones((n, 4), dtype=bool)), axis=1)
    assert mask.sum() < 0.7 * mask_all.sum()
    y, ok = solve_planar_qps(ref, G, c, mask, False, size)
    y_all, ok_all = solve_planar_qps(ref, G_all, c_all, mask_all, False)
    np.testing.assert_array_equal(ok, ok_all)
    assert 10 < ok.sum() < n - 10
    np.testing.assert_allclose(y[ok], y_all[ok], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(y[~ok], ref[~ok])


def test_the_share_index_solves_each_planar_qp_as_the_padded_rows_do():
    """``ShareIndex.solve`` (each robot's rows gathered in turn, those its reference violates first) against
    ``solve_planar_qps`` on the same rows padded (``ShareIndex.padded``): the same feasibility, the same optimum to
    rounding, and for the infeasible robots the same least-violating candidate (QP1's form, no box) or the
    reference (QP2's, with the box)."""
    from shields.decentralized import share_index, solve_planar_qps

    rng = np.random.default_rng(21)
    m, n = 2400, 200
    cons = _random_pair_rows(rng, m, n)
    cons = PairConstraints(cons.i, cons.j, cons.a, cons.b, cons.c + rng.uniform(0.0, 3.0, m))
    seen, split = rng.random(m) < 0.8, rng.random(m)
    lo, hi = -rng.uniform(0.2, 1.0, (n, 2)), rng.uniform(0.2, 1.0, (n, 2))
    ref = rng.normal(size=(n, 2)) * 2.0
    for scale, box, least in ((None, None, True), (np.sqrt([1.0, 0.3]), (lo, hi), False)):
        index = share_index(cons, n, seen, split, scale, box)
        G, c, mask = index.padded()
        y, ok = index.solve(ref, least_violating=least)
        y_pad, ok_pad = solve_planar_qps(ref, G, c, mask, least, index.size)
        np.testing.assert_array_equal(ok, ok_pad)
        assert 10 < ok.sum() < n - 10  # both kinds of robot
        np.testing.assert_allclose(y[ok], y_pad[ok], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(y[~ok], y_pad[~ok])


def test_violated_rows_go_first_and_the_most_violated_leads():
    """``_violated_first`` permutes a robot's rows: those its reference violates first, the most violated at the
    front, the others after them in their order."""
    from shields.decentralized import _violated_first

    rng = np.random.default_rng(4)
    for _ in range(50):
        k = int(rng.integers(1, 30))
        G, c, r = rng.normal(size=(40, 2)), rng.normal(size=40), rng.normal(size=2)
        before_G, before_c = G[:k].copy(), c[:k].copy()
        value = before_G @ r + before_c
        _violated_first(G, c, k, r[0], r[1], np.empty((40, 2)), np.empty(40))
        order = [int(np.flatnonzero((before_G == G[p]).all(axis=1) & (before_c == c[p]))[0]) for p in range(k)]
        assert sorted(order) == list(range(k))  # a permutation
        bad = int((value < 0).sum())
        assert (value[order[:bad]] < 0).all() and (value[order[bad:]] >= 0).all()
        assert order[bad:] == sorted(order[bad:])
        if bad:
            assert value[order[0]] == value.min()


def test_round_three_robots_kernel_matches_numpy():
    """``_neighbourhood``: round 3's robots, the stuck ones and every robot in a pair row with one of them that both
    see (obstacle rows and unseen pairs bring no one)."""
    from shields.decentralized import _neighbourhood

    rng = np.random.default_rng(9)
    m, n = 800, 60
    cons = _random_pair_rows(rng, m, n)
    seen, stuck = rng.random(m) < 0.8, rng.random(n) < 0.15
    linked, jr = (cons.j >= 0) & seen, np.maximum(cons.j, 0)
    every = stuck.copy()
    every[jr[linked & stuck[cons.i]]] = True
    every[cons.i[linked & stuck[jr]]] = True
    np.testing.assert_array_equal(_neighbourhood(cons.i, cons.j, seen, stuck), every)
    assert stuck.sum() < every.sum() < n


def test_second_round_rows_kernel_matches_numpy():
    from shields.decentralized import _joint_rows

    rng = np.random.default_rng(8)
    m, n = 600, 40
    cons = _random_pair_rows(rng, m, n)
    assert (cons.j < 0).any() and (cons.j >= 0).any()  # obstacle rows and robot pairs
    u = rng.normal(0.0, 1.0, (n, 2))
    for share in (0.1, 0.5, 1.0):  # a few stuck robots, half of them, all (round 3 of a whole jam)
        stuck, seen = rng.random(n) < share, rng.random(m) < 0.7
        ours = _joint_rows(cons.i, cons.j, cons.a, cons.b, cons.c, seen, stuck, u)
        for a, b in zip(ours, oracles.joint_rows(cons, seen, stuck, u), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-15, atol=0)


def test_capability_split_kernel_matches_numpy():
    from shields.decentralized import capability_split

    rng = np.random.default_rng(6)
    n = 40
    cons = _random_pair_rows(rng, 500, n)
    lo = -rng.uniform(0.0, 2.0, (n, 2))
    hi = rng.uniform(0.0, 2.0, (n, 2))
    hi[:5] = lo[:5] = 0.0  # robots without reach: the row's deficit is split in half
    np.testing.assert_allclose(capability_split(cons, lo, hi), oracles.capability_split(cons, lo, hi), rtol=1e-13)


def test_warm_start_and_cluster_kernels_match_numpy():
    """Row keys, memory lookup and storage, daqp's sense flags, the box-redundancy mask and the
    connected components of the row graph, compiled against numpy (and scipy for the components)."""
    rng = np.random.default_rng(3)
    m, n = 500, 60
    pairs = rng.choice(n * (n - 1) // 2, 420, replace=False)  # distinct robot pairs, then 80 obstacle rows
    i = np.concatenate((_all_pairs(n)[0][pairs], rng.integers(0, n, 80)))
    j = np.concatenate((_all_pairs(n)[1][pairs], np.full(80, -1)))
    cons = PairConstraints(i, j, rng.normal(size=(m, 2)), rng.normal(size=(m, 2)), rng.normal(size=m) * 3)
    keys = row_keys(i, j, n)
    np.testing.assert_array_equal(keys, oracles.row_keys(i, j, n))
    obstacle = np.concatenate((np.full(420, -1), rng.integers(0, 30, 80)))
    named = row_keys(i, j, n, obstacle)
    np.testing.assert_array_equal(named, oracles.row_keys(i, j, n, obstacle))
    np.testing.assert_array_equal(named[:420], keys[:420])  # the robot pairs' keys do not change
    lam = np.where(rng.random(m) < 0.3, rng.normal(size=m), 0.0)
    flags = sense_flags(lam)
    np.testing.assert_array_equal(flags, oracles.sense_flags(lam))
    assert set(np.unique(flags)) == {0, 1, 3}
    memory = ActiveSetMemory()
    memory.store(keys, n, flags, np.zeros(2 * n, dtype=np.intc))
    active = np.flatnonzero(flags)
    order = np.argsort(keys[active])
    np.testing.assert_array_equal(memory.keys, keys[active][order])
    np.testing.assert_array_equal(memory.flags, flags[active][order])
    shuffled = rng.permutation(m)[: m // 2]  # another call's rows: a subset, in another order
    np.testing.assert_array_equal(memory.recall(keys[shuffled], n)[0], flags[shuffled])
    assert memory.recall(keys, n + 1) is None  # another swarm size: nothing to recall
    lo, hi = -rng.uniform(0.5, 2, (n, 2)), rng.uniform(0.5, 2, (n, 2))
    mask = redundant(cons, lo, hi)
    np.testing.assert_array_equal(mask, oracles.redundant(cons, lo, hi))
    assert 0 < mask.sum() < m
    sparse = np.flatnonzero(rng.random(m) < 0.02)  # few edges: many components
    labels = components(i[sparse], j[sparse], n)
    np.testing.assert_array_equal(labels, oracles.components(i[sparse], j[sparse], n))
    assert labels.max() > 5


def test_no_control_loop_call_compiles_after_the_first_shield():
    """Building the first shield loads every kernel with the layouts the shield passes, so no call of a control
    loop pays for numba (about 7 ms per kernel from the disk cache, seconds on a new machine): a fresh process
    runs crossings of a small and a large (k-d tree) swarm, cascaded and decentralized, and two unsafe crowds
    (the relaxed rung's solvers), without one compile."""
    import subprocess
    import sys

    script = """
import numba.core.dispatcher as dispatcher
import numpy as np
from shields import CascadedCBFShield, ShieldConfig
from safe_swarm_env import dynamics
shields = {mode: CascadedCBFShield(ShieldConfig(mode=mode)) for mode in ("cascaded", "decentralized", "fl_qp2")}
compiled = []
real = dispatcher.Dispatcher._compile_for_args
def spy(self, *args, **kwargs):
    compiled.append(self.py_func.__qualname__)
    return real(self, *args, **kwargs)
dispatcher.Dispatcher._compile_for_args = spy
rng = np.random.default_rng(0)
for n in (6, 150):
    side = int(np.ceil(np.sqrt(n)))
    cells = np.stack(np.meshgrid(np.arange(side), np.arange(side)), axis=-1).reshape(-1, 2)[:n] * 0.8
    for shield in shields.values():
        states = np.column_stack([cells - cells.mean(axis=0), np.zeros(n), rng.uniform(-np.pi, np.pi, n)])
        obstacles = np.array([[0.0, 0.0, 0.2]])
        for _ in range(20):
            u, _ = shield.filter(states, -states[:, :2] - 1.5 * states[:, 2:3], obstacles)
            states = dynamics.step(states, u, 0.02)
n = 100  # unsafe crowds: the relaxed rung's solvers (interior point, finite Newton, tempered rows)
crowds = [rng.uniform(-1.25, 1.25, (n, 2)), np.vstack([np.zeros((n // 2, 2)), rng.uniform(-2.0, 2.0, (n // 2, 2))])]
for positions in crowds:
    states = np.column_stack([positions, rng.uniform(-1.0, 1.0, n), rng.uniform(-np.pi, np.pi, n)])
    _, info = shields["cascaded"].filter(states, rng.uniform(-5.0, 5.0, (n, 2)) - states[:, :2])
    assert info["qp2_status"] == "relaxed", info["qp2_status"]
print("COMPILED", sorted(set(compiled)))
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True, timeout=300)
    assert "COMPILED []" in out.stdout, out.stdout + out.stderr


def test_unshielded_input_kernel_matches_numpy():
    """``unicycle.unshielded_input`` (what the intervention is measured against) is the FL (10), (18)-(19) of the
    command clipped to the input box, robot by robot: against the numpy references, slow and fast robots,
    commands beyond the box."""
    from shields.unicycle import unshielded_input

    rng = np.random.default_rng(8)
    config = ShieldConfig()
    n = 200
    speeds = np.where(rng.random(n) < 0.3, rng.uniform(-0.04, 0.04, n), rng.uniform(-1.0, 1.0, n))
    states = np.column_stack([rng.normal(size=(n, 2)), speeds, rng.uniform(-np.pi, np.pi, n)])
    accel = rng.normal(0.0, 5.0, (n, 2))
    lo, hi = oracles.input_bounds(states, config)
    expected = np.clip(oracles.feedback_linearize(states, accel, config), lo, hi)
    np.testing.assert_allclose(unshielded_input(states, accel, config), expected, rtol=1e-12, atol=1e-12)


def test_row_range_is_the_rows_extremes_over_the_box():
    """``qp.layer.row_range`` (the culling of rows that cannot bind, and the test that skips the exact rung when a
    row fails on the whole box) against the row evaluated at every corner of its robots' boxes: a linear row's
    extremes over a box sit at corners."""
    import itertools

    from shields.qp.layer import row_range

    rng = np.random.default_rng(9)
    n = 30
    cons = _random_pair_rows(rng, 300, n)
    lo = -rng.uniform(0.0, 2.0, (n, 2))
    hi = rng.uniform(0.0, 2.0, (n, 2))
    low, high = row_range(cons.i, cons.j, cons.a, cons.b, cons.c, lo, hi)
    corners = list(itertools.product((0, 1), repeat=2))
    for r in range(cons.c.shape[0]):
        p, q = cons.i[r], cons.j[r]
        values = []
        for cp in corners:
            up = np.where(cp, hi[p], lo[p])
            for cq in corners if q >= 0 else [(0, 0)]:
                uq = np.where(cq, hi[q], lo[q]) if q >= 0 else np.zeros(2)
                values.append(cons.c[r] + cons.a[r] @ up + (cons.b[r] @ uq if q >= 0 else 0.0))
        assert low[r] == pytest.approx(min(values), abs=1e-12) and high[r] == pytest.approx(max(values), abs=1e-12)


def test_cull_keeps_exactly_the_rows_that_may_bind_and_flags_a_row_failing_on_the_whole_box():
    """``qp.layer.cull`` (one compiled pass) against ``row_range`` and numpy masks: when fewer than
    ``CULL_COMPACT_BELOW`` of the rows may bind, the kept rows are exactly those whose lowest value over the box is
    below zero, in their order, with their ranges; from that share on, the rows themselves come back with every
    row's range; the flag is set exactly when some row's highest value is below the acceptance tolerance."""
    from shields.qp.backends import FEASIBILITY_TOL
    from shields.qp.layer import CULL_COMPACT_BELOW, cull, row_range

    rng = np.random.default_rng(11)
    n, regimes = 30, set()
    # most may bind; about half; fewer; some fail on the whole box; all; none
    for shift in (-1.0, 0.0, 3.0, -3.0, -100.0, 50.0):
        cons = _random_pair_rows(rng, 300, n)
        cons = cons._replace(c=cons.c + shift)
        lo, hi = -rng.uniform(0.0, 2.0, (n, 2)), rng.uniform(0.0, 2.0, (n, 2))
        low, high = row_range(cons.i, cons.j, cons.a, cons.b, cons.c, lo, hi)
        keep = low < 0.0
        rows, kept_low, kept_high, kept, hopeless = cull(cons, lo, hi)
        assert hopeless == bool(np.any(high < -FEASIBILITY_TOL * (1.0 + np.abs(cons.c))))
        if keep.mean() >= CULL_COMPACT_BELOW:
            assert kept is None and rows is cons
            np.testing.assert_array_equal(kept_low, low)
            np.testing.assert_array_equal(kept_high, high)
            regimes.add("unchanged")
            continue
        np.testing.assert_array_equal(kept, np.flatnonzero(keep))
        for got, full in zip(rows, cons, strict=True):
            np.testing.assert_array_equal(got, full[keep])
        np.testing.assert_array_equal(kept_low, low[keep])
        np.testing.assert_array_equal(kept_high, high[keep])
        regimes.add("compacted")
    assert regimes == {"unchanged", "compacted"}  # both paths are exercised


def test_blocked_cholesky_matches_numpy_at_every_remainder_and_reports_indefinite_matrices():
    """The compiled Cholesky works in blocks of four rows: sizes with each remainder mod 4, one block and several,
    against numpy's factor and solve; an indefinite matrix is reported (False) whether its first non-positive pivot
    falls in a whole block or in the rows past the last one."""
    from shields.qp.interior import cholesky, cholesky_solve

    rng = np.random.default_rng(12)
    for n in (1, 2, 3, 4, 5, 6, 7, 8, 9, 13, 61, 130, 203):
        g = rng.normal(size=(n, 2 * n))
        spd = g @ g.T / n + 0.1 * np.eye(n)
        factor = np.tril(spd) + np.triu(rng.normal(size=(n, n)), 1)  # the upper triangle is never read
        assert cholesky(factor)
        np.testing.assert_allclose(np.tril(factor), np.linalg.cholesky(spd), rtol=1e-9, atol=1e-12)
        rhs = rng.normal(size=n)
        np.testing.assert_allclose(cholesky_solve(factor, rhs), np.linalg.solve(spd, rhs), rtol=1e-7, atol=1e-10)
        for bad in {0, n // 2, n - 1}:  # a negative pivot at row ``bad``: inside a block of four or in the tail
            indefinite = spd.copy()
            indefinite[bad, bad] = -1.0
            assert not cholesky(indefinite)


def test_row_products_and_the_relaxed_rungs_linear_algebra_match_numpy():
    """The kernels of the relaxed rung's interior-point and Newton solvers against dense numpy:
    ``pair_transpose`` (A^T y), ``pair_normal`` (diag + A^T D A, lower triangle), the compiled Cholesky and its
    solve, and the box QP's active-set method against daqp (where it reports convergence)."""
    import daqp

    from shields.barriers import pair_normal, pair_transpose
    from shields.qp.interior import cholesky, cholesky_solve
    from shields.qp.relaxed import _box_active_set

    rng = np.random.default_rng(10)
    n = 30
    cons = _random_pair_rows(rng, 300, n)
    A = cons.dense(n_robots=n)
    y, d, diagonal = rng.normal(size=300), rng.uniform(0.1, 5.0, 300), rng.uniform(0.5, 2.0, 2 * n)
    np.testing.assert_allclose(pair_transpose(cons.i, cons.j, cons.a, cons.b, y, n).ravel(), A.T @ y, rtol=1e-12)
    normal = np.diag(diagonal) + A.T @ (d[:, None] * A)
    lower = pair_normal(cons.i, cons.j, cons.a, cons.b, d, diagonal)
    np.testing.assert_allclose(np.tril(lower), np.tril(normal), rtol=1e-12, atol=1e-12)
    assert not np.triu(lower, 1).any()  # only the lower triangle is written
    factor = lower.copy()
    assert cholesky(factor)
    np.testing.assert_allclose(np.tril(factor), np.linalg.cholesky(normal), rtol=1e-9, atol=1e-12)
    rhs = rng.normal(size=2 * n)
    np.testing.assert_allclose(cholesky_solve(factor, rhs), np.linalg.solve(normal, rhs), rtol=1e-8)
    assert not cholesky(-np.eye(3))  # not positive definite: reported, not a NaN factor
    converged = 0
    for _ in range(20):
        f = rng.normal(0.0, 20.0, 2 * n)
        lo, hi = -rng.uniform(0.1, 2.0, 2 * n), rng.uniform(0.1, 2.0, 2 * n)
        x, ok = _box_active_set(lower, f, lo, hi, np.zeros(2 * n), 30)
        if not ok:
            continue
        converged += 1
        expected, _, flag, _ = daqp.solve(normal, f, np.zeros((0, 2 * n)), hi, lo, np.zeros(2 * n, dtype=np.intc))
        assert flag > 0
        np.testing.assert_allclose(x, expected, atol=1e-8)
    assert converged >= 5  # 7 of these 20 within 30 iterations; the others cycle and go to daqp in the shield


def test_pair_rows_in_compressed_columns_and_piqps_native_call_match_the_matrix_path():
    """``pair_csc`` against the rows' dense matrix (with and without the relaxed rung's slack columns, obstacle rows
    included), and ``piqp_pairs`` (piqp on those arrays directly) against the same QP handed to piqp and clarabel
    through qpsolvers with matrices (``solve_matrix``), exact and relaxed: the answers agree to solver accuracy."""
    from scipy.sparse import csc_matrix

    from shields.barriers import pair_csc
    from shields.qp.backends import piqp_pairs, solve_matrix

    rng = np.random.default_rng(11)
    n, m = 40, 260
    cons = _random_pair_rows(rng, m, n)
    A = cons.dense(n_robots=n)
    assert (cons.j < 0).any()  # obstacle rows among them
    data, rows, cols = pair_csc(cons.i, cons.j, cons.a, cons.b, -1.0, n, 0.0)
    np.testing.assert_array_equal(csc_matrix((data, rows, cols), shape=(m, 2 * n)).toarray(), -A)
    data, rows, cols = pair_csc(cons.i, cons.j, cons.a, cons.b, 2.0, n, -1.0)
    np.testing.assert_array_equal(
        csc_matrix((data, rows, cols), shape=(m, 2 * n + m)).toarray(), np.hstack((2 * A, -np.eye(m)))
    )
    assert all(np.all(np.diff(rows[cols[k] : cols[k + 1]]) > 0) for k in range(2 * n + m))  # rows ascending
    w, r = rng.uniform(0.5, 2.0, 2 * n), rng.normal(0.0, 3.0, 2 * n)
    lo, hi = -rng.uniform(0.5, 2.0, 2 * n), rng.uniform(0.5, 2.0, 2 * n)
    # exact: every row holds at u = 0 (inside the box), many fail at the clipped reference; relaxed: some fail
    # on the whole box
    for c, penalty in ((np.abs(cons.c), None), (cons.c - 1.0, 1e3)):
        assert (cons.residual(np.clip(r, lo, hi).reshape(n, 2)) - cons.c + c < 0).sum() > 20
        ours = piqp_pairs(cons.i, cons.j, cons.a, cons.b, c, w, r, lo, hi, penalty)
        assert ours is not None
        for solver in ("piqp", "clarabel"):
            theirs = solve_matrix(csc_matrix(A), c, w, r, lo, hi, solver, penalty)
            assert theirs is not None
            np.testing.assert_allclose(np.clip(ours, lo, hi), theirs, atol=1e-5)


def test_an_obstacle_rows_key_names_its_robot_and_obstacle_whatever_rows_are_posed():
    """``BarrierRows.obstacle`` keys an obstacle row by (robot, obstacle) (``qp.row_keys``): when the reach poses
    another choice of obstacle rows (robots moved, obstacles fewer or more), the rows of the same robot and obstacle
    get the same keys, so a layer's memory recalls each row's own flag. Every row builder records it: the headway
    barrier from positions or states, and the braking one, with every robot x obstacle or chosen pairs."""
    from shields.barriers import braking_rows, cartesian, headway_rows, headway_rows_of_states

    rng = np.random.default_rng(4)
    n, m = 12, 9
    states = np.column_stack([rng.uniform(-3, 3, (n, 2)), rng.uniform(-1, 1, n), rng.uniform(-np.pi, np.pi, n)])
    obstacles = np.column_stack([rng.uniform(-3, 3, (m, 2)), np.full(m, 0.1)])
    i, j = _all_pairs(n)
    every = (np.repeat(np.arange(n), m), np.tile(np.arange(m), n))
    chosen = rng.random(n * m) < 0.4  # a reach's choice of (robot, obstacle) pairs
    some = (every[0][chosen], every[1][chosen])
    key_of = {}
    for pairs in (None, some):
        robot, obstacle = every if pairs is None else pairs
        for rows in (
            headway_rows(*cartesian(states), i, j, obstacles, 0.3, 0.8, pairs),
            headway_rows_of_states(states, i, j, obstacles, 0.3, 0.8, pairs),
            braking_rows(*cartesian(states), i, j, obstacles, 0.3, 1.0, pairs),
        ):
            np.testing.assert_array_equal(rows.obstacle[: i.shape[0]], -1)
            np.testing.assert_array_equal(rows.obstacle[i.shape[0] :], obstacle)
            np.testing.assert_array_equal(rows.i[i.shape[0] :], robot)
            keys = row_keys(rows.i, rows.j, n, rows.obstacle)
            assert np.unique(keys).shape[0] == keys.shape[0]
            for r, o, key in zip(robot, obstacle, keys[i.shape[0] :], strict=True):
                assert key_of.setdefault((int(r), int(o)), int(key)) == key
    no_obstacles = headway_rows(*cartesian(states), i, j, None, 0.3, 0.8)
    assert no_obstacles.obstacle is None
    np.testing.assert_array_equal(row_keys(i, j, n, no_obstacles.obstacle), row_keys(i, j, n))
