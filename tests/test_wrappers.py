"""Shield wrappers: a user's policy and a shield="none" env become shielded in one line."""

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import safe_swarm_env
from agents import make_policy
from safe_swarm_env.scenarios import make_scenario
from shields import CascadedCBFShield, ShieldConfig, ShieldedPolicy, ShieldWrapper


def _trajectory(env, seed=3, steps=150):
    policy = make_policy("pd", env)
    observations, _ = env.reset(seed=seed)
    states, infos = [], []
    for _ in range(steps):
        observations, _, _, _, info = env.step(policy(observations))
        states.append(env.state())
        infos.append(info)
    return np.array(states), infos


@pytest.mark.parametrize("mode", ["cascaded", "fl_qp2"])
def test_env_wrapper_equals_built_in_shield(mode):
    wrapped = ShieldWrapper(safe_swarm_env.parallel_env(scenario="billiard", shield="none"), mode=mode)
    built = safe_swarm_env.parallel_env(scenario="billiard", shield=mode)
    a, info_a = _trajectory(wrapped)
    b, info_b = _trajectory(built)
    assert np.array_equal(a, b)
    assert info_a[-1]["robot_0"]["shield_status"] == info_b[-1]["robot_0"]["shield_status"]


def test_env_wrapper_unicycle_actions():
    base = safe_swarm_env.parallel_env(scenario="antipodal", n_agents=4, shield="none", action_type="unicycle")
    a, _ = _trajectory(ShieldWrapper(base), steps=60)
    b, _ = _trajectory(safe_swarm_env.parallel_env(scenario="antipodal", n_agents=4, action_type="unicycle"), steps=60)
    assert np.array_equal(a, b)


def test_env_wrapper_changes_behaviour_and_passes_api():
    unshielded, _ = _trajectory(safe_swarm_env.parallel_env(scenario="billiard", shield="none"))
    wrapped = ShieldWrapper(safe_swarm_env.parallel_env(scenario="billiard", shield="none"))
    shielded, _ = _trajectory(wrapped)
    assert not np.array_equal(unshielded, shielded)
    parallel_api_test(ShieldWrapper(safe_swarm_env.parallel_env(shield="none", max_steps=30)), num_cycles=40)


def test_env_wrapper_refuses_a_shielded_env():
    with pytest.raises(ValueError, match="shield='none'"):
        ShieldWrapper(safe_swarm_env.parallel_env(shield="cascaded"))
    wrapped = ShieldWrapper(safe_swarm_env.parallel_env(shield="none"))
    with pytest.raises(ValueError, match="shield='none'"):
        ShieldWrapper(wrapped)


def test_policy_wrapper_equals_the_shield():
    scenario = make_scenario("billiard", np.random.default_rng(0))
    states = scenario.states + np.array([0.0, 0.0, 0.5, 0.0])

    def push_right(s):
        return np.tile([1.0, 0.0], (s.shape[0], 1))

    shielded = ShieldedPolicy(push_right, ShieldConfig(), scenario.obstacles)
    u = shielded(states)
    expected, _ = CascadedCBFShield(ShieldConfig()).filter(states, push_right(states), scenario.obstacles)
    np.testing.assert_array_equal(u, expected)
    assert u.shape == (6, 2) and "min_barrier" in shielded.last_info


def test_policy_wrapper_keeps_two_robots_apart():
    """Two robots driven head-on stay D_s apart once the policy is wrapped."""
    from safe_swarm_env import dynamics

    config = ShieldConfig()
    states = np.array([[-1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, np.pi]])
    policy = ShieldedPolicy(lambda s: np.array([[1.0, 0.0], [-1.0, 0.0]]), config)
    closest = np.inf
    for _ in range(300):
        states = dynamics.step(states, policy(states), config.dt)
        closest = min(closest, np.hypot(*(states[0, :2] - states[1, :2])))
    assert closest >= config.safe_distance - 0.01


def test_policy_wrapper_bad_input():
    with pytest.raises(ValueError, match="callable"):
        ShieldedPolicy("pd")
    with pytest.raises(ValueError, match="u_nominal"):
        ShieldedPolicy(lambda s: np.zeros((1, 2)))(np.zeros((3, 4)))


def test_shields_does_not_import_the_simulator():
    import subprocess
    import sys

    code = "import sys, shields; assert not any(m.startswith('safe_swarm_env') for m in sys.modules), sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
