"""The env reached through other libraries' own entry points and checkers, unmodified.

Gymnasium's vector API (``make_vec`` and the batched vector entry point), PettingZoo's registry and
its max_cycles test, a Safety-Gymnasium-style loop, SuperSuit's observation normalisation, TorchRL's
``PettingZooWrapper`` and ``GymEnv`` (``check_env_specs`` and a rollout) and one BenchMARL MAPPO
iteration. Each optional library is skipped with its extra named when it is missing.
"""

import gymnasium as gym
import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import max_cycles_test, parallel_api_test

import safe_swarm_env
from safe_swarm_env import safe_swarm_v0
from safe_swarm_env.gym_vector import SafeSwarmVectorEnv
from safe_swarm_env.scenarios import SCENARIOS

# ---------------------------------------------------------------------- gymnasium vector API


def test_make_vec_uses_the_batched_vector_entry_point():
    venv = gym.make_vec(safe_swarm_env.GYM_ID, num_envs=3, vectorization_mode="vector_entry_point")
    assert isinstance(venv, SafeSwarmVectorEnv) and isinstance(venv, gym.vector.VectorEnv)
    assert venv.metadata["autoreset_mode"] is gym.vector.AutoresetMode.NEXT_STEP
    assert venv.max_episode_steps == safe_swarm_env.DEFAULT_MAX_STEPS  # from the registration
    assert isinstance(gym.make_vec(safe_swarm_env.GYM_ID, num_envs=2), SafeSwarmVectorEnv)  # the default mode
    single = gym.make(safe_swarm_env.GYM_ID)
    assert venv.single_observation_space == single.observation_space
    assert venv.single_action_space == single.action_space
    obs, _ = venv.reset(seed=0)
    assert obs.shape == venv.observation_space.shape == (3, *single.observation_space.shape)
    assert venv.observation_space.contains(obs)


@pytest.mark.parametrize("options", [{"scenario": "billiard"}, {"scenario": "random", "disturbance": "bounded"}])
def test_vector_entry_point_runs_the_episodes_of_sync_vector_env(options):
    """One batched shield call per step gives what B separate gym envs give, through the autoresets."""
    b, steps = 3, 26
    options = {**options, "max_cycles": 10}
    ours = gym.make_vec(safe_swarm_env.GYM_ID, num_envs=b, vectorization_mode="vector_entry_point", **options)
    sync = gym.make_vec(safe_swarm_env.GYM_ID, num_envs=b, vectorization_mode="sync", **options)
    assert sync.metadata["autoreset_mode"] == ours.metadata["autoreset_mode"]
    obs_a, info_a = ours.reset(seed=7)
    obs_b, info_b = sync.reset(seed=7)
    np.testing.assert_allclose(obs_a, obs_b, atol=1e-6)
    assert info_a.keys() == info_b.keys()
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(steps):
        actions = rng.uniform(-1.0, 1.0, ours.action_space.shape).astype(np.float32)
        a, s = ours.step(actions), sync.step(actions)
        np.testing.assert_allclose(a[0], s[0], atol=1e-5)  # observations
        np.testing.assert_allclose(a[1], s[1], atol=1e-6)  # rewards
        np.testing.assert_array_equal(a[2], s[2])
        np.testing.assert_array_equal(a[3], s[3])
        assert a[4].keys() == s[4].keys()
        for key in a[4]:
            np.testing.assert_allclose(np.asarray(a[4][key], float), np.asarray(s[4][key], float), atol=1e-5)
        ends += int(np.sum(a[3]))
    assert ends == 2 * b  # two truncations per swarm, each followed by a next-step reset


def test_gymnasium_vector_wrappers_run_on_it():
    from gymnasium.wrappers.vector import ClipAction, NormalizeObservation, RecordEpisodeStatistics

    venv = RecordEpisodeStatistics(
        NormalizeObservation(ClipAction(gym.make_vec(safe_swarm_env.GYM_ID, num_envs=2, max_cycles=5)))
    )
    venv.reset(seed=0)
    episodes = []
    for _ in range(7):
        *_, info = venv.step(venv.action_space.sample())
        if "episode" in info:
            episodes.append(info["episode"]["l"].tolist())
    assert episodes == [[5, 5]]  # both truncated at max_cycles, then reset on the next step


def test_vector_env_reset_mask_and_bad_actions():
    venv = SafeSwarmVectorEnv(2, scenario="random", n_agents=3)
    _obs, _ = venv.reset(seed=1)
    venv.step(np.zeros(venv.action_space.shape))
    states = venv.states()
    again, info = venv.reset(seed=[None, 5], options={"reset_mask": np.array([False, True])})
    np.testing.assert_array_equal(venv.states()[0], states[0])  # swarm 0 untouched
    assert info["_cost"].tolist() == [False, True]
    fresh, _ = SafeSwarmVectorEnv(1, scenario="random", n_agents=3).reset(seed=5)
    np.testing.assert_allclose(again[1], fresh[0])
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((2, 5)))
    with pytest.raises(ValueError, match=r"swarms \[1\]"):
        venv.step(np.array([np.zeros(6), np.full(6, np.nan)]))
    with pytest.raises(ValueError, match="max_episode_steps"):
        SafeSwarmVectorEnv(2, max_episode_steps=0)
    with pytest.raises(TypeError, match="unexpected keyword argument 'scenaro'"):
        SafeSwarmVectorEnv(2, scenaro="random")


# ---------------------------------------------------------------------- PettingZoo registry


def test_pettingzoo_registry_parallel_and_aec():
    parallel = pettingzoo.make("parallel", safe_swarm_env.GYM_ID, scenario="line", max_cycles=5)
    assert isinstance(parallel, safe_swarm_env.SafeSwarmParallelEnv) and parallel.options.max_cycles == 5
    parallel_api_test(parallel, num_cycles=10)
    aec = pettingzoo.make("aec", safe_swarm_env.GYM_ID, scenario="line", max_cycles=5)
    aec.reset(seed=0)
    assert aec.agent_selection == "robot_0" and aec.num_agents == 5


def test_pettingzoo_max_cycles_test():
    max_cycles_test(safe_swarm_v0)


# ---------------------------------------------------------------------- Safety-Gymnasium step


def test_safety_gymnasium_six_value_step():
    env = safe_swarm_env.safety_env(scenario="two_robots", shield="none", max_cycles=200)
    env.reset(seed=0)
    costs = []
    terminated = truncated = False
    while not (terminated or truncated):
        _obs, reward, cost, terminated, truncated, info = env.step(np.ones(env.action_space.shape))
        assert isinstance(cost, float) and cost == info["cost"] and isinstance(reward, float)
        costs.append(cost)
    assert truncated and max(costs) == 1.0  # unshielded, the robots collide

    multi = safe_swarm_env.safety_parallel_env(scenario="two_robots", shield="none", max_cycles=200)
    multi.reset(seed=0)
    total = dict.fromkeys(multi.possible_agents, 0.0)
    while multi.agents:
        actions = {a: np.array([1.0, 0.0]) if a == "robot_0" else np.array([-1.0, 0.0]) for a in multi.agents}
        _observations, rewards, costs, _terminations, _truncations, infos = multi.step(actions)
        assert costs.keys() == rewards.keys() and all(costs[a] == infos[a]["cost"] for a in costs)
        for agent, cost in costs.items():
            total[agent] += cost
    assert min(total.values()) > 0  # each robot pays for its own collision


# ---------------------------------------------------------------------- finite bounds, SuperSuit


def test_observation_bounds_are_finite_and_hold():
    env = safe_swarm_env.parallel_env(scenario="random", disturbance="bounded", max_cycles=60)
    space = env.observation_space("robot_0")
    assert np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))
    observations, _ = env.reset(seed=3, options={"states": np.array([[500.0, 0.0, 3.0, 0.0]] * 6)})
    assert all(space.contains(o) for o in observations.values())  # clipped: far out and too fast
    observations, _ = env.reset(seed=3)
    while env.agents:
        observations, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
        assert all(space.contains(o) for o in observations.values())


def test_supersuit_normalize_obs_accepts_the_space():
    supersuit = pytest.importorskip("supersuit", reason="needs the train extra: pip install -e '.[train]'")
    env = supersuit.normalize_obs_v0(safe_swarm_env.parallel_env(scenario="line", max_cycles=5))
    observations, _ = env.reset(seed=0)
    values = np.concatenate(list(observations.values()))
    assert np.all(values >= 0.0) and np.all(values <= 1.0)


# ---------------------------------------------------------------------- TorchRL and BenchMARL


def test_torchrl_pettingzoo_wrapper_checks_and_rolls_out():
    pytest.importorskip("torchrl", reason="needs the torchrl extra: pip install -e '.[torchrl]'")
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    env = PettingZooWrapper(env=safe_swarm_env.parallel_env(max_cycles=60), use_mask=False)
    check_env_specs(env)
    rollout = env.rollout(50)
    assert rollout.batch_size == (50,)
    assert rollout["next", "robot", "info", "cost"].shape == (50, 6)
    assert set(rollout["next", "robot", "info", "shield_status"].unique().tolist()) <= {0.0, 1.0, 2.0, 3.0}


def test_torchrl_gym_env_checks_and_rolls_out():
    pytest.importorskip("torchrl", reason="needs the torchrl extra: pip install -e '.[torchrl]'")
    from torchrl.envs.libs.gym import GymEnv
    from torchrl.envs.utils import check_env_specs

    env = GymEnv(safe_swarm_env.GYM_ID, max_cycles=60)  # probes frameskip=, recovers from the TypeError
    check_env_specs(env)
    assert env.rollout(50).batch_size == (50,)


def test_benchmarl_tasks_cover_the_scenarios():
    pytest.importorskip("benchmarl", reason="needs the benchmarl extra: pip install -e '.[benchmarl]'")
    from safe_swarm_env.benchmarl_task import SafeSwarmTask

    assert [t.name.lower() for t in SafeSwarmTask] == list(SCENARIOS)


def test_benchmarl_mappo_runs_one_iteration(tmp_path):
    pytest.importorskip("benchmarl", reason="needs the benchmarl extra: pip install -e '.[benchmarl]'")
    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    from safe_swarm_env.benchmarl_task import SafeSwarmTask

    config = ExperimentConfig.get_from_yaml()
    config.max_n_iters = 1
    config.on_policy_collected_frames_per_batch = 60
    config.on_policy_n_envs_per_worker = 1
    config.on_policy_n_minibatch_iters = 1
    config.on_policy_minibatch_size = 30
    config.evaluation = False
    config.loggers = []
    config.create_json = False
    config.checkpoint_interval = 0
    config.checkpoint_at_end = False
    config.render = False
    config.save_folder = str(tmp_path)
    experiment = Experiment(
        task=SafeSwarmTask.BILLIARD.get_task({"max_cycles": 30}),
        algorithm_config=MappoConfig.get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=0,
        config=config,
    )
    experiment.run()
    assert experiment.n_iters_performed == 1 and experiment.total_frames == 60
