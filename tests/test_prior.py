"""The learned policy's prior (agents.prior.PlannerPrior): ORCA, then PD once a robot is blocked."""

import numpy as np
import pytest

import safe_swarm_env
from agents import make_policy
from agents.features import SwarmTask, feature_dim, feature_names, robot_features
from agents.orca import ORCAPlanner
from agents.prior import PlannerPrior


def _task(env, prior="orca_pd"):
    base = env.unwrapped
    config = base.shield_config
    return SwarmTask.from_scenario(base.scenario, config.safe_distance, config.a_max, prior=prior, config=config)


def test_prior_is_orca_until_a_robot_is_blocked_then_pd_for_good():
    env = safe_swarm_env.parallel_env()
    env.reset(seed=1000)
    base = env.unwrapped
    task = _task(env)
    prior = task.planner
    states = base.state().copy()
    states[:, 2] = 0.5  # moving: nobody blocked
    orca = ORCAPlanner.for_shield(base.scenario.goals, base.shield_config)
    np.testing.assert_allclose(prior(states), orca(states))
    assert not prior.handed_over
    steps = round(prior.stall_s / prior.dt)
    blocked = states.copy()
    blocked[:, 2] = 0.0  # at rest, every robot far from its slot
    for k in range(steps):
        command = prior(blocked + np.array([0.0, 0.0, 0.0, 1e-9 * k]))  # a new state every step
    assert prior.handed_over
    np.testing.assert_allclose(command, task.controller(blocked + np.array([0.0, 0.0, 0.0, 1e-9 * (steps - 1)])))
    np.testing.assert_allclose(prior(states), task.controller(states))  # PD for the rest of the episode


def test_prior_does_not_advance_on_the_same_state_twice():
    env = safe_swarm_env.parallel_env()
    env.reset(seed=1001)
    prior = _task(env).planner
    states = env.unwrapped.state()  # at rest at the start: blocked
    for _ in range(3 * round(prior.stall_s / prior.dt)):
        prior(states)
    assert prior.blocked.max() == 1 and not prior.handed_over
    with pytest.raises(ValueError, match="must be > 0"):
        PlannerPrior(prior.planner, prior.pd, prior.goals, dt=0.02, stall_s=0.0)


def test_planner_features_add_pd_and_the_phase():
    env = safe_swarm_env.parallel_env(scenario="random", n_agents=8)
    observations, _ = env.reset(seed=1002)
    pd = make_policy("pd", env)
    for _ in range(10):
        observations, *_ = env.step(pd(observations))
    task = _task(env)
    features, prior, _ = robot_features(env.unwrapped.state(), task)
    assert features.shape == (8, feature_dim(planner=True)) == (8, len(feature_names(planner=True))) == (8, 56)
    names = feature_names(planner=True)
    np.testing.assert_allclose(features[:, names.index("pd_x")], prior[:, 0], atol=1e-6)  # the prior's command
    pd_command = task.controller(env.unwrapped.state())
    np.testing.assert_allclose(features[:, names.index("pd_cmd_x")], pd_command[:, 0], atol=1e-6)
    assert (features[:, names.index("handed_over")] == 0).all()
    with pytest.raises(ValueError, match="needs the shield"):
        SwarmTask.from_scenario(env.unwrapped.scenario, 0.3, 1.0, prior="orca_pd")
    with pytest.raises(ValueError, match="prior must be one of"):
        SwarmTask.from_scenario(env.unwrapped.scenario, 0.3, 1.0, prior="orca")


@pytest.mark.parametrize(("scenario", "n_agents"), [("billiard", None), ("random", 8)])
def test_planner_features_are_permutation_invariant(scenario, n_agents):
    from dataclasses import replace

    from tests.test_swarm_policy import _moving_scene, _relabelled

    env = _moving_scene(scenario, n_agents)
    base = env.unwrapped
    states = base.state()
    scene = replace(base.scenario, states=states)
    config = base.shield_config

    def features_of(s):
        task = SwarmTask.from_scenario(s, config.safe_distance, config.a_max, prior="orca_pd", config=config)
        return robot_features(s.states, task)

    features, prior, gate = features_of(scene)
    perm = np.random.default_rng(0).permutation(base.n)
    f2, p2, g2 = features_of(_relabelled(scene, perm))
    np.testing.assert_allclose(f2, features[perm], atol=1e-5)
    np.testing.assert_allclose(p2, prior[perm], atol=1e-7)
    np.testing.assert_array_equal(g2, gate[perm])
