"""make_policy: named policies on the parallel env's dicts."""

import numpy as np
import pytest

import safe_swarm_env
from agents import make_policy
from agents.formation import scenario_policy


def test_pd_is_the_scenario_controller_on_the_env_state():
    env = safe_swarm_env.parallel_env(scenario="circle")
    observations, _ = env.reset(seed=1)
    actions = make_policy("pd", env)(observations)
    reference = scenario_policy(env.scenario, max_accel=env.shield_config.a_max)(env.state())
    assert list(actions) == env.agents
    for k, agent in enumerate(env.agents):
        np.testing.assert_array_equal(actions[agent], reference[k])


def test_pd_follows_a_new_scene_after_reset():
    env = safe_swarm_env.parallel_env(scenario="random")
    policy = make_policy("pd", env)
    observations, _ = env.reset(seed=1)
    first = policy(observations)
    observations, _ = env.reset(seed=2)
    second = policy(observations)
    reference = scenario_policy(env.scenario, max_accel=env.shield_config.a_max)(env.state())
    np.testing.assert_array_equal(second["robot_0"], reference[0])
    assert not np.array_equal(first["robot_0"], second["robot_0"])


def test_pd_on_unicycle_env_and_gains():
    env = safe_swarm_env.parallel_env(scenario="line", action_type="unicycle")
    observations, _ = env.reset(seed=0)
    actions = make_policy("pd", env, gain=1.0)(observations)
    assert all(a.shape == (2,) for a in actions.values())
    env.step(actions)


def test_random_and_zero_policies():
    env = safe_swarm_env.parallel_env()
    observations, _ = env.reset(seed=0)
    a = make_policy("random", env, rng=np.random.default_rng(3))(observations)
    b = make_policy("random", env, rng=np.random.default_rng(3))(observations)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert all(env.action_space(k).contains(a[k].astype(np.float32)) for k in a)
    zero = make_policy("zero", env)(observations)
    assert all(not v.any() for v in zero.values())


def test_bad_policy_requests():
    env = safe_swarm_env.parallel_env()
    with pytest.raises(ValueError, match="ppo"):
        make_policy("ppo", env)
    with pytest.raises(ValueError, match="gian"):
        make_policy("pd", env, gian=2.0)
    with pytest.raises(ValueError, match="reset"):
        make_policy("pd", env)({})


@pytest.mark.parametrize("seed", range(6))
def test_pd_keeps_its_direction_and_reaches_the_billiard_formation(seed):
    """Per-component clipping turned PD's commands and deadlocked most billiard seeds; norm saturation does not."""
    env = safe_swarm_env.parallel_env(scenario="billiard", max_steps=2500)
    observations, _ = env.reset(seed=seed)
    policy = make_policy("pd", env)
    while env.agents:
        actions = policy(observations)
        assert max(np.hypot(*a) for a in actions.values()) <= env.shield_config.a_max + 1e-12
        observations, _, terminations, _, infos = env.step(actions)
        assert all(i["cost"] == 0.0 for i in infos.values())
    assert all(terminations.values())
