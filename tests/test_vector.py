"""vector_env: batched swarms equal single swarms, SB3's VecEnv contract, one shield call per step, PPO runs."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecCheckNan, VecMonitor, VecNormalize

import safe_swarm_env
from safe_swarm_env.vector import SwarmVecEnv
from shields import CascadedCBFShield

CASES = [
    ("random", 6, "cascaded", "bounded"),
    ("billiard", None, "fl_qp2", "lag"),
    ("line", 4, "none", "none"),
]


def _actions(rng, steps, entries):
    # full-scale random commands push robots into each other, so the shield has work to do
    return rng.uniform(-1.0, 1.0, (steps, entries, 2)).astype(np.float32)


@pytest.mark.parametrize(("scenario", "n_agents", "shield", "disturbance"), CASES)
def test_batched_swarms_equal_single_swarms(scenario, n_agents, shield, disturbance):
    """Swarm b of a batch runs the episodes of parallel_env reset with seed s + b, then without a seed."""
    options = dict(scenario=scenario, n_agents=n_agents, shield=shield, disturbance=disturbance, max_steps=25)
    n_swarms, seed, steps = 3, 40, 60  # 60 steps = two auto-resets at 25 and 50
    venv = safe_swarm_env.vector_env(n_swarms, **options)
    singles = [safe_swarm_env.parallel_env(**options) for _ in range(n_swarms)]
    n = venv.n_agents
    venv.seed(seed)
    obs = venv.reset()
    single_obs = [env.reset(seed=seed + b)[0] for b, env in enumerate(singles)]
    for b, first in enumerate(single_obs):
        np.testing.assert_allclose(obs[b * n : (b + 1) * n], np.stack(list(first.values())), atol=1e-6)
    actions = _actions(np.random.default_rng(1), steps, n_swarms * n)
    interventions, resets = 0.0, 0
    for t in range(steps):
        obs, rewards, dones, infos = venv.step(actions[t])
        for b, env in enumerate(singles):
            rows = slice(b * n, (b + 1) * n)
            step_actions = {a: actions[t, b * n + k] for k, a in enumerate(env.agents)}
            o, r, term, trunc, inf = env.step(step_actions)
            last = np.stack(list(o.values()))
            ended = bool(term["robot_0"] or trunc["robot_0"])
            if not ended:
                np.testing.assert_allclose(venv.states()[b], env.state(), atol=1e-6)
            assert bool(dones[b * n]) == ended and np.all(dones[rows] == dones[b * n])
            np.testing.assert_allclose(rewards[rows], r["robot_0"], rtol=1e-5, atol=1e-7)
            for k, a in enumerate(env.possible_agents):
                for key in ("cost", "min_distance", "obstacle_clearance", "min_barrier", "shield_intervention"):
                    np.testing.assert_allclose(infos[b * n + k][key], inf[a][key], atol=1e-6, err_msg=key)
                interventions += inf[a]["shield_intervention"]
            if ended:
                resets += 1
                assert all(infos[e]["TimeLimit.truncated"] == bool(trunc["robot_0"]) for e in range(b * n, (b + 1) * n))
                terminal = np.stack([infos[e]["terminal_observation"] for e in range(b * n, (b + 1) * n)])
                np.testing.assert_allclose(terminal, last, atol=1e-5)
                last = np.stack(list(env.reset()[0].values()))  # no seed: the swarm's generator goes on
                np.testing.assert_allclose(venv.states()[b], env.state(), atol=1e-6)
            else:
                assert all("terminal_observation" not in infos[e] for e in range(b * n, (b + 1) * n))
            np.testing.assert_allclose(obs[rows], last, atol=1e-5)
    assert resets == 2 * n_swarms
    if shield != "none":
        assert interventions > 0.0, "the shield never acted: the comparison would not test the batched QP"


def test_one_batched_shield_call_per_step(monkeypatch):
    calls = {"filter_batch": 0, "filter": 0}
    batch, single = CascadedCBFShield.filter_batch, CascadedCBFShield.filter

    def counted_batch(self, *args, **kwargs):
        calls["filter_batch"] += 1
        return batch(self, *args, **kwargs)

    def counted_single(self, *args, **kwargs):
        calls["filter"] += 1
        return single(self, *args, **kwargs)

    monkeypatch.setattr(CascadedCBFShield, "filter_batch", counted_batch)
    monkeypatch.setattr(CascadedCBFShield, "filter", counted_single)
    venv = safe_swarm_env.vector_env(8, scenario="random", n_agents=4, max_steps=5)
    venv.seed(0)
    venv.reset()
    for a in _actions(np.random.default_rng(0), 12, venv.num_envs):
        venv.step(a)
    assert calls == {"filter_batch": 12, "filter": 0}


def test_vecenv_contract_with_sb3_wrappers():
    n_swarms = 4
    raw = safe_swarm_env.vector_env(n_swarms, scenario="random", n_agents=5, max_steps=8)
    assert isinstance(raw, SwarmVecEnv) and raw.num_envs == n_swarms * 5
    assert raw.observation_space.shape == (raw._layout.obs_dim,) and raw.action_space.shape == (2,)
    venv = VecNormalize(VecCheckNan(VecMonitor(raw), raise_exception=True), norm_reward=False)
    venv.seed(3)
    obs = venv.reset()
    assert obs.shape == (raw.num_envs, *raw.observation_space.shape) and obs.dtype == np.float32
    raw_obs = raw.reset()
    assert all(raw.observation_space.contains(row) for row in raw_obs)
    episodes = 0
    for a in _actions(np.random.default_rng(2), 20, raw.num_envs):
        obs, rewards, dones, infos = venv.step(a)
        assert obs.shape == (raw.num_envs, raw._layout.obs_dim) and rewards.shape == dones.shape == (raw.num_envs,)
        assert dones.dtype == bool and len(infos) == raw.num_envs
        for e, info in enumerate(infos):
            assert ("terminal_observation" in info) == bool(dones[e])
            if dones[e]:
                assert info["terminal_observation"].shape == raw.observation_space.shape
                assert info["TimeLimit.truncated"] is True  # random actions do not reach the formation
                episodes += "episode" in info  # VecMonitor's episode record
    assert episodes == 2 * raw.num_envs  # every entry ends at steps 8 and 16
    assert raw.get_attr("n_agents", [0, 1]) == [5, 5] and raw.env_is_wrapped(VecMonitor) == [False] * raw.num_envs


def test_seeding_reproduces_and_distinguishes():
    def first(seed):
        venv = safe_swarm_env.vector_env(3, scenario="random", n_agents=4)
        venv.seed(seed)
        return venv.reset(), venv.states()

    (o1, s1), (o2, s2), (o3, _) = first(5), first(5), first(6)
    assert np.array_equal(o1, o2) and np.array_equal(s1, s2)
    assert not np.array_equal(o1, o3)
    assert not np.array_equal(s1[0], s1[1]), "swarms of one batch must draw different scenes"


def test_reset_options_states():
    venv = safe_swarm_env.vector_env(2, scenario="two_robots")
    states = np.array([[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, np.pi]])
    venv.set_options({"states": states})
    venv.reset()
    expected = states.copy()
    expected[1, 3] = -np.pi  # wrapped to [-pi, pi)
    np.testing.assert_allclose(venv.states(), np.stack([expected, expected]))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_envs": 0}, "num_envs"),
        ({"num_envs": 2, "action_type": "unicycle"}, "action_type"),
        ({"num_envs": 2, "render_mode": "rgb_array"}, "render"),
    ],
)
def test_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        safe_swarm_env.vector_env(**kwargs)


def test_unknown_option_is_a_type_error():
    with pytest.raises(TypeError, match=r"unexpected keyword argument 'scenaro'. Did you mean 'scenario'\?"):
        safe_swarm_env.vector_env(2, scenaro="random")


def test_bad_actions_and_order():
    venv = safe_swarm_env.vector_env(2, scenario="random", n_agents=3)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((6, 2)))
    venv.reset()
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((5, 2)))
    bad = np.zeros((6, 2))
    bad[4, 1] = np.nan
    with pytest.raises(ValueError, match=r"entries \[4\]"):
        venv.step(bad)


def test_ppo_trains_on_the_vector_env():
    """A few hundred PPO steps: rollouts across auto-resets, a gradient update, finite in-bounds actions."""
    venv = VecMonitor(safe_swarm_env.vector_env(4, scenario="random", n_agents=3, max_steps=10))
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=64, n_epochs=2, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=2 * 16 * venv.num_envs)
    assert model.num_timesteps >= 2 * 16 * venv.num_envs
    assert len(model.ep_info_buffer) > 0, "episodes ended and were recorded through terminal_observation"
    assert any(
        not np.array_equal(b.numpy(), p.detach().numpy())
        for b, p in zip(before, model.policy.parameters(), strict=True)
    )
    actions, _ = model.predict(venv.reset(), deterministic=True)
    assert actions.shape == (venv.num_envs, 2) and np.all(np.isfinite(actions))
