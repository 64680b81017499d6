"""The swarm-feature learned policy: permutation-invariant features, the bounded residual on PD, the
shipped checkpoint on every scenario it supports (success, zero cost), refusals, a tiny training run."""

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import safe_swarm_env
from agents import make_policy
from agents.features import SwarmTask, feature_dim, feature_names, residual_command, robot_features
from safe_swarm_env.formation import FormationGraph

pytest.importorskip("stable_baselines3")

from agents.learned import META_KEY, SwarmPolicy, shipped_checkpoint
from train.evaluate import run_episode

ROOT = Path(__file__).resolve().parents[1]


def _moving_scene(scenario: str, n_agents=None, seed: int = 2, steps: int = 40):
    env = safe_swarm_env.parallel_env(scenario=scenario, n_agents=n_agents)
    observations, _ = env.reset(seed=seed)
    pd = make_policy("pd", env)
    for _ in range(steps):  # moving robots, so rates and relative velocities count
        observations, *_ = env.step(pd(observations))
    return env


def _relabelled(scenario, perm: np.ndarray):
    """The same scene with robot k renamed perm^-1(k): row r of the new scene is robot perm[r]."""
    inverse = np.argsort(perm)
    edges = inverse[scenario.graph.edges]
    graph = FormationGraph(edges, scenario.graph.offsets, scenario.n_agents)
    anchors = {int(inverse[k]): p for k, p in scenario.anchors.items()}
    return replace(scenario, states=scenario.states[perm], graph=graph, goals=scenario.goals[perm], anchors=anchors)


@pytest.mark.parametrize(("scenario", "n_agents"), [("billiard", None), ("random", 8), ("circle", 6)])
def test_features_are_permutation_invariant(scenario, n_agents):
    env = _moving_scene(scenario, n_agents)
    base = env.unwrapped
    states = base.state()
    scene = replace(base.scenario, states=states)
    sd, bound = base.shield_config.safe_distance, base.shield_config.a_max
    features, prior, gate = robot_features(states, SwarmTask.from_scenario(scene, sd, bound))
    perm = np.random.default_rng(0).permutation(base.n)
    other = _relabelled(scene, perm)
    f2, p2, g2 = robot_features(other.states, SwarmTask.from_scenario(other, sd, bound))
    np.testing.assert_allclose(f2, features[perm], atol=1e-5)  # each robot sees the same, whatever its name
    np.testing.assert_allclose(p2, prior[perm], atol=1e-9)
    np.testing.assert_array_equal(g2, gate[perm])


def test_features_have_one_size_for_every_swarm_and_the_prior_is_pd():
    for scenario, n in [("billiard", None), ("antipodal", 4), ("antipodal", 16), ("line", 5), ("random", 12)]:
        env = _moving_scene(scenario, n, steps=5)
        base = env.unwrapped
        task = SwarmTask.from_scenario(base.scenario, base.shield_config.safe_distance, base.shield_config.a_max)
        features, prior, gate = robot_features(base.state(), task)
        assert features.shape == (base.n, feature_dim()) == (base.n, len(feature_names()))
        assert np.isfinite(features).all() and features.dtype == np.float32
        pd = make_policy("pd", env)(dict.fromkeys(base.agents))  # PD with the env's saturation
        np.testing.assert_allclose(prior, np.stack(list(pd.values())), atol=1e-12)
        assert ((gate >= 0) & (gate <= 1)).all()


def test_residual_is_bounded_and_off_in_formation():
    prior = np.array([[0.2, 0.1], [0.9, 0.0], [0.0, 0.0]])
    actions = np.array([[1.0, -1.0], [5.0, 5.0], [1.0, 1.0]])  # out-of-box actions are clipped to [-1, 1]
    gate = np.array([1.0, 1.0, 0.0])
    u = residual_command(prior, gate, actions, scale=0.6, bound=1.0)
    assert (np.hypot(*u.T) <= 1.0 + 1e-12).all()  # never beyond the action bound's norm
    np.testing.assert_allclose(u[0], [0.8, -0.5])
    np.testing.assert_array_equal(u[2], prior[2])  # gate 0: exactly PD
    # at the formation every gate is 0: the learned policy's command is the prior's, which at rest in the
    # formation is PD's (zero), so the rest point is PD's
    env = safe_swarm_env.parallel_env()
    env.reset(seed=0)
    goals = np.column_stack([env.scenario.goals, np.zeros((env.n, 2))])
    observations, _ = env.reset(seed=0, options={"states": goals})
    learned, pd = make_policy("learned", env)(observations), make_policy("pd", env)(observations)
    np.testing.assert_allclose(np.stack(list(learned.values())), np.stack(list(pd.values())), atol=1e-12)


def test_shipped_checkpoint_is_small_and_a_bounded_residual_on_the_orca_pd_prior():
    path = shipped_checkpoint()
    assert path.is_file() and path.stat().st_size < 1_000_000
    env = safe_swarm_env.parallel_env(scenario="antipodal", n_agents=8)  # an 8-robot env the old (67,) model refused
    policy = make_policy("learned", env)
    assert isinstance(policy, SwarmPolicy) and getattr(policy.model, META_KEY)["prior"] == "orca_pd"
    observations, _ = env.reset(seed=3)
    for _ in range(20):
        learned = np.stack(list(policy(observations).values()))
        pd = np.stack(list(make_policy("pd", env)(observations).values()))
        task = policy.task()
        features, prior, gate = robot_features(env.state(), task)  # the same state: the prior does not advance
        assert task.planner is not None and not task.planner.handed_over
        np.testing.assert_allclose(prior, task.planner.planner(env.state()), atol=1e-12)  # ORCA before a stall
        np.testing.assert_allclose(features[:, feature_names(planner=True).index("pd_cmd_x")], pd[:, 0], atol=1e-6)
        raw, _ = policy.model.predict(features, deterministic=True)
        expected = residual_command(prior, gate, raw, policy.residual_scale, policy.bound)
        np.testing.assert_allclose(learned, expected, atol=1e-12)  # prior + scale * gate * clip(action), bounded
        assert (np.hypot(*learned.T) <= policy.bound + 1e-9).all()
        observations, *_ = env.step(dict(zip(observations, learned, strict=True)))


# a few evaluation seeds per supported scenario: CI asserts success and zero cost, never speed
SHIPPED_CASES = [("billiard", None, 0), ("billiard", None, 1), ("antipodal", 8, 0), ("antipodal", 16, 0)]
SHIPPED_CASES += [("random", 8, 0), ("line", 5, 0), ("circle", 6, 0)]


@pytest.mark.parametrize(("scenario", "n_agents", "seed"), SHIPPED_CASES)
def test_shipped_checkpoint_reaches_the_formation_safely(scenario, n_agents, seed):
    env = safe_swarm_env.parallel_env(scenario=scenario, n_agents=n_agents, shield="cascaded")
    episode = run_episode(env, make_policy("learned", env), seed)
    assert episode["success"] and episode["cost"] == 0.0


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"scenario": "two_robots"}, "does not support scenario 'two_robots'"),
        ({"scenario": "crossing", "n_agents": 6}, "does not support scenario 'crossing'"),
        ({"scenario": "antipodal", "n_agents": 32}, r"supports scenario 'antipodal' with 4\.\.16 robots, not N = 32"),
        ({"action_type": "unicycle"}, "action_type='unicycle'"),
        ({"accel_bound": 0.5}, "action bound"),
    ],
)
def test_unsupported_envs_fail_with_a_clear_message(options, match):
    with pytest.raises(ValueError, match=match):
        make_policy("learned", safe_swarm_env.parallel_env(**options))


def test_tiny_swarm_training_is_safe_saves_and_loads(tmp_path):
    save = tmp_path / "swarm.zip"
    cmd = [sys.executable, "-m", "train.ppo", "--swarms", "billiard", "antipodal:4", "--total-timesteps", "1500"]
    cmd += ["--n-steps", "64", "--batch-size", "200", "--n-epochs", "1", "--max-steps", "100", "--no-progress-bar"]
    cmd += ["--eval-episodes", "1", "--eval-max-steps", "50", "--runs-dir", str(tmp_path / "runs")]
    cmd += ["--save-path", str(save), "--seed", "3", "--time-penalty", "0.01"]
    result = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "train_cost=0.0" in result.stdout  # no violation while training behind the cascaded shield
    (run,) = (tmp_path / "runs").iterdir()
    assert list(run.rglob("events.out.tfevents.*")) and len((run / "episodes.csv").read_text().splitlines()) > 1
    env = safe_swarm_env.parallel_env(scenario="antipodal", n_agents=4, max_steps=50)
    assert isinstance(make_policy(save, env), SwarmPolicy)
    with pytest.raises(ValueError, match=r"4\.\.4 robots"):  # trained on N = 4 only
        make_policy(save, safe_swarm_env.parallel_env(scenario="antipodal", n_agents=8))


def _train_swarm_once(seed: int) -> dict:
    import torch

    from train.ppo import Args, build_model
    from train.vec_env import SwarmFeatureVecEnv

    torch.set_num_threads(1)
    args = Args(seed=seed, swarms=("billiard", "circle:4"), n_steps=16, batch_size=80, n_epochs=1, max_steps=40)
    vec = SwarmFeatureVecEnv(args.swarms, max_steps=args.max_steps, time_penalty=0.01)
    model = build_model(args, vec, tensorboard_log=None)
    model.learn(2 * 16 * vec.num_envs)
    return {k: v.clone() for k, v in model.policy.state_dict().items()}


def test_swarm_training_same_seed_same_parameters():
    first, second, other = _train_swarm_once(5), _train_swarm_once(5), _train_swarm_once(6)
    assert all(np.array_equal(first[k].numpy(), second[k].numpy()) for k in first)
    assert any(not np.array_equal(first[k].numpy(), other[k].numpy()) for k in first)


def test_swarm_vec_env_layout_and_training_seeds():
    from train.vec_env import TRAIN_SEED_BASE, SwarmFeatureVecEnv

    vec = SwarmFeatureVecEnv(["billiard", "antipodal:4"], max_steps=10)
    assert vec.num_envs == 10 and vec.observation_space.shape == (feature_dim(),)
    seeds = vec.seed(0)
    assert min(seeds) >= TRAIN_SEED_BASE  # no training scene is an evaluation scene (seeds 0..99, 10_000..)
    vec.reset()
    for step in range(10):
        _, rewards, dones, infos = vec.step(np.zeros((10, 2)))
        assert dones.all() == (step == 9)
    assert infos[0]["episode"]["scenario"] == "billiard:6" and infos[6]["episode"]["scenario"] == "antipodal:4"
    np.testing.assert_array_equal(rewards[:6], rewards[0])  # the team reward on every robot of a swarm
