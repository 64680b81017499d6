"""A seeded slice of the safety campaigns (the full ones: examples/stress_campaign.py, disturbance_sweep.py),
solver faults inside the loop, and the bad-input rows the README lists that other test files do not cover."""

import time

import numpy as np
import pytest

import safe_swarm_env
from evaluation import campaigns
from evaluation.campaigns import (
    COMMANDS,
    adversarial_command,
    episode_generators,
    perturbation_row,
    perturbed_rollout,
    random_safe_scene,
    stress_campaign,
    unsafe_start,
)
from evaluation.rollout import rollout
from shields import BARRIER_TOLERANCE, DISTANCE_TOLERANCE, CascadedCBFShield, ShieldConfig
from shields.barriers import cartesian, headway_rows, unicycle_matrix
from shields.unicycle import input_bounds

# --- the stress campaign, a short slice ------------------------------------------------------


@pytest.fixture(scope="module")
def stress_slice():
    # one episode of every command family; 2-30 robots and 0-6 obstacles drawn per episode
    return stress_campaign(len(COMMANDS), root=2024, seconds=4.0)


def test_stress_slice_keeps_robots_apart_within_limits(stress_slice):
    assert {r.command for r in stress_slice} == set(COMMANDS)
    for r in stress_slice:
        assert r.exception == "" and not r.nonfinite, r
        assert r.start_min_barrier > 0  # started inside the safe set
        assert r.min_distance_margin >= -DISTANCE_TOLERANCE, r
        assert r.min_clearance >= -DISTANCE_TOLERANCE, r
        assert r.min_barrier >= -BARRIER_TOLERANCE and r.intersample_min_barrier >= -BARRIER_TOLERANCE, r
        assert r.limit_violations == 0, r
    assert max(r.n_agents for r in stress_slice) >= 10  # the slice is not only tiny swarms


def test_sampled_barrier_respects_the_discrete_time_bound(stress_slice):
    """With QP2 exact every step, h_k >= -M T_s / (2 alpha) (campaigns module docstring)."""
    for r in stress_slice:
        if r.fallback_steps == 0:
            assert r.min_barrier >= r.slack_bound - 1e-9, r


def test_campaign_episode_is_the_same_whatever_the_slice():
    alone = stress_campaign(1, root=2024, offset=3, seconds=0.5)[0]
    within = stress_campaign(4, root=2024, seconds=0.5)[3]
    assert alone.n_agents == within.n_agents and alone.min_barrier == within.min_barrier


def test_perturbed_loop_equals_rollout_when_unperturbed():
    """The second closed loop (for lag and noise) is the rollout loop when nothing perturbs it."""
    config = ShieldConfig()
    rng = episode_generators(5, 1)[0]
    scenario = random_safe_scene(rng, 7, 2, config)
    policy = adversarial_command("centroid", scenario, rng, 3.0, config.dt)
    traj = rollout(scenario, policy, config, "cascaded", 150)
    run = perturbed_rollout(scenario, policy, config, 150)
    np.testing.assert_array_equal(run.min_distance, traj.min_distance)
    np.testing.assert_array_equal(run.min_barrier, traj.barriers.min(axis=1))
    assert run.qp2_status == traj.qp2_status


# --- starting unsafe ---------------------------------------------------------------------------


RECOVERY_BOUND = 6.0  # [s] stated bound for the packed overlapping starts (worst measured: README)


@pytest.mark.parametrize(("case", "seed"), [("fig2", 0), ("overlap", 1), ("overlap_pushed", 0), ("coincident", 2)])
def test_unsafe_starts_are_pushed_back_out(case, seed):
    row = unsafe_start(case, seed, seconds=8.0)
    assert row.initial_min_barrier < -0.04 and row.finite
    assert row.recovery_time <= (3.5 if case == "fig2" else RECOVERY_BOUND), row


def test_braking_cbf_cannot_recover_from_inside():
    """The paper's point about h^I (12): undefined inside, its QP stays infeasible (relaxed) there."""
    row = unsafe_start("fig2", 0, barrier="braking", seconds=6.0)
    assert row.recovery_time == float("inf") and row.qp2_relaxed > 100


# --- disturbances ------------------------------------------------------------------------------


def test_bounded_disturbance_headway_recovers_braking_goes_infeasible():
    headway = perturbation_row("w uniform", 0.1, "headway", episodes=2, seconds=5.0, perturbed_seconds=3.0)
    braking = perturbation_row("w uniform", 0.1, "braking", episodes=2, seconds=5.0, perturbed_seconds=3.0)
    assert headway.qp2_relaxed == 0 and headway.nonfinite == 0
    assert headway.recovery_time <= 2.0  # back in C within 2 s of the disturbance stopping
    assert braking.qp2_relaxed > 0  # h^I's QP goes infeasible under the same disturbance


def test_disturbance_runners_reject_bad_arguments():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="w_bar"):
        campaigns.make_disturbance("uniform", -0.1, rng)
    with pytest.raises(ValueError, match="disturbance"):
        campaigns.make_disturbance("gust", 0.1, rng)
    with pytest.raises(ValueError, match="perturbation"):
        perturbation_row("wind", 0.1)
    with pytest.raises(ValueError, match="episodes"):
        stress_campaign(0)
    with pytest.raises(ValueError, match="command"):
        adversarial_command("ram", random_safe_scene(rng, 2, 0, ShieldConfig()), rng, 1.0, 0.02)
    with pytest.raises(ValueError, match="case"):
        unsafe_start("teleport", 0)


# --- solver faults -----------------------------------------------------------------------------


def _crowd(seed=3, n=8):
    config = ShieldConfig()
    rng = np.random.default_rng(seed)
    scenario = random_safe_scene(rng, n, 1, config)
    return config, scenario, adversarial_command("centroid", scenario, rng, 3.0, config.dt)


def _rows_hold(states, u, obstacles, config, tol=1e-6):
    p, v = cartesian(states)
    i, j = np.triu_indices(states.shape[0], k=1)
    rows = headway_rows(p, v, i, j, obstacles, config.safe_distance, config.headway)
    lhs = rows.drift + unicycle_matrix(rows, states) @ u.ravel() + config.alpha_fn(rows.h)
    return lhs.min() >= -tol


def test_timing_out_backend_fails_over_after_a_bounded_number_of_calls(monkeypatch):
    """A backend that spends its time budget and reports its iteration limit (a negative exit flag)
    is asked at most twice per QP (exact, then relaxed) before the shield brakes: no retry loop."""
    import daqp

    calls = []

    def timing_out(H, f, *args, **kwargs):
        calls.append(time.perf_counter())
        time.sleep(0.002)  # the budget is spent ...
        return np.zeros(f.shape[0]), 0.0, -4, {}  # ... and the iteration limit is reported

    monkeypatch.setattr(daqp, "solve", timing_out)
    config, scenario, policy = _crowd()
    states = scenario.states
    u, info = CascadedCBFShield(config).filter(states, policy(states), scenario.obstacles)
    assert info["qp1_status"] == info["qp2_status"] == "failed" and info["braking_fallback"]
    assert 1 <= len(calls) <= 4
    lo, hi = input_bounds(states, config)
    np.testing.assert_allclose(u[:, 0], np.clip(-states[:, 2] / config.dt, lo[:, 0], hi[:, 0]))


def test_timing_out_qpsolvers_backend_reports_failed(monkeypatch):
    """The qpsolvers path: a solve that hits its time limit returns found=False."""
    import qpsolvers

    def timed_out(problem, solver=None, **_):
        solution = qpsolvers.Solution(problem)
        solution.found = False  # e.g. clarabel's "max time reached"
        return solution

    monkeypatch.setattr(qpsolvers, "solve_problem", timed_out)
    config, scenario, policy = _crowd()
    config = ShieldConfig(solver="clarabel")
    _, info = CascadedCBFShield(config).filter(scenario.states, policy(scenario.states), scenario.obstacles)
    assert info["qp2_status"] == "failed" and info["fallback"]


def test_exact_rung_failing_falls_to_the_relaxed_rung(monkeypatch):
    """Only the exact QP fails: the slack rung answers, info says "relaxed", the rows still hold
    (the problem was feasible, so the slack is ~0)."""
    import daqp

    real = daqp.solve

    def exact_fails(H, f, A, bupper, blower, sense):
        if np.diag(H).max() < 1e5:  # no relax_penalty weight on a slack: the exact rung
            return None, 0.0, -1, {}
        return real(H, f, A, bupper, blower, sense)

    monkeypatch.setattr(daqp, "solve", exact_fails)
    config, scenario, policy = _crowd()
    states = scenario.states
    u, info = CascadedCBFShield(config).filter(states, policy(states), scenario.obstacles)
    assert info["qp2_status"] == "relaxed" and info["fallback"] and not info["braking_fallback"]
    assert info["qp2_slack"] <= 1e-4
    assert _rows_hold(states, u, scenario.obstacles, config, tol=1e-4)


@pytest.mark.parametrize("qp1_bounds", ["reachable", "none"])
def test_qp1_failing_alone_leaves_qp2_to_keep_safety(monkeypatch, qp1_bounds):
    """QP1 passes its reference on when its ladder fails; QP2 still enforces every row."""
    from dataclasses import replace

    config, scenario, policy = _crowd()
    config = replace(config, qp1_bounds=qp1_bounds)
    states = scenario.states
    shield = CascadedCBFShield(config)
    shield._strategy.qp1.qp.solver = "no-such-backend"  # every solve of QP1's layer fails; QP2's layer is intact
    u, info = shield.filter(states, policy(states), scenario.obstacles)
    assert info["qp1_status"] == "failed" and info["qp2_status"] == "optimal" and info["fallback"]
    np.testing.assert_array_equal(info["u_qp1"], policy(states))
    assert _rows_hold(states, u, scenario.obstacles, config)


@pytest.mark.parametrize("fault_rate", [0.3, 1.0])
def test_faults_inside_a_rollout_keep_the_trajectory_finite_and_safe(monkeypatch, fault_rate):
    """A backend that raises on a fraction of its calls (all of them at 1.0) during a crowded,
    adversarial rollout: the trajectory stays finite, within limits, every fault is reported, and
    the braking rung keeps the robots apart (from a start inside the safe set, braking in time is
    what h^II >= 0 guarantees, Proposition 1)."""
    import daqp

    real = daqp.solve
    rng = np.random.default_rng(11)

    def flaky(*args, **kwargs):
        if rng.random() < fault_rate:
            raise RuntimeError("injected solver fault")
        return real(*args, **kwargs)

    monkeypatch.setattr(daqp, "solve", flaky)
    config, scenario, policy = _crowd(seed=4, n=10)
    traj = rollout(scenario, policy, config, "cascaded", 200)
    assert np.isfinite(traj.states).all() and np.isfinite(traj.inputs).all()
    assert np.abs(traj.inputs[:, :, 0]).max() <= config.a_max + 1e-9
    assert np.abs(traj.inputs[:, :, 1]).max() <= config.omega_max + 1e-9
    assert np.abs(traj.states[:, :, 2]).max() <= config.v_max + 1e-9
    failed = sum(s == "failed" for s in traj.qp2_status)
    assert failed > 0  # reported in info, step by step
    if fault_rate == 1.0:  # no solve ever succeeds: only the feasible-reference shortcut and braking remain
        assert "relaxed" not in traj.qp2_status and "relaxed" not in traj.qp1_status
    assert traj.min_distance.min() >= config.safe_distance - DISTANCE_TOLERANCE
    assert traj.min_clearance.min() >= -DISTANCE_TOLERANCE


# --- bad input rows not covered elsewhere ------------------------------------------------------


def test_env_rejects_non_finite_reset_states():
    env = safe_swarm_env.parallel_env(scenario="antipodal", n_agents=3)
    states = np.zeros((3, 4))
    states[1, 0] = np.nan
    with pytest.raises(ValueError, match="states"):
        env.reset(seed=0, options={"states": states})
    states[1, 0] = np.inf
    with pytest.raises(ValueError, match="states"):
        env.reset(seed=0, options={"states": states})


def test_env_with_a_single_robot_runs():
    env = safe_swarm_env.parallel_env(scenario="random", n_agents=1, max_steps=20)
    env.reset(seed=0)
    while env.agents:
        _, _, _, _, infos = env.step({a: np.array([1.0, 1.0]) for a in env.agents})
    assert infos["robot_0"]["min_distance"] == float("inf") and np.isfinite(env.state()).all()


def test_env_starting_overlapped_and_inside_an_obstacle_costs_then_recovers():
    env = safe_swarm_env.parallel_env(scenario="billiard", max_steps=400)
    env.reset(seed=0)
    states = env.state()
    states[1, :2] = states[0, :2]  # two robots on one centre
    states[2, :2] = env.obstacles[0, :2]  # a robot inside an obstacle
    _, infos = env.reset(seed=0, options={"states": states})
    assert infos["robot_0"]["cost"] == infos["robot_1"]["cost"] == infos["robot_2"]["cost"] == 1.0
    while env.agents:
        _, _, _, _, infos = env.step({a: np.zeros(2) for a in env.agents})
    assert all(i["cost"] == 0.0 for i in infos.values())
    assert np.isfinite(env.state()).all()


def test_rollout_and_scenes_reject_bad_arguments():
    config = ShieldConfig()
    rng = np.random.default_rng(0)
    scenario = random_safe_scene(rng, 2, 0, config)
    with pytest.raises(ValueError, match="shield"):
        rollout(scenario, lambda s: np.zeros((2, 2)), config, "qp9", 1)
    with pytest.raises(ValueError, match="n_agents"):
        random_safe_scene(rng, 0, 0, config)
    with pytest.raises(ValueError, match="coincident"):
        campaigns.overlapping_scene(rng, 3, config, coincident=3)
