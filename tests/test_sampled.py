"""Safety between samples (issue 12): the sampled-data rows, checked by an independent RK4 integrator.

Every check integrates (11) on fine sub-steps with ``evaluation.intersample.rk4_step`` (not the
project's closed-form ``dynamics.step``) and looks at the distance and the barrier *between* samples.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from evaluation.intersample import COMMANDS, gaps, rk4_step, run_episode, safe_start
from shields import DISTANCE_TOLERANCE, CascadedCBFShield, ShieldConfig
from shields.barriers import cartesian, headway_rows, unicycle_constraints
from shields.sampled import class_k_term
from shields.unicycle import input_bounds

SLOW = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def configs(draw, disturbance=False):
    """Valid configs over the grid of issue 12: dt, alpha, p, headway from condition (13) up, omega_max down
    to 0.5, v_max and a_max over a decade each (and, optionally, a declared disturbance bound)."""
    v_max = draw(st.floats(0.3, 3.0))
    a_max = draw(st.floats(0.3, 3.0))
    min_headway = v_max / (2 * a_max)
    return ShieldConfig(
        dt=draw(st.floats(0.005, 0.1)),
        alpha=draw(st.floats(0.1, 10.0)),
        alpha_exponent=draw(st.sampled_from((1, 3))),
        headway=draw(st.floats(min_headway, 3 * min_headway + 0.5)),
        omega_max=draw(st.floats(0.5, 2 * np.pi)),
        v_max=v_max,
        a_max=a_max,
        disturbance_bound=draw(st.floats(0.0, 0.1)) if disturbance else 0.0,
    )


@SLOW
@given(configs(disturbance=True), st.integers(0, 2**32 - 1), st.booleans())
def test_a_row_kept_at_the_sample_keeps_its_barrier_until_the_next(config, seed, obstacle):
    """The derivation itself, row by row: any input in the box that satisfies the row at t_k, any disturbance
    within the declared bound, and h - tau w_p stays >= 0 on [t_k, t_k + T_s] (or, from h < tau w_p, does not fall).
    """
    rng = np.random.default_rng(seed)
    obstacles = np.array([[0.0, 0.0, 0.1]]) if obstacle else None
    n = 1 if obstacle else 2
    w_pos = np.hypot(*config.disturbance[:2]) * (1 if obstacle else 2)
    checked = 0
    for _ in range(60):
        gap = rng.uniform(0.0, 0.6)
        angle = rng.uniform(-np.pi, np.pi)
        keep = config.safe_distance / 2 + 0.1 if obstacle else config.safe_distance
        p = np.array([[np.cos(angle), np.sin(angle)]]) * (keep + gap)
        if not obstacle:
            p = np.vstack((np.zeros(2), p))
        states = np.column_stack((p, rng.uniform(-config.v_max, config.v_max, n), rng.uniform(-np.pi, np.pi, n)))
        positions, velocities = cartesian(states)
        i, j = (np.zeros(0, int), np.zeros(0, int)) if obstacle else (np.array([0]), np.array([1]))
        rows = headway_rows(positions, velocities, i, j, obstacles, config.safe_distance, config.headway)
        cons = unicycle_constraints(rows, states, class_k_term(rows, states, config))
        lo, hi = input_bounds(states, config)
        corners = rng.integers(0, 2, (n, 2)).astype(bool)
        u = np.where(rng.random((n, 2)) < 0.5, np.where(corners, lo, hi), rng.uniform(lo, hi))
        if cons.residual(u)[0] < 0:
            continue  # the shield would not send this input
        w = rng.uniform(-1, 1, (n, 4)) * np.asarray(config.disturbance)
        path = rk4_step(states, u, config.dt, 20, w)
        h = np.array(
            [headway_rows(*cartesian(x), i, j, obstacles, config.safe_distance, config.headway).h[0] for x in path]
        )
        start = rows.h[0] - config.headway * w_pos
        floor = 0.0 if start >= 0 else start
        assert (h - config.headway * w_pos).min() >= floor - 1e-9, (config, states, u, w)
        checked += 1
    assert checked > 0


@SLOW
@given(
    configs(),
    st.sampled_from(COMMANDS),
    st.floats(1.0, 100.0),
    st.integers(2, 5),
    st.integers(0, 2),
    st.sampled_from(("cascaded", "fl_qp2")),
    st.integers(0, 2**32 - 1),
)
def test_no_adversarial_command_brings_a_pair_inside_the_safe_distance(config, kind, gain, n, m, mode, seed):
    """Closed loop, independent integrator, distance checked 10 times per sample: whenever a period starts inside
    the safe set and QP2 solved exactly, no pair (or obstacle) comes closer than D_s - 1e-6 before the next sample."""
    from dataclasses import replace

    config = replace(config, mode=mode)
    rng = np.random.default_rng(seed)
    obstacles = np.column_stack((rng.uniform(-1, 1, (m, 2)), rng.uniform(0, 0.2, m))) if m else None
    states = safe_start(rng, n, config, side=1.2 + 0.4 * n, obstacles=obstacles)
    episode = run_episode(config, kind, gain, states, 30, rng, obstacles=obstacles)
    assert episode.exact_steps >= episode.steps // 2, episode  # the guarantee applies on most steps
    assert episode.min_gap_when_guaranteed >= -DISTANCE_TOLERANCE, episode
    assert episode.min_barrier_when_guaranteed >= -DISTANCE_TOLERANCE, episode
    if episode.exact_steps == episode.steps:
        assert min(episode.min_pair_gap, episode.min_clearance) >= -DISTANCE_TOLERANCE, episode


def _issue_pair(config, steps=300):
    """Issue 12's bang-bang pair: +-20 a_max towards the targets, the sign flipping every step."""
    s = np.array([[0.0, 0.0, -0.5, -1.57], [0.57, 0.36, -0.25, -0.29]])
    target = np.array([[3.8, 5.4], [3.8, 3.2]])
    shield = CascadedCBFShield(config)
    worst = np.inf
    for k in range(1, steps + 1):
        d = target - s[:, :2]
        u = (-1) ** (k + 1) * 20 * config.a_max * d / np.linalg.norm(d, axis=1, keepdims=True)
        path = rk4_step(s, shield.filter(s, u)[0], config.dt, 10)
        worst = min(worst, gaps(path, config)[0].min())
        s = path[-1]
    return worst


@pytest.mark.parametrize(
    "overrides", [{}, {"dt": 0.04}, {"alpha": 0.1}, {"alpha_exponent": 3}, {"alpha": 0.3}, {"dt": 0.1}]
)
def test_issue_bang_bang_pair_stays_out(overrides):
    assert _issue_pair(ShieldConfig(**overrides)) >= -DISTANCE_TOLERANCE


def test_the_continuous_time_rows_do_let_the_bang_bang_pair_in():
    """The same pair under the paper's shield (its continuous-time rows, ``sampled_data=False``, and its unbounded
    QP1): the check above can fail."""
    assert _issue_pair(ShieldConfig(sampled_data=False, qp1_bounds="none")) < -0.02


@pytest.mark.parametrize("mode", ["cascaded", "decentralized"])
def test_declared_disturbance_keeps_robots_out_of_the_safe_distance(mode):
    """The README's adversarial disturbance (0.05 on every component, pushing each robot at its nearest
    neighbour): declared in the config, the rows cover it; undeclared, it brings robots inside D_s."""
    rng = np.random.default_rng(7)
    declared = ShieldConfig(mode=mode, disturbance_bound=0.05)
    undeclared_worst = np.inf
    for kind in ("nearest", "bangbang"):
        states = safe_start(rng, 5, declared, side=1.8)
        episode = run_episode(declared, kind, 5.0, states, 120, rng, disturbance=0.05)
        assert episode.exact_steps == episode.steps
        assert episode.min_pair_gap >= -DISTANCE_TOLERANCE, episode
        undeclared = run_episode(ShieldConfig(mode=mode), kind, 5.0, states, 120, rng, disturbance=0.05)
        undeclared_worst = min(undeclared_worst, undeclared.min_pair_gap)
    assert undeclared_worst < 0


def test_decentralized_head_on_at_the_minimum_radius_stays_out():
    """Issue 12's decentralized case, at the smallest radius the config accepts: two robots head-on from 2.2 m."""
    config = ShieldConfig(mode="decentralized")
    config = ShieldConfig(mode="decentralized", communication_radius=config.min_communication_radius)
    states = np.array([[0.0, 0.0, 1.0, 0.0], [2.2, 0.0, 1.0, np.pi]])
    shield = CascadedCBFShield(config)
    worst = np.inf
    for _ in range(200):
        u, _ = shield.filter(states, np.array([[1.0, 0.0], [-1.0, 0.0]]))
        path = rk4_step(states, u, config.dt, 10)
        worst = min(worst, gaps(path, config)[0].min())
        states = path[-1]
    assert worst >= -DISTANCE_TOLERANCE


def test_disturbance_bound_is_validated_and_normalised():
    assert ShieldConfig(disturbance_bound=0.05).disturbance == (0.05,) * 4
    assert ShieldConfig(disturbance_bound=[0.1, 0, 0, 0.2]).disturbance == (0.1, 0.0, 0.0, 0.2)
    for bad in (-0.1, (0.1, 0.1), float("nan"), "0.1", (0.1, 0.1, 0.1, None), True):
        with pytest.raises(ValueError, match="disturbance_bound"):
            ShieldConfig(disturbance_bound=bad)
    with pytest.raises(ValueError, match="sampled_data"):
        ShieldConfig(sampled_data=1)


def test_sampled_term_is_never_looser_than_the_continuous_one(rng):
    """phi(h) <= alpha(h) on every row: the sampled-data rows only ever ask more than the paper's."""
    config = ShieldConfig()
    states = np.column_stack((rng.uniform(-2, 2, (30, 2)), rng.uniform(-1, 1, 30), rng.uniform(-np.pi, np.pi, 30)))
    rows = CascadedCBFShield(config)._rows(states, np.array([[0.0, 0.0, 0.3]]))
    phi = class_k_term(rows, states, config)
    assert np.all(np.isfinite(phi)) and np.all(phi <= config.alpha_fn(rows.h) + 1e-12)
    loose = class_k_term(rows, states, ShieldConfig(sampled_data=False))
    np.testing.assert_array_equal(loose, config.alpha_fn(rows.h))


@pytest.mark.parametrize("mode", ["fl_qp2", "cascaded"])
def test_forty_robot_random_scene_with_flipping_commands_stays_out(mode):
    """Issue 12's fl_qp2 case: a random 40-robot scene under sideways flips of 3 a_max."""
    rng = np.random.default_rng(40)
    config = ShieldConfig(mode=mode)
    states = safe_start(rng, 40, config, side=7.0)
    episode = run_episode(config, "sideways", 3.0, states, 40, rng, substeps=5)
    assert episode.exact_steps == episode.steps
    assert episode.min_pair_gap >= -DISTANCE_TOLERANCE, episode


def test_rows_beyond_the_interaction_reach_hold_for_every_input_with_the_sampled_constant(rng):
    """With a large alpha and a long dt the sampled term (h/T_s - mu), not alpha(h), decides how far a row can
    bind: every pair beyond rho_i + rho_j (and every obstacle beyond rho_i + r) must still be redundant."""
    from shields.barriers import cartesian
    from shields.qp import redundant

    config = ShieldConfig(alpha=10.0, dt=0.1, alpha_exponent=1)
    shield = CascadedCBFShield(config)
    far_rows = 0
    for _ in range(5):
        xy = rng.uniform(-20, 20, (120, 2))  # room beyond the (long, at dt = 0.1) reach
        v = rng.uniform(-1, 1, 120) * rng.choice([0.0, 1.0], 120)
        states = np.column_stack((xy, v, rng.uniform(-3, 3, 120)))
        i, j = np.triu_indices(120, k=1)
        rows = headway_rows(*cartesian(states), i, j, None, config.safe_distance, config.headway)
        reach = shield.interaction_reach(states)
        far = np.hypot(*(states[i, :2] - states[j, :2]).T) > reach[i] + reach[j]
        lo, hi = input_bounds(states, config)
        cons = unicycle_constraints(rows, states, class_k_term(rows, states, config))
        assert redundant(cons, lo, hi)[far].all()
        far_rows += int(far.sum())
    assert far_rows > 1000
