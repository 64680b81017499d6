"""The one closed loop (safe_swarm_env.core): its laws, and that B swarms step as B single swarms do."""

import math

import numpy as np
import pytest

from safe_swarm_env.core import ActuatorLag, SingleSwarm, bounded_disturbance, closed_loop_step, unshielded
from safe_swarm_env.parallel_env import UnshieldedFilter
from shields import ShieldConfig


def test_actuator_lag_follows_a_held_command_as_one_minus_exp():
    lag, u = ActuatorLag(0.02, 0.1), np.array([[1.0, -2.0]])
    held = np.zeros((1, 2))
    for _ in range(10):
        held = lag(held, u)
    assert np.allclose(held, (1 - math.exp(-0.2 / 0.1)) * u)
    with pytest.raises(ValueError, match="lag_time"):
        ActuatorLag(0.02, 0.0)


def test_bounded_disturbance_draws_each_swarm_from_its_own_generator():
    bound = np.array([0.1, 0.2, 0.3, 0.4])
    w = bounded_disturbance(
        [np.random.default_rng(1), np.random.default_rng(2)], bound, 3, skip=np.array([False, True])
    )
    assert np.array_equal(w[0], np.random.default_rng(1).uniform(-bound, bound, (3, 4)))
    assert not w[1].any()  # a skipped swarm draws nothing


def test_batch_of_swarms_steps_as_the_swarms_one_by_one():
    rng = np.random.default_rng(0)
    config = ShieldConfig()
    states = np.column_stack([rng.uniform(-2, 2, (2, 5, 2)).reshape(-1, 2), rng.uniform(-1, 1, (10, 2))]).reshape(
        2, 5, 4
    )
    commands = rng.uniform(-3, 3, (2, 5, 2))
    obstacles = np.array([[[0.0, 0.0, 0.3]], [[1.0, 1.0, 0.2]]])
    held = rng.uniform(-1, 1, (2, 5, 2))
    lag = ActuatorLag(config.dt, 0.1)

    def batch_filter(s, c, o):
        return unshielded(config, s, c, o)

    after, applied, _ = closed_loop_step(batch_filter, states, commands, obstacles, config.dt, lag, held)
    one = SingleSwarm(UnshieldedFilter(config, 5))
    for b in range(2):
        alone, u, _ = closed_loop_step(
            one, states[b : b + 1], commands[b : b + 1], obstacles[b : b + 1], config.dt, lag, held[b : b + 1]
        )
        assert np.allclose(after[b], alone[0], rtol=0, atol=1e-12) and np.allclose(applied[b], u[0], rtol=0, atol=1e-12)
    assert not np.allclose(after, states)  # the step moved the robots
