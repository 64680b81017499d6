"""The compiled kernels (shields.kernels) against their numpy references, and the shield with and without them."""

import dataclasses

import numpy as np
import pytest

from shields import CascadedCBFShield, ShieldConfig, kernels
from shields.barriers import PairConstraints, _all_pairs, headway_rows_of_states, unicycle_constraints
from shields.linearization import feedback_linearize
from shields.qp import _violation
from shields.unicycle import input_bounds

pytestmark = pytest.mark.skipif(kernels.numba is None, reason="numba not installed: the numpy path is the only one")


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


def both(monkeypatch, function):
    """function() with the kernels, then with the numpy references."""
    compiled = function()
    monkeypatch.setattr(kernels, "ENABLED", False)
    reference = function()
    monkeypatch.setattr(kernels, "ENABLED", True)
    return compiled, reference


@pytest.mark.parametrize("seed", range(5))
def test_every_kernel_matches_its_numpy_reference(monkeypatch, seed):
    rng = np.random.default_rng(seed)
    n, m = 9, 3
    states, obstacles = scene(rng, n, m)
    config = ShieldConfig()
    i, j = _all_pairs(n)
    for obs in (None, obstacles):
        rows_k, rows_n = both(monkeypatch, lambda o=obs: headway_rows_of_states(states, i, j, o, 0.3, 0.8))
        np.testing.assert_array_equal(rows_k.i, rows_n.i)
        np.testing.assert_array_equal(rows_k.j, rows_n.j)
        for field in ("h", "drift", "normal"):
            np.testing.assert_allclose(getattr(rows_k, field), getattr(rows_n, field), rtol=1e-12, atol=1e-12)
    alpha_h = config.alpha_fn(rows_n.h)
    cons_k, cons_n = both(monkeypatch, lambda: unicycle_constraints(rows_n, states, alpha_h))
    np.testing.assert_allclose(cons_k.a, cons_n.a, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(cons_k.b[cons_n.j >= 0], cons_n.b[cons_n.j >= 0], rtol=1e-12, atol=1e-12)
    u = rng.normal(size=(n, 2)) * 3
    u[2] = 0.0  # a zero command in the singular band
    dense_k, dense_n = both(monkeypatch, lambda: cons_n.dense(n_robots=n))
    np.testing.assert_array_equal(dense_k, dense_n)
    res_k, res_n = both(monkeypatch, lambda: cons_n.residual(u))
    np.testing.assert_allclose(res_k, res_n, rtol=1e-12, atol=1e-12)
    fl_k, fl_n = both(monkeypatch, lambda: feedback_linearize(states, u, config))
    np.testing.assert_allclose(fl_k, fl_n, rtol=1e-12, atol=1e-12)
    (lo_k, hi_k), (lo_n, hi_n) = both(monkeypatch, lambda: input_bounds(states, config))
    np.testing.assert_array_equal(lo_k, lo_n)
    np.testing.assert_array_equal(hi_k, hi_n)
    from shields.mass_point import mass_point_problem

    reachable = dataclasses.replace(config, qp1_bounds="reachable")
    qp1_k, qp1_n = both(monkeypatch, lambda: mass_point_problem(rows_n, u, reachable, states))
    for field in ("reference", "lo", "hi"):
        np.testing.assert_allclose(getattr(qp1_k, field), getattr(qp1_n, field), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(qp1_k.cons.a, qp1_n.cons.a, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(qp1_k.cons.b[cons_n.j >= 0], qp1_n.cons.b[cons_n.j >= 0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(qp1_k.cons.c, qp1_n.cons.c, rtol=1e-12, atol=1e-12)
    world_k, world_n = both(monkeypatch, lambda: qp1_n.world(qp1_n.reference))
    np.testing.assert_allclose(world_k, world_n, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(world_n, u, rtol=1e-12, atol=1e-12)  # the heading frame's inverse


def test_violation_kernel_is_the_largest_row_or_bound_violation_each_against_its_own_size():
    cons = PairConstraints(
        np.array([0, 1]), np.array([1, -1]), np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([[-1.0, 0.0], [0, 0]]),
        np.array([0.5, -2.0]),
    )  # fmt: skip
    x = np.array([0.0, 0.0, 1.0, 1.5])  # row 0: 0.5 - 1 = -0.5; row 1: -2 + 1.5 = -0.5; x_3 above ub by 0.7
    lb, ub = np.full(4, -1.0), np.array([1.0, 1.0, 1.0, 0.8])
    # scaled: row 0 by 1 + 0.5, row 1 by 1 + 2, the bound by 1 + 0.8
    worst = kernels.max_violation(cons.i, cons.j, cons.a, cons.b, cons.c, x, lb, ub)
    assert worst == pytest.approx(0.7 / 1.8)
    A = cons.dense(n_robots=2)
    assert _violation(x, A, cons.c, lb, ub) == pytest.approx(worst)
    x[3] = 1.1  # now row 0 is the worst (row 1: 0.9 / 3, the bound: 0.3 / 1.8)
    assert kernels.max_violation(cons.i, cons.j, cons.a, cons.b, cons.c, x, lb, ub) == pytest.approx(0.5 / 1.5)
    assert _violation(x, A, cons.c, lb, ub) == pytest.approx(0.5 / 1.5)
    assert (
        kernels.max_violation(cons.i, cons.j, cons.a, cons.b, cons.c, np.array([1.0, 0, 0, 2.0]), lb - 9, ub + 9) == 0
    )


@pytest.mark.parametrize("mode", ["cascaded", "fl_qp2", "decentralized"])
def test_shield_with_kernels_matches_the_numpy_path(monkeypatch, mode):
    """Whole filter calls on random scenes, small (one dense QP) and large (constraint generation)."""
    shield = CascadedCBFShield(ShieldConfig(mode=mode))
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)
        n = (4, 7, 30)[seed % 3]
        states, obstacles = scene(rng, n, 2)
        states[:, :2] *= np.sqrt(n) / 3  # about one robot per m^2 at every size
        u_nominal = rng.normal(size=(n, 2)) * 2
        (u_k, info_k), (u_n, info_n) = both(
            monkeypatch, lambda s=states, u=u_nominal, o=obstacles: shield.filter(s, u, o)
        )
        assert info_k["qp1_status"] == info_n["qp1_status"] and info_k["qp2_status"] == info_n["qp2_status"]
        np.testing.assert_allclose(u_k, u_n, atol=1e-6)
        np.testing.assert_allclose(info_k["barrier_values"], info_n["barrier_values"], rtol=1e-12, atol=1e-12)


def test_dynamics_kernel_matches_the_numpy_step(monkeypatch):
    from safe_swarm_env import dynamics

    rng = np.random.default_rng(7)
    states, _ = scene(rng, 200, 0)
    inputs = np.column_stack([rng.uniform(-1, 1, 200), rng.choice([0.0, 1e-9, 3.0, 24.9, 25.1, -40.0], 200)])
    for w in (None, rng.uniform(-0.05, 0.05, (200, 4))):
        compiled, reference = both(monkeypatch, lambda w=w: dynamics.step(states, inputs, 0.02, w))
        np.testing.assert_allclose(compiled, reference, rtol=0, atol=1e-14)


def test_planar_kernels_match_the_enumeration(monkeypatch):
    """The incremental planar solver and the compiled enumeration against the numpy enumeration."""
    from shields.decentralized import solve_planar_qps

    rng = np.random.default_rng(11)
    n, k = 300, 12
    ref = rng.normal(size=(n, 2))
    G = rng.normal(size=(n, k, 2))
    c = rng.normal(size=(n, k)) + 0.7
    mask = rng.random((n, k)) < 0.8
    G[0, 0] = 0.0  # a degenerate row: 0 . y + c >= 0
    (y_k, ok_k), (y_n, ok_n) = both(monkeypatch, lambda: solve_planar_qps(ref, G, c, mask))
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


def test_shares_kernel_matches_numpy(monkeypatch):
    from shields.decentralized import shares

    rng = np.random.default_rng(5)
    m, n = 400, 40
    i = rng.integers(0, n, m)
    j = np.where(rng.random(m) < 0.2, -1, (i + rng.integers(1, n, m)) % n)
    cons = PairConstraints(i, j, rng.normal(size=(m, 2)), rng.normal(size=(m, 2)), rng.normal(size=m))
    seen = rng.random(m) < 0.7
    for split in (None, rng.random(m)):
        got, ref = both(monkeypatch, lambda s=split: shares(cons, n, seen, s))
        for a, b in zip(got, ref, strict=True):
            np.testing.assert_array_equal(a, b)


def test_warm_start_and_cluster_kernels_match_numpy(monkeypatch):
    """Row keys, memory lookup and storage, daqp's sense flags, the box-redundancy mask and the
    connected components of the row graph, compiled against numpy (and scipy for the components)."""
    from shields import qp
    from shields.unicycle import redundant

    rng = np.random.default_rng(3)
    m, n = 500, 60
    pairs = rng.choice(n * (n - 1) // 2, 420, replace=False)  # distinct robot pairs, then 80 obstacle rows
    i = np.concatenate((_all_pairs(n)[0][pairs], rng.integers(0, n, 80)))
    j = np.concatenate((_all_pairs(n)[1][pairs], np.full(80, -1)))
    cons = PairConstraints(i, j, rng.normal(size=(m, 2)), rng.normal(size=(m, 2)), rng.normal(size=m) * 3)
    keys_k, keys_n = both(monkeypatch, lambda: qp.row_keys(i, j, n))
    np.testing.assert_array_equal(keys_k, keys_n)
    lam = np.where(rng.random(m) < 0.3, rng.normal(size=m), 0.0)
    flags_k, flags_n = both(monkeypatch, lambda: qp._WarmStart.flags(lam))
    np.testing.assert_array_equal(flags_k, flags_n)
    assert set(np.unique(flags_n)) == {0, 1, 3}
    bounds = np.zeros(2 * n, dtype=np.intc)

    def stored_then_recalled():
        memory = qp.ActiveSetMemory()
        memory.store(keys_n, n, flags_n, bounds)
        shuffled = rng.permutation(m)[: m // 2]  # another call's rows: a subset, in another order
        return memory.keys, memory.flags, memory.recall(keys_n[shuffled], n)[0], flags_n[shuffled]

    (stored_k, sflags_k, got_k, want_k), (stored_n, sflags_n, got_n, want_n) = both(monkeypatch, stored_then_recalled)
    np.testing.assert_array_equal(stored_k, stored_n)
    np.testing.assert_array_equal(sflags_k, sflags_n)
    np.testing.assert_array_equal(got_k, want_k)
    np.testing.assert_array_equal(got_n, want_n)
    lo, hi = -rng.uniform(0.5, 2, (n, 2)), rng.uniform(0.5, 2, (n, 2))
    mask_k, mask_n = both(monkeypatch, lambda: redundant(cons, lo, hi))
    np.testing.assert_array_equal(mask_k, mask_n)
    assert 0 < mask_n.sum() < m
    sparse = np.flatnonzero(rng.random(m) < 0.02)  # few edges: many components
    labels_k, labels_n = both(monkeypatch, lambda: qp.components(i[sparse], j[sparse], n))
    np.testing.assert_array_equal(labels_k, labels_n)
    assert labels_n.max() > 5
