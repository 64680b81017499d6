"""Long runs: memory that does not grow over 100,000 env steps, and envs that pickle and copy.

CI budget: tracemalloc slows the loop ~4x, so the 100,000-step soak runs the cheap ``shield="none"``
path (the env's own bookkeeping: observations, infos, resets, the disturbance generator) with
resident memory sampled throughout and tracemalloc on its last 5,000 steps; the cascaded shield
gets a 3,000-step traced soak of its own. The long cascaded soak is behind a command:
``python examples/stress_campaign.py --episodes 1 --soak 1000000``.
"""

import copy
import pickle

import gymnasium
import numpy as np
import pytest

import safe_swarm_env
from evaluation.campaigns import soak

TRACED_LIMIT = 256 * 1024  # [B] traced memory still alive after the window; one leaked array per step is ~MBs
RSS_LIMIT = 16 * 1024 * 1024  # [B] resident growth over 100k steps (allocator noise is well below)


def test_soak_100k_env_steps_memory_does_not_grow():
    result = soak(
        100_000,
        traced_steps=5_000,
        warmup=2_000,
        scenario="antipodal",
        n_agents=3,
        shield="none",
        disturbance="bounded",
        max_steps=1_000,
    )
    assert result.steps == 100_000 and result.episodes >= 100  # resets are part of the soak
    assert result.traced_growth_bytes < TRACED_LIMIT, result
    assert result.traced_slope_bytes_per_kstep < TRACED_LIMIT / 5, result
    if result.rss_samples:  # Linux: /proc/self/statm
        assert result.rss_growth_bytes < RSS_LIMIT, result


def test_soak_cascaded_shield_memory_does_not_grow():
    result = soak(3_000, warmup=500, scenario="random", n_agents=6, max_steps=400)
    assert result.traced_growth_bytes < TRACED_LIMIT, result


def _drive(env, steps, seed):
    """Observations, rewards, infos and states of ``steps`` steps with seeded actions."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        if not env.agents:
            break
        actions = {a: rng.uniform(-1, 1, 2) for a in env.agents}
        obs, rewards, _, _, infos = env.step(actions)
        out.append((obs, rewards, {a: i["min_barrier"] for a, i in infos.items()}, env.state()))
    return out


def _same(a, b):
    assert len(a) == len(b)
    for (oa, ra, ia, sa), (ob, rb, ib, sb) in zip(a, b, strict=True):
        assert all(np.array_equal(oa[k], ob[k]) for k in oa) and ra == rb and ia == ib
        assert np.array_equal(sa, sb)


@pytest.mark.parametrize(
    "options",
    [
        {"scenario": "billiard"},
        {"scenario": "random", "n_agents": 5, "disturbance": "bounded"},
        {"scenario": "antipodal", "n_agents": 4, "disturbance": "lag", "action_type": "unicycle"},
        {"scenario": "line", "shield": "none", "disturbance": "bounded"},
    ],
)
@pytest.mark.parametrize("clone", ["pickle", "deepcopy"])
def test_env_round_trip_continues_identically(options, clone):
    """A copy mid-episode (generator, lag state, shield) continues bit for bit like the original."""
    env = safe_swarm_env.parallel_env(**options)
    env.reset(seed=3)
    _drive(env, 10, seed=0)
    twin = pickle.loads(pickle.dumps(env)) if clone == "pickle" else copy.deepcopy(env)
    _same(_drive(env, 40, seed=1), _drive(twin, 40, seed=1))
    env.reset(seed=9)
    twin.reset(seed=9)
    _same(_drive(env, 5, seed=2), _drive(twin, 5, seed=2))


def test_gym_and_aec_views_pickle():
    gym_env = gymnasium.make("SafeSwarm-v0", scenario="antipodal", n_agents=3, disturbance="bounded")
    gym_env.reset(seed=0)
    twin = pickle.loads(pickle.dumps(gym_env))
    action = np.full(6, 0.5, dtype=np.float32)
    for _ in range(20):
        a, b = gym_env.step(action), twin.step(action)
        assert np.array_equal(a[0], b[0]) and a[1] == b[1]
    aec = safe_swarm_env.env(scenario="antipodal", n_agents=3)
    aec.reset(seed=0)
    aec_twin = copy.deepcopy(aec)
    for _ in range(6):
        aec.step(np.array([0.3, -0.2]))
        aec_twin.step(np.array([0.3, -0.2]))
    assert np.array_equal(aec.unwrapped.state(), aec_twin.unwrapped.state())
