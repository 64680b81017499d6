"""The centralized Gymnasium view: registration, the Gymnasium and SB3 checkers, scaling, bad actions."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import safe_swarm_env
from safe_swarm_env.gym_env import SafeSwarmGymEnv


def test_registered_with_time_limit():
    env = gym.make(safe_swarm_env.GYM_ID)
    assert env.spec.max_episode_steps == safe_swarm_env.DEFAULT_MAX_STEPS
    obs, info = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape == (6 * 67,)
    assert env.action_space.shape == (12,)
    assert info["cost"] == 0.0
    env.close()


@pytest.mark.parametrize("options", [{}, {"scenario": "antipodal", "n_agents": 4, "action_type": "unicycle"}])
def test_gymnasium_checker(options):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker's warnings are failures here (infinite bounds included)
        check_env(gym.make(safe_swarm_env.GYM_ID, **options).unwrapped, skip_render_check=True)


def test_sb3_checker():
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_check_env(SafeSwarmGymEnv(scenario="random"), warn=True)


def test_render_rgb_array():
    env = gym.make(safe_swarm_env.GYM_ID, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape[2] == 3
    env.close()


def test_one_generator_and_determinism():
    env = SafeSwarmGymEnv(scenario="random", disturbance="bounded")
    env.reset(seed=4)
    assert env.np_random is env.parallel.rng
    a = [env.step(np.full(12, 0.3))[0] for _ in range(20)]
    env.reset(seed=4)
    b = [env.step(np.full(12, 0.3))[0] for _ in range(20)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_action_scaling_unicycle():
    env = SafeSwarmGymEnv(scenario="antipodal", n_agents=2, action_type="unicycle")
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.5, 0.5, -2.0, 0.0]))  # -2 is clipped to -1
    np.testing.assert_allclose(info["nominal_action"], [[0.5, np.pi], [-1.0, 0.0]])


def test_ppo_runs():
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", gym.make(safe_swarm_env.GYM_ID, max_steps=64), n_steps=64, batch_size=32, n_epochs=1)
    model.learn(total_timesteps=64)


@pytest.mark.parametrize("action", [np.zeros(11), np.full(12, np.nan), np.zeros((6, 2)), "go"])
def test_bad_action(action):
    env = SafeSwarmGymEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(action)
