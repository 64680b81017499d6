"""The cascade's layers: FL (10, 18-19), QP1 (16), QP2 (17), the ladder and the public contract."""

import dataclasses

import numpy as np
import pytest

from shields import CascadedCBFShield, ShieldConfig, feedback_linearize
from shields.barriers import cartesian, headway_rows, unicycle_input_map, unicycle_matrix
from shields.cascade import Centralized
from shields.neighbours import answer_acceleration, interaction_reach
from shields.sampled import class_k_term
from shields.unicycle import input_bounds
from tests import oracles

from .conftest import random_states


def _crowded(rng, n=6):
    """Robots 0.35-0.8 m apart driven towards their common centre: constraints are active."""
    states = random_states(rng, n, side=0.9, min_gap=0.35)
    u_nominal = 2.0 * (states[:, :2].mean(0) - states[:, :2])
    return states, u_nominal


# --- feedback linearization -------------------------------------------------------------------


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_fl_reproduces_commanded_acceleration_forward_and_reversing(rng, config, sign):
    states = random_states(rng, 50)
    states[:, 2] = sign * rng.uniform(config.singular_speed, config.v_max, 50)
    accel = rng.uniform(-2, 2, (50, 2))
    u = feedback_linearize(states, accel, config)
    np.testing.assert_allclose(np.einsum("nkl,nl->nk", unicycle_input_map(states), u), accel, atol=1e-12)


def test_fl_at_rest_turns_on_the_spot_towards_the_command(config):
    # heading 0, command straight up: phi* = atan2(ay, ax) = +pi/2 (not the paper's atan2(ax, ay) = 0)
    states = np.array([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    accel = np.array([[0.0, 1.0], [0.0, -1.0]])
    u = feedback_linearize(states, accel, config)
    np.testing.assert_allclose(u[:, 0], 0.0)  # (18): no acceleration while misaligned
    np.testing.assert_allclose(u[:, 1], [config.align_gain * np.pi / 2, -config.align_gain * np.pi / 2])


def test_fl_at_rest_once_aligned_starts_forward_and_zero_command_stays(config):
    states = np.array([[0.0, 0.0, 0.0, 0.3], [0.0, 0.0, 0.0, 0.3]])
    accel = np.array([[np.cos(0.32), np.sin(0.32)], [0.0, 0.0]])
    u = feedback_linearize(states, accel, config)
    assert u[0, 0] > 0.99 and abs(u[0, 1] - config.align_gain * 0.02) < 1e-9
    np.testing.assert_allclose(u[1], 0.0)


def test_fl_rolling_slowly_misaligned_brakes_to_rest(config):
    states = np.array([[0.0, 0.0, 0.03, 0.0], [0.0, 0.0, -0.03, 0.0]])
    accel = np.array([[0.0, 1.0], [0.0, 1.0]])
    u = feedback_linearize(states, accel, config)
    np.testing.assert_allclose(u[:, 0], [-0.03 / config.dt, 0.03 / config.dt])


# --- QP layers and the cascade ---------------------------------------------------------------


def _qp2_rows_hold(states, u, config, tol=1e-6):
    p, v = cartesian(states)
    i, j = np.triu_indices(states.shape[0], k=1)
    rows = headway_rows(p, v, i, j, None, config.safe_distance, config.headway)
    lhs = rows.drift + unicycle_matrix(rows, states) @ u.ravel() + config.alpha_fn(rows.h)
    return lhs.min() >= -tol


@pytest.mark.parametrize("mode", ["cascaded", "fl_qp2"])
def test_output_satisfies_cbf_rows_and_limits(rng, mode):
    config = ShieldConfig(mode=mode)
    shield = CascadedCBFShield(config)
    active = 0
    for _ in range(40):
        states, u_nominal = _crowded(rng)
        u, info = shield.filter(states, u_nominal)
        lo, hi = input_bounds(states, config)
        assert np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
        assert np.all(np.abs(states[:, 2] + u[:, 0] * config.dt) <= config.v_max + 1e-9)
        assert np.all(np.abs(u[:, 1]) <= config.omega_max + 1e-9)
        if info["qp2_status"] == "optimal":
            assert _qp2_rows_hold(states, u, config)
        active += info["intervention"].max() > 1e-6
    assert active > 10  # the scenes really exercised the constraints


@pytest.mark.parametrize("qp1_bounds", ["none", "reachable"])
def test_qp1_rows_hold_for_its_output(rng, config, qp1_bounds):
    """The paper's unbounded QP1 is always feasible and its answer keeps every row; the bounded (default) QP1,
    whose box can make a crowded QP1 infeasible, keeps them whenever it reports optimal."""
    from shields.barriers import double_integrator_matrix

    config = dataclasses.replace(config, qp1_bounds=qp1_bounds)
    shield = CascadedCBFShield(config)
    optimal = 0
    for _ in range(30):
        states, u_nominal = _crowded(rng)
        _, info = shield.filter(states, u_nominal)
        p, v = cartesian(states)
        i, j = np.triu_indices(6, k=1)
        rows = headway_rows(p, v, i, j, None, config.safe_distance, config.headway)
        lhs = rows.drift + double_integrator_matrix(rows, 6) @ info["u_qp1"].ravel() + config.alpha_fn(rows.h)
        if qp1_bounds == "none":
            assert info["qp1_status"] == "optimal"
        if info["qp1_status"] == "optimal":
            assert lhs.min() >= -1e-6
            optimal += 1
    assert optimal >= 20


def test_output_equals_reference_when_no_constraint_is_active(config):
    states = np.array([[0.0, 0.0, 0.5, 0.0], [10.0, 0.0, 0.5, np.pi / 2], [0.0, 10.0, -0.4, 1.0]])
    u_nominal = np.array([[0.3, 0.1], [-0.2, 0.4], [0.1, -0.1]])
    u, info = CascadedCBFShield(config).filter(states, u_nominal)
    np.testing.assert_array_equal(info["u_qp1"], u_nominal)
    np.testing.assert_allclose(u, feedback_linearize(states, u_nominal, config))
    np.testing.assert_allclose(info["intervention"], 0.0)
    assert info["feasible"] and not info["fallback"]


@pytest.mark.parametrize("solver", ["clarabel", "quadprog", "piqp"])
def test_backends_agree_with_the_default_per_layer(rng, solver):
    import qpsolvers

    from shields.mass_point import mass_point_problem, mass_point_qp
    from shields.unicycle import unicycle_qp

    if solver not in qpsolvers.available_solvers:
        pytest.skip(f"{solver} not installed")
    base, other = ShieldConfig(), ShieldConfig(solver=solver)
    # Interior-point backends stop inside the feasible set: the optimal value agrees tightly, the
    # minimiser to about the square root of it.
    x_tol, f_tol = 1e-3, 1e-6
    shield = CascadedCBFShield(base)
    solved = 0
    for _ in range(15):
        states, u_nominal = _crowded(rng)
        rows = shield._rows(states, None)
        _, info = shield.filter(states, u_nominal)
        for layer, ref, a, b in [
            (
                "qp1",
                mass_point_problem(rows, u_nominal, base, states).world(
                    mass_point_problem(rows, u_nominal, base, states).reference
                ),
                mass_point_qp(rows, u_nominal, base, states=states),
                mass_point_qp(rows, u_nominal, other, states=states),
            ),
            (
                "qp2",
                info["u_fl"],
                unicycle_qp(rows, states, info["u_fl"], base),
                unicycle_qp(rows, states, info["u_fl"], other),
            ),
        ]:
            assert a.status == b.status == "optimal", layer
            f_a, f_b = (0.5 * np.sum((x - ref) ** 2) for x in (a.x, b.x))
            assert abs(f_b - f_a) <= f_tol * (1 + f_a), layer
            np.testing.assert_allclose(b.x, a.x, atol=x_tol, err_msg=layer)
            solved += 1
    assert solved == 30


@pytest.mark.parametrize("solver", ["osqp", "proxqp"])
def test_loose_backends_still_give_safe_limited_inputs(rng, solver):
    """osqp and proxqp stop at looser default tolerances; whatever rung they land on is safe and bounded."""
    import qpsolvers

    if solver not in qpsolvers.available_solvers:
        pytest.skip(f"{solver} not installed")
    config = ShieldConfig(solver=solver)
    shield = CascadedCBFShield(config)
    for _ in range(10):
        states, u_nominal = _crowded(rng)
        u, info = shield.filter(states, u_nominal)
        lo, hi = input_bounds(states, config)
        assert np.all(np.isfinite(u)) and np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
        if info["qp2_status"] == "optimal":
            assert _qp2_rows_hold(states, u, config, tol=1e-6 * 10)


def test_neighbour_search_matches_all_pairs(rng):
    """Beyond the interaction radius no row can bind QP2: the k-d tree path gives the same input."""
    states = random_states(rng, 80, side=12.0, min_gap=0.4)
    states[:, 2] = rng.uniform(-0.3, 0.3, 80)
    u_nominal = rng.uniform(-1, 1, (80, 2))
    culled = CascadedCBFShield(ShieldConfig(dense_below=16))
    full = CascadedCBFShield(ShieldConfig(dense_below=10_000))
    u_c, info_c = culled.filter(states, u_nominal)
    u_f, info_f = full.filter(states, u_nominal)
    assert len(info_c["barrier_values"]) < len(info_f["barrier_values"]) / 2
    np.testing.assert_allclose(u_c, u_f, atol=1e-6)


def test_deterministic(rng, config):
    states, u_nominal = _crowded(rng)
    shield = CascadedCBFShield(config)
    u1, _ = shield.filter(states, u_nominal)
    u2, _ = CascadedCBFShield(config).filter(states.copy(), u_nominal.copy())
    np.testing.assert_array_equal(u1, u2)


def test_coincident_robots_never_give_nan(config):
    states = np.array([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.5, 2.0]])
    u, info = CascadedCBFShield(config).filter(states, np.ones((3, 2)))
    assert np.all(np.isfinite(u)) and np.isfinite(info["min_barrier"])


def test_single_robot_and_obstacle(config):
    states = np.array([[0.0, 0.0, 1.0, 0.0]])
    obstacle = np.array([[0.8, 0.0, 0.2]])
    u, info = CascadedCBFShield(config).filter(states, np.array([[1.0, 0.0]]), obstacle)
    assert u[0, 0] < 0  # heading straight at the obstacle: it must brake
    assert info["min_barrier"] < 0.3


# --- the fallback ladder ---------------------------------------------------------------------


def test_infeasible_qp2_relaxes_and_reports(config):
    # head-on at full speed 0.35 m apart: no admissible input keeps h_dot + alpha h >= 0
    states = np.array([[0.0, 0.0, 1.0, 0.0], [0.35, 0.0, 1.0, np.pi]])
    u, info = CascadedCBFShield(config).filter(states, np.array([[1.0, 0.0], [-1.0, 0.0]]))
    assert info["qp2_status"] == "relaxed" and info["fallback"] and not info["feasible"]
    assert info["qp2_slack"] > 0
    np.testing.assert_allclose(u[:, 0], -config.a_max, atol=1e-6)  # the best it can do is brake
    assert np.all(np.isfinite(u))


@pytest.mark.parametrize("fault", ["raise", "none", "nan", "not_found"])
@pytest.mark.parametrize("solver", ["daqp", "quadprog"])
def test_failing_backend_falls_back_to_braking(monkeypatch, rng, solver, fault):
    """daqp is called natively, the others through qpsolvers: both paths are broken here."""
    import daqp
    import qpsolvers

    def broken_qpsolvers(problem, solver=None, **_):
        if fault == "raise":
            raise RuntimeError("solver crashed")
        if fault == "none":
            return None
        sol = qpsolvers.Solution(problem)
        sol.found = fault != "not_found"
        sol.x = np.full(problem.P.shape[0], np.nan)
        return sol

    def broken_daqp(H, f, *args, **kwargs):
        if fault == "raise":
            raise RuntimeError("solver crashed")
        x = None if fault == "none" else np.full(f.shape[0], np.nan)
        return x, 0.0, (-1 if fault == "not_found" else 1), {}

    if solver not in qpsolvers.available_solvers:
        pytest.skip(f"{solver} not installed")
    monkeypatch.setattr(qpsolvers, "solve_problem", broken_qpsolvers)
    monkeypatch.setattr(daqp, "solve", broken_daqp)
    config = ShieldConfig(solver=solver)
    states, u_nominal = _crowded(rng)
    u, info = CascadedCBFShield(config).filter(states, u_nominal)
    assert info["qp1_status"] == "failed" and info["qp2_status"] == "failed"
    assert info["braking_fallback"] and info["fallback"]
    lo, hi = input_bounds(states, config)
    np.testing.assert_allclose(u[:, 0], np.clip(-states[:, 2] / config.dt, lo[:, 0], hi[:, 0]))
    np.testing.assert_array_equal(u[:, 1], 0.0)


# --- configuration and bad input -------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("safe_distance", 0.0),
        ("headway", -1.0),
        ("v_max", float("nan")),
        ("a_max", float("inf")),
        ("omega_max", 0),
        ("dt", -0.02),
        ("alpha", 0.0),
        ("alpha_exponent", 2),
        ("mode", "centralised"),
        ("barrier", "velocity"),
        ("H", (1.0, 0.0)),
        ("solver", "gurobi-not-installed"),
        ("singular_speed", 2.0),
        ("v_max", True),
    ],
)
def test_config_rejects_impossible_values(field, value):
    with pytest.raises(ValueError, match=field):
        ShieldConfig(**{field: value})


def test_config_warns_when_condition_13_fails():
    with pytest.warns(UserWarning, match=r"\(13\)") as record:
        ShieldConfig(headway=0.2, v_max=1.0, a_max=1.0)
        dataclasses.replace(ShieldConfig(), headway=0.2)
    assert [w.filename for w in record] == [__file__, __file__]  # the user's line, not dataclasses.py


def test_help_of_the_config_shows_every_field_with_its_unit():
    text = ShieldConfig.__doc__
    for field in dataclasses.fields(ShieldConfig):
        assert f"\n    {field.name} " in text, field.name
    assert "m/s^2" in text and "rad/s" in text


def test_config_is_frozen(config):
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.headway = 1.0


@pytest.mark.parametrize(
    ("states", "u_nominal", "obstacles", "match"),
    [
        (np.zeros((2, 3)), np.zeros((2, 2)), None, "states"),
        (np.zeros(4), np.zeros((1, 2)), None, "states"),
        (np.array([[0, 0, 0, np.nan]]), np.zeros((1, 2)), None, "states"),
        (np.array([[0, 0, np.inf, 0]]), np.zeros((1, 2)), None, "states"),
        (np.zeros((0, 4)), np.zeros((0, 2)), None, "empty"),
        (np.zeros((2, 4)), np.zeros((3, 2)), None, "u_nominal"),
        (np.zeros((2, 4)), np.zeros((2, 3)), None, "u_nominal"),
        (np.zeros((2, 4)), np.array([[0, np.nan], [0, 0]]), None, "u_nominal"),
        (np.zeros((2, 4)), np.zeros((2, 2)), np.zeros((1, 2)), "obstacles"),
        (np.zeros((2, 4)), np.zeros((2, 2)), np.array([[0, 0, np.nan]]), "obstacles"),
        (np.zeros((2, 4)), np.zeros((2, 2)), np.array([[0, 0, -1.0]]), "obstacles"),
    ],
)
def test_filter_rejects_bad_input(config, states, u_nominal, obstacles, match):
    with pytest.raises(ValueError, match=match):
        CascadedCBFShield(config).filter(states, u_nominal, obstacles)


def test_filter_unicycle_rejects_bad_reference(config):
    with pytest.raises(ValueError, match="u_reference"):
        CascadedCBFShield(config).filter_unicycle(np.zeros((2, 4)), np.zeros((2, 1)))


# --- batched swarms --------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["cascaded", "fl_qp2", "decentralized"])
@pytest.mark.parametrize("obstacle_layout", ["none", "shared", "per_swarm"])
def test_filter_batch_equals_one_filter_per_swarm(rng, mode, obstacle_layout):
    shield = CascadedCBFShield(ShieldConfig(mode=mode))
    batch = [_crowded(rng) for _ in range(7)]
    states = np.stack([s for s, _ in batch])
    u_nominal = np.stack([u for _, u in batch])
    obstacles = {
        "none": None,
        "shared": np.array([[1.3, 0.0, 0.2]]),
        "per_swarm": rng.uniform([-1, -1, 0.05], [1, 1, 0.2], (7, 2, 3)),
    }[obstacle_layout]
    u, info = shield.filter_batch(states, u_nominal, obstacles)
    assert u.shape == (7, 6, 2) and info["intervention"].shape == (7, 6)
    solved = 0
    for b in range(7):
        own = None if obstacles is None else (obstacles if obstacles.ndim == 2 else obstacles[b])
        u_b, info_b = shield.filter(states[b], u_nominal[b], own)
        assert info["min_barrier"][b] == pytest.approx(info_b["min_barrier"])
        if info_b["feasible"] and not info["fallback"][b]:
            # constraint generation admits rows violated by under FEASIBILITY_TOL (1e-6 relative)
            np.testing.assert_allclose(u[b], u_b, atol=2e-5)
            solved += 1
    assert solved >= 3


def test_filter_batch_rejects_bad_shapes(config):
    shield = CascadedCBFShield(config)
    with pytest.raises(ValueError, match="states"):
        shield.filter_batch(np.zeros((2, 4)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="u_nominal"):
        shield.filter_batch(np.zeros((2, 3, 4)), np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="obstacles"):
        shield.filter_batch(np.zeros((2, 3, 4)), np.zeros((2, 3, 2)), np.zeros((3, 1, 3)))
    with pytest.raises(ValueError, match="states"):
        shield.filter_batch(np.full((1, 2, 4), np.nan), np.zeros((1, 2, 2)))


def test_dropping_rows_that_hold_for_every_admissible_input_leaves_qp2_unchanged(rng):
    """QP2 culls rows satisfied by the whole input box; the full QP (every row, exact solver) agrees."""
    import qpsolvers

    from shields.barriers import unicycle_constraints
    from shields.qp import redundant

    config = ShieldConfig()
    shield = CascadedCBFShield(config)
    dropped = 0
    for _ in range(10):
        states = random_states(rng, 30, side=4.0, min_gap=0.35)
        u_nominal = rng.uniform(-2, 2, (30, 2))
        rows = shield._rows(states, None)
        lo, hi = input_bounds(states, config)
        full = unicycle_constraints(rows, states, class_k_term(rows, states, config))
        culled = full.take(~redundant(full, lo, hi))
        dropped += len(full.c) - len(culled.c)
        _, info = shield.filter(states, u_nominal)
        if info["qp2_status"] != "optimal":
            continue
        A = full.dense(np.arange(len(full.c)), np.arange(30), 30)
        r = info["u_fl"].ravel()
        x = qpsolvers.solve_qp(np.eye(60), -r, -A, full.c, lb=lo.ravel(), ub=hi.ravel(), solver="daqp")
        np.testing.assert_allclose(info["u_qp2"].ravel(), x, atol=1e-7)
    assert dropped > 1000


def test_validation_accepts_huge_finite_values_whose_sum_overflows():
    from shields.cascade import _checked

    huge = np.full((3, 4), 1e308)  # the sum overflows to inf; every entry is finite
    np.testing.assert_array_equal(_checked("states", huge, 4), huge)
    huge[1, 2] = np.inf
    with pytest.raises(ValueError, match="states contains NaN or inf"):
        _checked("states", huge, 4)


def _layer_problems(shield, states, u_nominal, cull=False):
    """QP1 and QP2 of one filter call as (constraints, reference, lb, ub); QP2 culled as the shield does."""
    from shields.barriers import unicycle_constraints
    from shields.mass_point import mass_point_problem
    from shields.qp import redundant
    from shields.unicycle import input_bounds

    config = shield.config
    rows = shield._rows(states, None)
    alpha_h = class_k_term(rows, states, config)  # the shield's own rows
    lo, hi = input_bounds(states, config)
    qp1 = mass_point_problem(rows, u_nominal, config, states)
    qp2 = unicycle_constraints(rows, states, alpha_h)
    u_fl = shield.filter(states, u_nominal)[1]["u_fl"]
    return {
        "qp1": (qp1.cons, qp1.reference, qp1.lo, qp1.hi),
        "qp2": (qp2.take(~redundant(qp2, lo, hi)) if cull else qp2, u_fl, lo, hi),
    }


@pytest.mark.parametrize("qp1_bounds", ["reachable", "none"])
@pytest.mark.parametrize("n", [25, 40])
def test_constraint_generation_with_warm_starts_equals_the_full_qp(rng, n, qp1_bounds):
    """Many rows: warm-started daqp rounds over the violated rows give the full QP's answer (quadprog, every row),
    for QP1 in the heading frame with its reachable box and for the paper's unbounded QP1. (After the reachable
    QP1, QP2 seldom has the many violated rows this test needs: its QP2s come from the unbounded QP1.)"""
    import qpsolvers

    from shields.qp import solve_cbf_qp

    if "quadprog" not in qpsolvers.available_solvers:
        pytest.skip("quadprog (an exact active-set reference) not installed")
    config = ShieldConfig(qp1_bounds=qp1_bounds)
    shield = CascadedCBFShield(config)
    compared = {"qp1": 0, "qp2": 0}
    for _ in range(40):
        states = random_states(rng, n, side=1.0 * np.sqrt(n), min_gap=0.4)
        u_nominal = 2.0 * (states[:, :2].mean(0) - states[:, :2])
        problems = _layer_problems(shield, states, u_nominal)
        for layer, (cons, ref, lb, ub) in problems.items():
            if layer == "qp2" and qp1_bounds != "none":
                continue
            if compared[layer] == 4 or (cons.residual(np.clip(ref, lb, ub)) < 0).sum() <= 10:
                continue  # constraint generation needs >= 64 rows (all pairs: 300+) and some violated
            full = oracles.full_qp(np.ones((n, 2)), ref, cons, lb, ub, "quadprog")
            if full.status != "optimal":
                continue  # an infeasible QP2: the relaxed rung, not the warm-started one, answers it
            ours = solve_cbf_qp(np.ones((n, 2)), ref, cons, lb, ub, "auto", config.relax_penalty)
            assert ours.status == "optimal" and cons.residual(ours.x).min() >= -1e-6, layer
            f_ours, f_full = (0.5 * np.sum((x - ref) ** 2) for x in (ours.x, full.x))
            assert abs(f_ours - f_full) <= 1e-6 * (1 + f_full), layer
            np.testing.assert_allclose(ours.x, full.x, atol=1e-6, err_msg=layer)
            compared[layer] += 1
    assert compared == {"qp1": 4, "qp2": 4 if qp1_bounds == "none" else 0}


def test_independent_clusters_solved_apart_give_the_full_qp(rng):
    """150 robots on a jittered 1 m grid accelerating in random directions: the violated rows form many
    small clusters, solved as separate groups; the answer is the full QP's (quadprog, every row)."""
    import qpsolvers

    from shields import qp
    from shields.qp.generation import _clusters

    if "quadprog" not in qpsolvers.available_solvers:
        pytest.skip("quadprog (an exact active-set reference) not installed")
    n, config = 150, ShieldConfig()
    shield = CascadedCBFShield(config)
    grid = np.stack(np.meshgrid(np.arange(15.0), np.arange(10.0)), axis=-1).reshape(-1, 2)
    states = np.column_stack([grid + rng.uniform(-0.1, 0.1, (n, 2)), rng.uniform(0, 0.25, n), rng.uniform(-3, 3, n)])
    angle = rng.uniform(-np.pi, np.pi, n)
    u_nominal = config.a_max * np.column_stack([np.cos(angle), np.sin(angle)])
    problems = _layer_problems(shield, states, u_nominal, cull=True)
    groups = {}
    for layer, (cons, ref, lb, ub) in problems.items():
        violated = np.flatnonzero(cons.residual(np.clip(ref, lb, ub)) < 0)
        groups[layer] = len(_clusters(cons, violated, np.ones(violated.shape[0], dtype=bool), n))
        ours = qp.solve_cbf_qp(np.ones((n, 2)), ref, cons, lb, ub, "auto", config.relax_penalty)
        full = oracles.full_qp(np.ones((n, 2)), ref, cons, lb, ub, "quadprog")
        assert ours.status == full.status == "optimal", layer
        assert cons.residual(ours.x).min() >= -1e-6, layer
        np.testing.assert_allclose(ours.x, full.x, atol=1e-6, err_msg=layer)
    assert groups["qp1"] > 1, groups  # QP1's first round really was split into separate daqp calls


def test_later_generation_rounds_solve_only_the_clusters_of_tight_and_violated_rows(monkeypatch):
    """400 robots on a jittered 1 m grid, each driven at 100 a_max to a random goal: QP1's first round is one large
    cluster. The later rounds pose only the rows that hold with equality at the last answer and the violated ones,
    and solve only the clusters of those that hold a violated row: fewer robots than the first round's cluster
    (every round of the generation before session 16 solved that whole cluster again). The answer is still the
    full QP's (clarabel, every row)."""
    from shields.qp import generation, solve_cbf_qp

    rng = np.random.default_rng(3)
    n, config = 400, ShieldConfig()
    grid = np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0)), axis=-1).reshape(-1, 2)
    states = np.column_stack([grid + rng.uniform(-0.2, 0.2, (n, 2)), rng.uniform(-0.5, 0.5, n),
                              rng.uniform(-np.pi, np.pi, n)])  # fmt: skip
    to_goal = rng.uniform(0.0, 20.0, (n, 2)) - states[:, :2]
    u_nominal = 100.0 * config.a_max * to_goal / np.hypot(*to_goal.T)[:, None]
    cons, ref, lb, ub = _layer_problems(CascadedCBFShield(config), states, u_nominal)["qp1"]
    solved = []  # robots solved per round
    real = generation._clusters

    def spy(cons, rows, fresh, n):
        groups = real(cons, rows, fresh, n)
        solved.append([robots.shape[0] for _, robots in groups])
        return groups

    monkeypatch.setattr(generation, "_clusters", spy)
    ours = solve_cbf_qp(np.ones((n, 2)), ref, cons, lb, ub, "auto", config.relax_penalty)
    first = max(solved[0])
    assert first > generation.GROUP_ROBOTS and len(solved) >= 3, solved
    assert any(0 < sum(later) < first for later in solved[1:]), solved
    full = oracles.full_qp(np.ones((n, 2)), ref, cons, lb, ub, "clarabel")
    assert ours.status == full.status == "optimal"
    assert cons.residual(ours.x).min() >= -1e-6 * (1 + np.abs(cons.c).max())
    f_ours, f_full = (0.5 * np.sum((x - ref) ** 2) for x in (ours.x, full.x))
    assert abs(f_ours - f_full) <= 1e-6 * (1 + f_full)
    np.testing.assert_allclose(ours.x, full.x, atol=1e-3)


def test_rows_left_out_by_generation_do_not_cycle_in_a_jam(monkeypatch):
    """The jam of the 200-robot grid crossing (t = 8 s, the paper's PD), one cold call, with "tight" read within
    the backends' rounding (``TIGHT`` = 1e-9): rows that piqp leaves a hair from equality leave the posed set and
    fail again. A row that came back stays posed, so each layer's generation ends before ``MAX_ROUNDS`` (without
    that rule QP1 ran into it here, 34 rounds for the two layers, then solved every row at once), and the answer
    is QP1's full optimum (clarabel, every row)."""
    from benchmarks.command_scale import crossing_scene, pd
    from safe_swarm_env import dynamics
    from shields.qp import generation, layer

    config = ShieldConfig()
    states, goals = crossing_scene(200)
    loop = CascadedCBFShield(config)
    for _ in range(400):
        u, _ = loop.filter(states, pd(states, goals))
        states = dynamics.step(states, u, config.dt)
    monkeypatch.setattr(generation, "TIGHT", 1e-9)
    rounds, real_clusters, real_generate = [], generation._clusters, generation.generate

    def clusters(*args):
        rounds[-1] += 1
        return real_clusters(*args)

    def generate(*args, **kwargs):
        rounds.append(0)
        return real_generate(*args, **kwargs)

    monkeypatch.setattr(generation, "_clusters", clusters)
    monkeypatch.setattr(layer, "generate", generate)
    cold = CascadedCBFShield(dataclasses.replace(config, warm_start=False))
    u_nominal = pd(states, goals)
    _, info = cold.filter(states, u_nominal)
    assert info["qp1_status"] == info["qp2_status"] == "optimal"
    assert len(rounds) == 2 and max(rounds) < generation.MAX_ROUNDS, rounds
    cons, ref, lb, ub = _layer_problems(cold, states, u_nominal)["qp1"]  # QP1 alone, in its heading frame
    rounds.clear()
    ours = layer.solve_cbf_qp(np.ones((200, 2)), ref, cons, lb, ub, "auto", config.relax_penalty)
    assert ours.status == "optimal" and max(rounds) < generation.MAX_ROUNDS, rounds
    full = oracles.full_qp(np.ones((200, 2)), ref, cons, lb, ub, "clarabel")
    f_ours, f_full = (0.5 * np.sum((x - ref) ** 2) for x in (ours.x, full.x))
    assert abs(f_ours - f_full) <= 1e-6 * (1 + f_full)


def test_the_farkas_certificate_never_passes_a_feasible_qp_and_proves_two_pinned_robots_infeasible(rng):
    """``relaxed.certifies_infeasible``: on random QPs built around a point that meets every row inside the box it
    is False for any inputs (no certificate of infeasibility can exist); on two robots whose rows ask each for more
    than its box allows it is True from the relaxed rung's answer, and False from inputs that violate no row."""
    from shields.barriers import PairConstraints
    from shields.qp.relaxed import certifies_infeasible

    for _ in range(50):
        n, m = 20, 120
        i = rng.integers(0, n, m)
        j = np.where(rng.random(m) < 0.2, -1, (i + rng.integers(1, n, m)) % n)
        a, b = rng.normal(size=(m, 2)), rng.normal(size=(m, 2))
        lo, hi = -rng.uniform(0.2, 1.0, (n, 2)), rng.uniform(0.2, 1.0, (n, 2))
        feasible = rng.uniform(lo, hi)  # every row holds there, by the choice of c
        inner = np.einsum("md,md->m", a, feasible[i]) + np.where(j >= 0, np.einsum("md,md->m", b, feasible[j]), 0.0)
        cons = PairConstraints(i, j, a, b, -inner + rng.uniform(0.0, 0.1, m))
        for u in (rng.uniform(lo, hi), rng.normal(size=(n, 2)) * 5.0):
            assert not certifies_infeasible(cons, u, lo, hi)
    # robot 0 must accelerate by >= 2 along x, robot 1 by <= -2, each with |u| <= 1: infeasible
    cons = PairConstraints(np.array([0, 1]), np.array([-1, -1]), np.array([[1.0, 0.0], [-1.0, 0.0]]), np.zeros((2, 2)),
                           np.array([-2.0, -2.0]))  # fmt: skip
    lo, hi = -np.ones((2, 2)), np.ones((2, 2))
    assert certifies_infeasible(cons, np.array([[1.0, 0.0], [-1.0, 0.0]]), lo, hi)  # the relaxed answer: the box edge
    assert not certifies_infeasible(cons, np.array([[3.0, 0.0], [-3.0, 0.0]]), lo, hi)  # no slack, no certificate
    assert not certifies_infeasible(cons, np.array([[1.0, 0.0], [-1.0, 0.0]]), -np.full((2, 2), np.inf), hi)


@pytest.mark.parametrize("n", [100, 200])
def test_an_unsafe_start_tries_the_relaxed_rung_first_with_the_same_answer(monkeypatch, n):
    """The 0.4 m grid crowd (``benchmarks.command_scale.slow_scenes``), some barriers already below zero: each layer
    gets the same answer and status with the hint ``unsafe`` as without it. At N = 200 QP1 is infeasible, and the
    relaxed rung, tried first, certifies it: the exact rung (constraint generation) is not run for it. At N = 100
    QP1 is feasible and solved exactly all the same (the certificate cannot pass)."""
    from benchmarks.command_scale import slow_scenes
    from shields.mass_point import mass_point_problem
    from shields.qp import layer

    states, u_nominal, _, _ = slow_scenes(n)[f"{n} robots on a 0.4 m grid"]
    config = ShieldConfig(warm_start=False)
    rows = CascadedCBFShield(config)._rows(states, None)
    problem = mass_point_problem(rows, u_nominal, config, states, class_k_term(rows, states, config))
    cons, ref, lb, ub = problem.cons, problem.reference, problem.lo, problem.hi  # the shield's QP1, heading frame
    generated, real = [], layer.generate

    def spy(*args, **kwargs):
        generated.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(layer, "generate", spy)
    answers = {}
    for unsafe in (False, True):
        generated.clear()
        qp = layer.CBFQP((1.0, 1.0), "auto", config.relax_penalty, cull=True)
        answers[unsafe] = (qp.solve(cons, ref, lb, ub, unsafe=unsafe), len(generated))
    (plain, runs_plain), (hinted, runs_hinted) = answers[False], answers[True]
    assert plain.status == hinted.status == ("relaxed" if n == 200 else "optimal")
    np.testing.assert_array_equal(plain.x, hinted.x)
    assert runs_plain == 1 and runs_hinted == (0 if n == 200 else 1)
    _, info = CascadedCBFShield(config).filter(states, u_nominal)
    assert info["min_barrier"] < 0.0  # the shield passes the hint here


def test_large_qp_goes_to_the_sparse_backend_and_matches_the_full_qp(rng, monkeypatch):
    """100 robots all driven hard at the centre: QP1's first round is too large for dense daqp, so
    "auto" hands it to the sparse backend (piqp, else clarabel); the answer is the full QP's."""
    import qpsolvers

    from shields import qp
    from shields.barriers import double_integrator_constraints
    from shields.qp import generation
    from shields.qp.backends import AUTO_SPARSE_ABOVE_WARM

    n, config = 100, ShieldConfig()
    states = random_states(rng, n, side=9.0, min_gap=0.5)
    u_nominal = 20.0 * (states[:, :2].mean(0) - states[:, :2])
    rows = CascadedCBFShield(config)._rows(states, None)
    cons = double_integrator_constraints(rows, config.alpha_fn(rows.h))
    violated = int((cons.residual(u_nominal) < 0).sum())
    assert violated * 2 * n > AUTO_SPARSE_ABOVE_WARM
    used = []
    real = qpsolvers.solve_problem

    def spy(problem, solver, **kwargs):
        used.append(solver)
        return real(problem, solver=solver, **kwargs)

    monkeypatch.setattr(qpsolvers, "solve_problem", spy)
    native = generation.piqp_pairs  # piqp takes the pair rows directly, without qpsolvers

    def native_spy(*args, **kwargs):
        used.append("piqp")
        return native(*args, **kwargs)

    monkeypatch.setattr(generation, "piqp_pairs", native_spy)
    free = np.full((n, 2), np.inf)
    ours = qp.solve_cbf_qp(np.ones((n, 2)), u_nominal, cons, -free, free, "auto", config.relax_penalty)
    assert qp.LARGE_SOLVER in used
    full = oracles.full_qp(np.ones((n, 2)), u_nominal, cons, -free, free, "clarabel")
    assert ours.status == full.status == "optimal"
    assert cons.residual(ours.x).min() >= -1e-6 * (1 + np.abs(cons.c).max())
    f_ours, f_full = (0.5 * np.sum((x - u_nominal) ** 2) for x in (ours.x, full.x))
    assert abs(f_ours - f_full) <= 1e-6 * (1 + f_full)


# --- issue 14: QP1 bounded by the reachable set, per-pair interaction reach -------------------


def _reachable_qp1_reference(states, u_nominal, rows, config, solver):
    """QP1 with its reachable rectangle, posed independently in the world frame: the CBF rows and, per robot,
    -a_max <= e . u <= a_max and -w <= e_perp . u <= w, w = max(omega_max |v|, a_max); one generic solve."""
    import qpsolvers

    from shields.barriers import double_integrator_matrix

    n = states.shape[0]
    A = double_integrator_matrix(rows, n)  # (M, 2N)
    c = rows.drift + class_k_term(rows, states, config)  # the shield's own rows
    e = np.column_stack((np.cos(states[:, 3]), np.sin(states[:, 3])))
    e_perp = np.column_stack((-e[:, 1], e[:, 0]))
    width = np.maximum(config.omega_max * np.abs(states[:, 2]), config.a_max)
    box = np.zeros((4 * n, 2 * n))
    limit = np.empty(4 * n)
    for k in range(n):
        for r, (direction, half) in enumerate(((e[k], config.a_max), (e_perp[k], width[k]))):
            box[4 * k + 2 * r, 2 * k : 2 * k + 2] = direction
            box[4 * k + 2 * r + 1, 2 * k : 2 * k + 2] = -direction
            limit[4 * k + 2 * r : 4 * k + 2 * r + 2] = half
    G = np.vstack((-A, box))  # G u <= h
    h = np.concatenate((c, limit))
    return qpsolvers.solve_qp(np.eye(2 * n), -u_nominal.ravel(), G, h, solver=solver)


@pytest.mark.parametrize("n", [6, 30])
def test_reachable_qp1_equals_a_generic_solver_on_the_same_problem(rng, n):
    """The shield's QP1 (heading-frame box; N = 6: the small path's dense daqp, N = 30: constraint generation)
    equals quadprog (else clarabel) on the same QP written in the world frame with the box as rows."""
    import qpsolvers

    solver = "quadprog" if "quadprog" in qpsolvers.available_solvers else "clarabel"
    config = ShieldConfig(warm_start=False, qp1_bounds="reachable")
    shield = CascadedCBFShield(config)
    compared = bounded = 0
    for _ in range(30):
        states = random_states(rng, n, side=0.35 * np.sqrt(n) + 0.5, min_gap=0.35)
        u_nominal = 4.0 * (states[:, :2].mean(0) - states[:, :2])  # up to several a_max: the box binds
        _, info = shield.filter(states, u_nominal)
        if info["qp1_status"] != "optimal":
            continue
        x = _reachable_qp1_reference(states, u_nominal, shield._rows(states, None), config, solver)
        if x is None:
            continue
        np.testing.assert_allclose(info["u_qp1"].ravel(), x, atol=1e-4)
        y = np.abs(np.column_stack([np.einsum("ij,ij->i", info["u_qp1"], d) for d in (
            np.column_stack((np.cos(states[:, 3]), np.sin(states[:, 3]))),
            np.column_stack((-np.sin(states[:, 3]), np.cos(states[:, 3]))),
        )]))  # fmt: skip
        assert (y[:, 0] <= config.a_max + 1e-6).all()
        bounded += bool(np.isclose(y[:, 0], config.a_max).any())
        compared += 1
    assert compared >= 10 and bounded >= 5, (compared, bounded)


def test_qp1_bounds_none_is_the_papers_unbounded_qp1():
    """qp1_bounds="none": QP1 is (16) as printed, no bound, so a 10 a_max command passes it unchanged; the
    reachable QP1 clips it into the robot's rectangle (a_max along its heading)."""
    states = np.array([[0.0, 0.0, 0.0, 0.0], [5.0, 5.0, 0.0, 0.0]])
    u_nominal = np.array([[-10.0, 0.0], [10.0, 0.0]])  # apart: no row binds
    _, paper = CascadedCBFShield(ShieldConfig(qp1_bounds="none")).filter(states, u_nominal)
    np.testing.assert_array_equal(paper["u_qp1"], u_nominal)
    _, bounded = CascadedCBFShield(ShieldConfig(qp1_bounds="reachable")).filter(states, u_nominal)
    np.testing.assert_allclose(bounded["u_qp1"], [[-1.0, 0.0], [1.0, 0.0]])
    with pytest.raises(ValueError, match="qp1_bounds"):
        ShieldConfig(qp1_bounds="box")


def test_pairs_beyond_their_reach_hold_for_every_admissible_input(rng):
    """A pair farther apart than rho_i + rho_j (``interaction_reach``) gives a row that holds for every input in
    QP2's box and in QP1's reachable rectangle (exact worst case over the box, ``unicycle.redundant``); some
    pairs are that far, so the test sees dropped rows."""
    from shields.barriers import unicycle_constraints
    from shields.mass_point import mass_point_problem
    from shields.qp import redundant

    dropped = 0
    for alpha, p in ((1.0, 1), (0.5, 3)):
        config = ShieldConfig(alpha=alpha, alpha_exponent=p, qp1_bounds="reachable")
        shield = CascadedCBFShield(config)
        for _ in range(5):
            states = random_states(rng, 120, side=6.0)
            states[:, 2] *= rng.choice([0.0, 0.1, 1.0], 120)  # robots at rest, slow and at speed together
            i, j = np.triu_indices(120, k=1)
            p_, v_ = cartesian(states)
            rows = headway_rows(p_, v_, i, j, None, config.safe_distance, config.headway)
            reach = shield.interaction_reach(states)
            far = np.hypot(*(states[i, :2] - states[j, :2]).T) > reach[i] + reach[j]
            lo, hi = input_bounds(states, config)
            alpha_h = class_k_term(rows, states, config)  # the shield's own (sampled-data) rows
            assert redundant(unicycle_constraints(rows, states, alpha_h), lo, hi)[far].all()
            qp1 = mass_point_problem(rows, np.zeros((120, 2)), config, states, alpha_h)
            assert redundant(qp1.cons, qp1.lo, qp1.hi)[far].all()
            dropped += int(far.sum())
            # the shield's own rows keep every pair within reach
            built = shield._rows(states, None)
            kept = set(zip(built.i.tolist(), built.j.tolist(), strict=True))
            assert all((a, b) in kept for a, b in zip(i[~far].tolist(), j[~far].tolist(), strict=True))
    assert dropped > 1000


def test_reach_pairs_are_exactly_the_pairs_within_each_others_reach(rng):
    """``neighbours.reach_pairs`` (a compiled grid of cells) returns every pair i < j with |p_i - p_j| <= min(rho_i +
    rho_j, cap) and no other, never across stacked swarms, on clustered, spread-out (the k-d tree fallback) and
    coincident robots, each pair once; checked by brute force."""
    from shields.neighbours import reach_pairs

    def brute(positions, reach, cap, n_swarms):
        n = positions.shape[0] // n_swarms
        i, j = np.triu_indices(n, k=1)
        i, j = (np.concatenate([x + s * n for s in range(n_swarms)]) for x in (i, j))
        d = np.hypot(*(positions[i] - positions[j]).T)
        keep = d <= np.minimum(reach[i] + reach[j], cap)
        return set(zip(i[keep].tolist(), j[keep].tolist(), strict=True))

    scenes = []
    for _ in range(3):
        scenes.append(rng.uniform(-6.0, 6.0, (150, 2)))  # clustered: many pairs
    scenes.append(np.vstack([rng.uniform(-1.0, 1.0, (60, 2)), rng.uniform(-1.0, 1.0, (60, 2)) + 1e7]))  # spread out
    scenes.append(np.zeros((40, 2)))  # coincident
    scenes.append(np.repeat(rng.uniform(-2.0, 2.0, (30, 2)), 3, axis=0))  # coincident triples
    for positions in scenes:
        reach = rng.uniform(0.15, 3.0, positions.shape[0])
        for cap in (np.inf, 2.0):
            for n_swarms in (1, 2) if positions.shape[0] % 2 == 0 else (1,):
                i, j = reach_pairs(positions, reach, cap, n_swarms)
                found = list(zip(i.tolist(), j.tolist(), strict=True))
                assert len(found) == len(set(found)) and all(a < b for a, b in found)
                assert set(found) == brute(positions, reach, cap, n_swarms)
    assert reach_pairs(np.zeros((1, 2)), np.ones(1))[0].shape == (0,)


def test_near_obstacles_are_exactly_the_obstacles_within_each_robots_reach(rng):
    """``neighbours.near_obstacles`` (a compiled grid of cells over the robots) returns every (robot, obstacle) pair
    with |p_i - o_k| <= rho_i + r_k and no other, sorted by robot then obstacle (the full layout's order), on dense
    fields, obstacles far outside the swarm, coincident obstacles and robots, zero radii, and spread-out swarms
    (the k-d tree fallback); checked by brute force."""
    from shields.neighbours import near_obstacles

    def brute(positions, obstacles, reach):
        d = np.hypot(*(positions[:, None, :] - obstacles[None, :, :2]).transpose(2, 0, 1))
        return np.nonzero(d <= reach[:, None] + obstacles[None, :, 2])  # row-major: robot, then obstacle

    scenes = []
    for spread in (3.0, 8.0, 40.0):  # obstacles among the robots, around them, mostly far outside
        scenes.append((rng.uniform(-5.0, 5.0, (120, 2)), rng.uniform(-spread, spread, (500, 2))))
    scenes.append((np.zeros((20, 2)), np.repeat(rng.uniform(-1.0, 1.0, (40, 2)), 3, axis=0)))  # coincident
    spread_out = np.vstack([rng.uniform(-1, 1, (30, 2)), rng.uniform(-1, 1, (30, 2)) + 1e7])
    scenes.append((spread_out, rng.uniform(-2.0, 2.0, (50, 2))))
    for positions, centres in scenes:
        for radii in (rng.uniform(0.0, 0.3, centres.shape[0]), np.zeros(centres.shape[0])):
            obstacles = np.column_stack([centres, radii])
            reach = rng.uniform(0.0, 2.5, positions.shape[0])
            states = np.column_stack([positions, np.zeros((positions.shape[0], 2))])
            robot, obstacle = near_obstacles(states, obstacles, reach)
            expected = brute(positions, obstacles, reach)
            np.testing.assert_array_equal(robot, expected[0])
            np.testing.assert_array_equal(obstacle, expected[1])
    empty = near_obstacles(np.zeros((3, 4)), np.zeros((0, 3)), np.ones(3))
    assert empty[0].shape == empty[1].shape == (0,)


def test_obstacles_beyond_their_reach_hold_for_every_admissible_input(rng, monkeypatch):
    """With many obstacles only those within rho_i + r of robot i get rows (``near_obstacles``); every (robot, obstacle)
    row left out holds for every input in QP2's box and QP1's rectangle, and the filter's answer is that of the
    full set of rows."""
    from shields import neighbours
    from shields.barriers import unicycle_constraints
    from shields.mass_point import mass_point_problem
    from shields.neighbours import near_obstacles
    from shields.qp import redundant

    config = ShieldConfig(warm_start=False, qp1_bounds="reachable")
    shield = CascadedCBFShield(config)
    states = random_states(rng, 80, side=5.0, min_gap=0.4)
    states[:, 2] *= 0.5
    obstacles = np.column_stack([rng.uniform(-7.0, 7.0, (400, 2)), rng.uniform(0.0, 0.1, 400)])
    gap = np.hypot(*(states[None, :, :2] - obstacles[:, None, :2]).transpose(2, 0, 1)) - obstacles[:, 2:3]
    obstacles = obstacles[gap.min(axis=1) > 0.3]
    m = obstacles.shape[0]
    robot, obstacle = near_obstacles(states, obstacles, shield.interaction_reach(states))
    kept = np.zeros((80, m), dtype=bool)
    kept[robot, obstacle] = True
    assert 0 < kept.sum() < kept.size // 4
    p, v = cartesian(states)
    none = np.zeros(0, dtype=int)
    rows = headway_rows(p, v, none, none, obstacles, config.safe_distance, config.headway)  # robot-major
    far = ~kept.ravel()
    lo, hi = input_bounds(states, config)
    alpha_h = class_k_term(rows, states, config)  # the shield's own (sampled-data) rows
    assert redundant(unicycle_constraints(rows, states, alpha_h), lo, hi)[far].all()
    qp1 = mass_point_problem(rows, np.zeros((80, 2)), config, states, alpha_h)
    assert redundant(qp1.cons, qp1.lo, qp1.hi)[far].all()
    u_nominal = 3.0 * rng.uniform(-1.0, 1.0, (80, 2))
    u, info = shield.filter(states, u_nominal, obstacles)
    assert len(info["barrier_values"]) < len(shield._rows(states, None)) + 80 * m
    monkeypatch.setattr(neighbours, "OBSTACLE_TREE_FROM", 10**9)  # no k-d tree: every robot x every obstacle
    full = CascadedCBFShield(dataclasses.replace(config, dense_below=10**6))  # and every pair
    u_full, info_full = full.filter(states, u_nominal, obstacles)
    assert len(info_full["barrier_values"]) == 80 * 79 // 2 + 80 * m
    assert info["qp2_status"] == info_full["qp2_status"] == "optimal"
    np.testing.assert_allclose(u, u_full, atol=1e-5)


def test_coincident_crowd_relaxes_instead_of_braking():
    """A crowd on one point poses infeasible QPs (every pair row asks for the same separation); the relaxed rung
    is always feasible, so each layer ends "relaxed" (slack reported), never "failed" with braking."""
    rng = np.random.default_rng(7)
    n = 120
    states = np.column_stack([np.zeros((n, 3)), rng.uniform(-np.pi, np.pi, n)])
    u_nominal = rng.uniform(-5.0, 5.0, (n, 2)) - 1.5 * states[:, :2]
    config = ShieldConfig(warm_start=False)
    for bounds in ("reachable", "none"):
        u, info = CascadedCBFShield(dataclasses.replace(config, qp1_bounds=bounds)).filter(states, u_nominal)
        assert info["qp2_status"] == "relaxed" and not info["braking_fallback"], bounds
        assert info["qp1_status"] in ("optimal", "relaxed") and np.isfinite(info["qp2_slack"]), bounds
        lo, hi = input_bounds(states, config)
        assert np.isfinite(u).all() and (u >= lo - 1e-9).all() and (u <= hi + 1e-9).all()


def _unsafe_tight_grid(n: int = 200):
    """Issue 14's unsafe slow scene: n robots on a 0.4 m grid at speeds of up to 0.5 m/s, each sent by the
    unbounded PD towards a random goal; (states, u_nominal)."""
    rng = np.random.default_rng(0)
    heading = rng.uniform(-np.pi, np.pi, n)
    goals = rng.uniform(-5.0, 5.0, (n, 2))
    side = int(np.ceil(np.sqrt(n)))
    cells = np.stack(np.meshgrid(np.arange(side), np.arange(side)), axis=-1).reshape(-1, 2)[:n] * 0.4
    states = np.column_stack([cells - cells.mean(axis=0), rng.uniform(-0.5, 0.5, n), heading])
    velocity = states[:, 2:3] * np.column_stack([np.cos(heading), np.sin(heading)])
    return states, goals - states[:, :2] - 1.5 * velocity


def test_unsafe_tight_grid_relaxes_instead_of_braking():
    """200 robots on a 0.4 m grid at speeds of up to 0.5 m/s, each sent by the unbounded PD to a random goal:
    QP1 and QP2 are infeasible (QP1's relaxed QP goes to the interior-point solver: thousands of its rows violated
    at the clipped reference); the answer is the relaxed QPs', never the braking rung (issue 14's slow scene)."""
    states, u_nominal = _unsafe_tight_grid()
    config = ShieldConfig(warm_start=False)
    u, info = CascadedCBFShield(config).filter(states, u_nominal)
    assert info["qp2_status"] == "relaxed" and not info["braking_fallback"]
    assert np.isfinite(info["qp2_slack"])
    lo, hi = input_bounds(states, config)
    assert np.isfinite(u).all() and (u >= lo - 1e-9).all() and (u <= hi + 1e-9).all()


@pytest.mark.parametrize("crowd", ["overlapping", "half coincident"])
def test_overlapping_crowds_relax_instead_of_braking(crowd):
    """100 robots dropped at random into a 2.5 m square (some pairs a few micrometres apart, rows of c ~ -1e6 from
    the drift's 1/|dp|), or half of them on one point, at speeds up to 1 m/s, each sent by the unbounded PD to a
    random goal. Before the relaxed rung tempered such rows (``qp.layer.tempered``), the half-coincident crowd ended
    a layer "failed" (finite Newton ran its 400 steps without converging); now both layers end "relaxed"."""
    rng = np.random.default_rng(1)
    n = 100
    if crowd == "overlapping":
        positions = rng.uniform(-1.25, 1.25, (n, 2))
    else:
        positions = np.vstack([np.zeros((n // 2, 2)), rng.uniform(-2.0, 2.0, (n - n // 2, 2))])
    states = np.column_stack([positions, rng.uniform(-1.0, 1.0, n), rng.uniform(-np.pi, np.pi, n)])
    velocity = states[:, 2:3] * np.column_stack([np.cos(states[:, 3]), np.sin(states[:, 3])])
    u_nominal = rng.uniform(-5.0, 5.0, (n, 2)) - states[:, :2] - 1.5 * velocity
    config = ShieldConfig(warm_start=False)
    u, info = CascadedCBFShield(config).filter(states, u_nominal)
    assert info["qp1_status"] == info["qp2_status"] == "relaxed" and not info["braking_fallback"]
    assert np.isfinite(info["qp2_slack"])
    lo, hi = input_bounds(states, config)
    assert np.isfinite(u).all() and (u >= lo - 1e-9).all() and (u <= hi + 1e-9).all()


def test_tempered_rows_keep_every_rows_sign():
    """``tempered`` scales a row by a positive factor only where |c| exceeds TEMPER_ABOVE (1 + its half-range over
    the box): the sign of every row at every input in the box (so the QP's feasible set) is unchanged."""
    from shields.barriers import PairConstraints
    from shields.qp.layer import TEMPER_ABOVE, row_range, tempered

    rng = np.random.default_rng(4)
    n, m = 20, 300
    i = rng.integers(0, n, m)
    j = np.where(rng.random(m) < 0.2, -1, (i + rng.integers(1, n, m)) % n)
    c = rng.normal(0.0, 1.0, m) * np.where(rng.random(m) < 0.2, 1e6, 1.0)
    cons = PairConstraints(i, j, rng.normal(size=(m, 2)), rng.normal(size=(m, 2)), c)
    lo, hi = -rng.uniform(0.5, 2.0, (n, 2)), rng.uniform(0.5, 2.0, (n, 2))
    rows, count = tempered(cons, lo, hi)
    low, high = row_range(cons.i, cons.j, cons.a, cons.b, cons.c, lo, hi)
    large = np.abs(c) > TEMPER_ABOVE * (1.0 + 0.5 * (high - low))
    assert count == large.sum() > 0
    np.testing.assert_array_equal(rows.c[~large], c[~large])
    for _ in range(50):
        u = rng.uniform(lo, hi)
        np.testing.assert_array_equal(rows.residual(u) >= 0.0, cons.residual(u) >= 0.0)
    assert np.all(np.abs(rows.c) <= TEMPER_ABOVE * (1.0 + 0.5 * (high - low)) * (1 + 1e-12))
    unbounded = tempered(cons, np.full((n, 2), -np.inf), np.full((n, 2), np.inf))
    assert unbounded[0] is cons and unbounded[1] == 0


def test_relaxed_rung_equals_the_slack_qp_of_a_generic_solver(rng):
    """The three solvers of the generic path's relaxed rung, ``qp.relaxed_newton`` (over the inputs only),
    ``relaxed.relaxed_generation`` (constraint generation over the slack QP, sparse backend) and
    ``interior.relaxed_interior`` (interior point on the inputs), give the optimum of the relaxed QP with one
    slack per row, solved by quadprog (else clarabel), on infeasible QP1s (boxed and unbounded) and QP2s."""
    import qpsolvers

    from shields import qp
    from shields.barriers import unicycle_constraints
    from shields.mass_point import mass_point_problem
    from shields.qp.backends import solve_matrix
    from shields.qp.interior import relaxed_interior
    from shields.qp.relaxed import relaxed_generation

    solver = "quadprog" if "quadprog" in qpsolvers.available_solvers else "clarabel"
    boxed = ShieldConfig(qp1_bounds="reachable")  # its QP1s in the heading frame, with the box
    shield = CascadedCBFShield(boxed)
    for k in range(6):
        n = 25
        states = np.column_stack([rng.normal(0.0, 0.02, (n, 2)), rng.uniform(-0.3, 0.3, n), rng.uniform(-3, 3, n)])
        u_nominal = rng.uniform(-3.0, 3.0, (n, 2))
        rows = shield._rows(states, None)
        config = boxed if k < 4 else dataclasses.replace(boxed, qp1_bounds="none")  # k = 4, 5: no box at all
        if k % 2 or k >= 4:
            problem = mass_point_problem(rows, u_nominal, config, states)
            cons, ref, lo, hi, w = problem.cons, problem.reference, problem.lo, problem.hi, np.ones((n, 2))
        else:
            cons = unicycle_constraints(rows, states, config.alpha_fn(rows.h))
            (lo, hi), ref, w = input_bounds(states, config), u_nominal, np.ones((n, 2))
        ours = qp.relaxed_newton(cons, w, ref, lo, hi, config.relax_penalty)
        assert ours is not None
        A = cons.dense(n_robots=n)
        theirs = solve_matrix(A, cons.c, w.ravel(), ref.ravel(), lo.ravel(), hi.ravel(), solver, config.relax_penalty)
        assert theirs is not None

        def cost(x, w=w, ref=ref, A=A, c=cons.c, rho=config.relax_penalty):
            return 0.5 * np.sum(w.ravel() * (x - ref.ravel()) ** 2) + 0.5 * rho * np.sum(
                np.minimum(0.0, A @ x + c) ** 2
            )

        assert cons.residual(np.clip(ref, lo, hi)).min() < -0.1  # infeasible enough to need slack
        assert cost(ours.ravel()) <= cost(theirs) * (1 + 1e-7) + 1e-9
        np.testing.assert_allclose(ours.ravel(), theirs, atol=1e-4)
        generated = relaxed_generation(cons, w, ref, lo, hi, config.relax_penalty)
        assert generated is not None
        assert cost(generated.ravel()) <= cost(theirs) * (1 + 1e-7) + 1e-9
        np.testing.assert_allclose(generated.ravel(), theirs, atol=1e-4)
        interior = relaxed_interior(cons, w, ref, lo, hi, config.relax_penalty)
        assert interior is not None and (interior >= lo).all() and (interior <= hi).all()
        assert cost(interior.ravel()) <= cost(theirs) * (1 + 1e-7) + 1e-9
        np.testing.assert_allclose(interior.ravel(), theirs, atol=1e-4)


def test_relaxed_rung_takes_only_the_rows_that_may_bind_when_the_cull_keeps_them_all(monkeypatch):
    """When most rows may bind, ``cull`` hands every row on uncopied (``CULL_COMPACT_BELOW``); the relaxed rung, which
    takes every row at once, still gets only those that may bind. On the unsafe 0.4 m grid of issue 14 (200 robots,
    both layers relaxed) the relaxed rung's rows are then exactly the copied cull's, and so is the answer."""
    from shields.qp import layer
    from shields.qp.layer import row_range

    states, u_nominal = _unsafe_tight_grid()
    seen, culled = [], []
    real_relaxed, real_cull = layer.relaxed_large, layer.cull

    def spy_cull(cons, lo, hi):
        out = real_cull(cons, lo, hi)
        low, _ = row_range(cons.i, cons.j, cons.a, cons.b, cons.c, lo, hi)
        culled.append((int((low < 0.0).sum()), cons.c.shape[0], out[3] is None))
        return out

    monkeypatch.setattr(
        layer, "relaxed_large", lambda rows, *a, **k: seen.append(rows.c.shape[0]) or real_relaxed(rows, *a, **k)
    )
    monkeypatch.setattr(layer, "cull", spy_cull)
    config = ShieldConfig(warm_start=False)
    u, info = CascadedCBFShield(config).filter(states, u_nominal)
    assert info["qp1_status"] == info["qp2_status"] == "relaxed"
    uncopied = [(bind, total) for bind, total, whole in culled if whole and bind < total]
    assert uncopied  # some layer's cull kept every row although some hold on the whole box
    assert seen == [bind for bind, _, _ in culled]  # the relaxed rung got exactly the rows that may bind
    monkeypatch.setattr(layer, "CULL_COMPACT_BELOW", 1.01)  # always copy: the rows the relaxed rung got before
    seen.clear()
    culled.clear()
    u_copied, _ = CascadedCBFShield(config).filter(states, u_nominal)
    assert seen == [bind for bind, _, _ in culled]
    np.testing.assert_allclose(u, u_copied, atol=1e-9)


def test_newton_first_steps_give_up_instead_of_calling_a_backend(rng, monkeypatch):
    """The finite Newton steps tried first (``fallback=False``) fail the call as soon as a box QP is not solved by
    the active-set method, never handing it to daqp or piqp (a 200-robot crowd half on one point spent 54 ms there
    before the interior-point solver took it); with the fallback, the same steps reach the relaxed optimum."""
    from shields.barriers import unicycle_constraints
    from shields.qp import relaxed
    from shields.qp.interior import relaxed_interior

    config = ShieldConfig()
    shield = CascadedCBFShield(config)
    n = 25
    states = np.column_stack([rng.normal(0.0, 0.02, (n, 2)), rng.uniform(-0.3, 0.3, n), rng.uniform(-3, 3, n)])
    u_nominal = rng.uniform(-3.0, 3.0, (n, 2))
    rows = shield._rows(states, None)
    cons = unicycle_constraints(rows, states, config.alpha_fn(rows.h))
    (lo, hi), w = input_bounds(states, config), np.ones((n, 2))
    assert cons.residual(np.clip(u_nominal, lo, hi)).min() < -0.1  # the relaxed rung has work to do
    expected = relaxed_interior(cons, w, u_nominal, lo, hi, config.relax_penalty)
    assert expected is not None
    calls = []
    real = relaxed._box_qp
    monkeypatch.setattr(relaxed, "_box_qp", lambda *args: calls.append(1) or real(*args))
    monkeypatch.setattr(relaxed, "BOX_ACTIVE_SET_ITERATIONS", 0)  # the active-set method never converges
    assert relaxed.relaxed_newton(cons, w, u_nominal, lo, hi, config.relax_penalty, fallback=False) is None
    assert not calls
    found = relaxed.relaxed_newton(cons, w, u_nominal, lo, hi, config.relax_penalty)
    assert calls and found is not None
    np.testing.assert_allclose(found, expected, atol=1e-4)


@pytest.mark.parametrize("mode", ["cascaded", "fl_qp2"])
def test_answer_bounded_reach_gives_the_box_reach_answer(rng, monkeypatch, mode):
    """Rows posed within each robot's expected-acceleration reach (the last answer's, ``REACH_GROWTH``) give, call
    after call in a closed loop, the answer of a shield that poses every row within the box's reach, with fewer
    rows; commands that jump (the expectation too small) take the check of the added rows or another run of the
    cascade and still give it, and every row within the box's reach holds at the answer."""
    from safe_swarm_env.dynamics import step
    from shields import cascade
    from shields.barriers import double_integrator_constraints, unicycle_constraints

    config = ShieldConfig(mode=mode)
    ours, boxed = CascadedCBFShield(config), CascadedCBFShield(config)
    monkeypatch.setattr(boxed, "_reach_guess", lambda *args: None)  # the box's reach for every robot
    checks = []
    real = cascade.CascadedCBFShield._violated

    def spy(self, *args):
        checks.append(real(self, *args))
        return checks[-1]

    monkeypatch.setattr(cascade.CascadedCBFShield, "_violated", spy)
    n = 120
    grid = np.stack(np.meshgrid(np.arange(12.0), np.arange(10.0)), axis=-1).reshape(-1, 2) * 0.8
    grid += rng.uniform(-0.1, 0.1, grid.shape) - grid.mean(axis=0)
    states = np.column_stack([grid, np.zeros(n), rng.uniform(-np.pi, np.pi, n)])
    goals = -states[:, :2]
    fewer, passes = 0, []
    for k in range(70):
        u_nominal = (goals - states[:, :2]) - 1.5 * cartesian(states)[1]
        if k % 20 == 19:  # a jump: hard sideways commands the last answers did not announce
            u_nominal = u_nominal + 6.0 * rng.normal(size=(n, 2))
        u, info = ours.filter(states, u_nominal)
        u_box, info_box = boxed.filter(states, u_nominal)
        assert (info["qp1_status"], info["qp2_status"]) == (info_box["qp1_status"], info_box["qp2_status"])
        # the same QPs' optimum, each solved to the sparse interior-point backend's accuracy on the large
        # clusters (piqp: 1e-5-5e-4 from an active-set solver's answer; README "Which QP backend")
        np.testing.assert_allclose(u, u_box, atol=1e-4)
        np.testing.assert_allclose(info["u_qp1"], info_box["u_qp1"], atol=1e-4)
        assert len(info["barrier_values"]) <= len(info_box["barrier_values"])
        fewer += len(info["barrier_values"]) < len(info_box["barrier_values"])
        passes.append(info["reach_passes"])
        rows = boxed._rows(states, None)  # every row within the box's reach holds at the answer
        alpha_h = class_k_term(rows, states, config)
        layers = {"qp2": (unicycle_constraints(rows, states, alpha_h), u)}
        if mode == "cascaded":
            layers["qp1"] = (double_integrator_constraints(rows, alpha_h), info["u_qp1"])
        for layer, (cons, x) in layers.items():
            if info[f"{layer}_status"] == "optimal":
                assert (cons.residual(x) >= -1e-6 * (1 + np.abs(cons.c))).all(), layer
        states = step(states, u_box, config.dt)
    assert fewer >= 50, fewer
    assert checks or max(passes) > 1  # the jumps took the enlargement path
    ours.reset()
    assert ours._accel is None
    unbounded = CascadedCBFShield(ShieldConfig(qp1_bounds="none"))  # its QP1 may leave the box: the box's reach
    assert unbounded._reach_guess(states, np.zeros((n, 2))) is None


def test_a_too_small_expected_acceleration_is_corrected_to_the_box_reach_answer(rng, monkeypatch):
    """Two lanes of robots 8 m apart driving side by side at v_max, each lane commanded hard towards the other: the
    rows between the lanes bind, though the lanes are beyond the reach of a robot expected at the smallest
    acceleration (a robot at rest's box). With every robot expected there, the first answer leaves its bounds, the
    enlarged rows fail at it and the cascade runs again: the answer is the box-reach shield's; the first run's
    (the expected reach alone) is not."""
    config = ShieldConfig()
    small = np.hypot(config.a_max, config.a_max)
    ours, boxed = CascadedCBFShield(config), CascadedCBFShield(config)
    monkeypatch.setattr(ours, "_reach_guess", lambda states, *args: np.full(states.shape[0], small))
    monkeypatch.setattr(boxed, "_reach_guess", lambda *args: None)
    n = 80
    for gap in (7.0, 8.0, 9.0):
        x = np.tile(np.arange(n // 2, dtype=float), 2) + rng.uniform(-0.05, 0.05, n)
        y = np.repeat([0.0, gap], n // 2) + rng.uniform(-0.05, 0.05, n)
        states = np.column_stack([x, y, np.full(n, config.v_max), rng.uniform(-0.05, 0.05, n)])
        u_nominal = np.column_stack([np.zeros(n), np.repeat([30.0, -30.0], n // 2)]) * config.a_max
        u, info = ours.filter(states, u_nominal)
        u_box, info_box = boxed.filter(states, u_nominal)
        assert info["qp1_status"] == info_box["qp1_status"] == "optimal"
        assert info["qp2_status"] == info_box["qp2_status"] == "optimal"
        assert info["reach_passes"] >= 2
        np.testing.assert_allclose(u, u_box, atol=1e-5)
        np.testing.assert_allclose(info["u_qp1"], info_box["u_qp1"], atol=1e-5)
        rows = ours._rows(states, None, reach=interaction_reach(states, config, np.full(n, small)))
        first, _ = ours._cascade(states, u_nominal, rows, 0.0, Centralized(config, warm_start=False))
        assert np.abs(first - u_box).max() > 1e-2  # some row between the lanes binds


def test_a_relaxed_answer_stands_when_the_added_rows_hold(rng, monkeypatch):
    """An overlapping crowd of 100 robots at speed with no command: both layers are infeasible and relaxed, the
    answers leave the expected accelerations, and the added rows hold at the answer while the layers' own rows
    keep their slack. The answer stands (one run of the cascade, not another on the wider rows) and is the
    box-reach shield's relaxed answer (to the interior-point solver's accuracy)."""
    config = ShieldConfig(warm_start=False)
    ours, boxed = CascadedCBFShield(config), CascadedCBFShield(config)
    monkeypatch.setattr(boxed, "_reach_guess", lambda *args: None)
    n = 100
    states = np.column_stack([rng.uniform(-1.5, 1.5, (n, 2)), rng.uniform(-1.0, 1.0, n), rng.uniform(-3, 3, n)])
    u_nominal = np.zeros((n, 2))
    u, info = ours.filter(states, u_nominal)
    u_box, info_box = boxed.filter(states, u_nominal)
    assert info["qp2_status"] == info_box["qp2_status"] == "relaxed"
    assert info["qp1_status"] == info_box["qp1_status"]
    assert info["reach_passes"] == 1
    guess = np.full(n, np.hypot(config.a_max, config.a_max))
    assert (answer_acceleration(states, info["u_qp1"], u) > guess).any()  # the check really ran
    np.testing.assert_allclose(u, u_box, atol=2e-3)


@pytest.mark.parametrize("n", [3, 40])  # 3 robots: the dense path (< 64 rows); 40: constraint generation
def test_a_layer_without_relax_fails_an_infeasible_qp_and_solves_a_feasible_one_as_before(n, monkeypatch):
    """``CBFQP.solve(..., relax=False)`` stops after the exact rung: an infeasible QP (overlapping robots at rest) gives
    "failed" with no input and never reaches a relaxed solver; a feasible QP gives the same optimum as with the
    relaxed rung allowed."""
    from shields import qp
    from shields.barriers import unicycle_constraints
    from shields.qp import layer

    config = ShieldConfig()
    shield = CascadedCBFShield(config)
    rng = np.random.default_rng(3)
    crowd = np.column_stack([rng.normal(0.0, 0.05, (n, 2)), np.zeros(n), rng.uniform(-3, 3, n)])  # overlapping, at rest
    side = int(np.ceil(np.sqrt(n)))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n] * 0.5
    spread = np.column_stack([grid, rng.uniform(-0.5, 0.5, n), rng.uniform(-3, 3, n)])
    for states, feasible in ((crowd, False), (spread, True)):
        rows = shield._rows(states, None)
        cons = unicycle_constraints(rows, states, config.alpha_fn(rows.h))
        assert cons.c.shape[0] >= (64 if n == 40 else 1)
        lo, hi = input_bounds(states, config)
        reference = rng.uniform(-3.0, 3.0, (n, 2))
        if feasible:
            with_relax = qp.CBFQP(config.H, "auto", config.relax_penalty).solve(cons, reference, lo, hi)
            exact = qp.CBFQP(config.H, "auto", config.relax_penalty).solve(cons, reference, lo, hi, relax=False)
            assert with_relax.status == exact.status == "optimal"
            np.testing.assert_array_equal(exact.x, with_relax.x)
            continue
        with monkeypatch.context() as patch:
            patch.setattr(layer, "relaxed_large", lambda *a, **k: pytest.fail("relaxed rung reached"))
            patch.setattr(layer, "solve_matrix", _refuse_relaxed(layer.solve_matrix))
            result = qp.CBFQP(config.H, "auto", config.relax_penalty).solve(cons, reference, lo, hi, relax=False)
        assert result.status == "failed" and result.x is None
        relaxed = qp.CBFQP(config.H, "auto", config.relax_penalty).solve(cons, reference, lo, hi)
        assert relaxed.status == "relaxed" and np.isfinite(relaxed.x).all()


def _refuse_relaxed(solve_matrix):
    """``solve_matrix`` that fails the test when called with a penalty (the dense path's relaxed rung)."""

    def exact_only(*args):
        if len(args) > 7 and args[7] is not None:
            pytest.fail("relaxed rung reached")
        return solve_matrix(*args)

    return exact_only
