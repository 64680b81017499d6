"""Training and evaluation: a tiny PPO run as a subprocess, determinism, the shared VecEnv, RLlib, the table."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import safe_swarm_env
from agents import make_policy

pytest.importorskip("stable_baselines3")

from train.evaluate import main as evaluate_main
from train.evaluate import run_episode
from train.ppo import Args, build_model, parse_args
from train.vec_env import ResidualVecEnv

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--n-steps", "64", "--batch-size", "192", "--n-epochs", "1", "--max-steps", "100"]


def test_training_smoke_saves_reloads_and_evaluates(tmp_path):
    save = tmp_path / "model.zip"
    cmd = [sys.executable, "-m", "train.ppo", "--total-timesteps", "2400", *TINY, "--checkpoint-freq", "1000"]
    cmd += ["--eval-episodes", "1", "--eval-max-steps", "100", "--runs-dir", str(tmp_path / "runs")]
    cmd += ["--save-path", str(save), "--no-progress-bar", "--seed", "3"]
    result = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "train_cost=0.0" in result.stdout  # no violation while training behind the cascaded shield
    (run,) = (tmp_path / "runs").iterdir()
    assert list((run / "checkpoints").glob("*.zip"))
    assert list(run.rglob("events.out.tfevents.*"))
    assert len((run / "episodes.csv").read_text().splitlines()) > 1  # 100-step episodes finished
    env = safe_swarm_env.parallel_env(max_steps=50)
    episode = run_episode(env, make_policy(save, env), seed=0)
    assert episode["steps"] == 50 and episode["safe"]


def _train_once(seed: int) -> dict:
    import torch

    torch.set_num_threads(1)
    args = Args(seed=seed, n_envs=1, n_steps=32, batch_size=96, n_epochs=2, max_steps=50)
    vec = ResidualVecEnv(args.n_envs, prior=args.prior, max_steps=args.max_steps)
    model = build_model(args, vec, tensorboard_log=None)
    model.learn(2 * 32 * vec.num_envs)
    return {k: v.clone() for k, v in model.policy.state_dict().items()}


def test_same_seed_same_parameters():
    first, second, other = _train_once(5), _train_once(5), _train_once(6)
    assert all(np.array_equal(first[k].numpy(), second[k].numpy()) for k in first)
    assert any(not np.array_equal(first[k].numpy(), other[k].numpy()) for k in first)


def test_vec_env_shares_one_policy_over_robots_and_ends_episodes_together():
    vec = ResidualVecEnv(2, max_steps=20)
    assert vec.num_envs == 12 and vec.observation_space.shape == (67,)  # 2 swarms x 6 robots
    vec.seed(0)
    vec.reset()
    rng = np.random.default_rng(0)
    for step in range(20):
        _, rewards, dones, infos = vec.step(rng.uniform(-1, 1, (12, 2)))
        assert dones.all() == (step == 19) and dones.any() == (step == 19)
    assert all(info["TimeLimit.truncated"] for info in infos)
    assert infos[0]["episode"]["l"] == 20 and "episode" not in infos[1]
    np.testing.assert_array_equal(rewards[:6], rewards[0])  # the team reward on every robot
    assert vec.total_cost == 0.0  # random residuals, still no violation behind the cascaded shield


def test_parse_args_flags_and_help():
    args = parse_args(["--total-timesteps", "10", "--net-arch", "32", "32", "--no-progress-bar"])
    assert args.total_timesteps == 10 and args.net_arch == (32, 32) and not args.progress_bar
    with pytest.raises(ValueError, match="n_envs"):
        Args(n_envs=0)


def test_quick_evaluation_writes_table_and_plot(tmp_path):
    rows = evaluate_main(
        ["--quick", "--workers", "1", "--policies", "pd", "prior", "--shields", "cascaded", "--out-dir", str(tmp_path)]
    )
    assert set(rows) == {("pd", "cascaded"), ("prior", "cascaded")}
    table = (tmp_path / "evaluation.md").read_text()
    assert "| pd | cascaded |" in table and (tmp_path / "evaluation.png").stat().st_size > 0


def test_collisions_are_counted_without_a_shield():
    env = safe_swarm_env.parallel_env(shield="none", max_steps=700)
    episode = run_episode(env, make_policy("pd", env), seed=0)
    assert episode["collisions"] > 0 and not episode["safe"]


def test_rllib_one_iteration_with_two_env_runners(tmp_path):
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.rllib")
    from train.rllib_train import RLlibArgs, train

    args = RLlibArgs(
        iterations=1,
        num_env_runners=2,
        max_steps=50,
        train_batch_size=200,
        minibatch_size=100,
        num_epochs=1,
        checkpoint_dir=str(tmp_path / "rllib"),
    )
    try:
        (summary,) = train(args)
    finally:
        ray.shutdown()
    assert summary["env_steps"] >= 200 and summary["episodes"] >= 2
    assert np.isfinite(summary["episode_return_mean"])
    assert any((tmp_path / "rllib").iterdir())
