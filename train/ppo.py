"""PPO with parameter sharing behind the cascaded shield: one policy, every robot a VecEnv entry.

CleanRL-style single entry. ``--swarms NAME[:N] ...`` trains the swarm-feature policy that ships as
``agents/checkpoints/swarm_ppo.zip`` (a bounded residual over ``agents.features`` on the ORCA->PD prior
of ``agents.prior``, ``--swarm-prior orca_pd``, or on PD, ``--swarm-prior pd``; any swarm size; the
README's "A learned nominal policy" gives the exact command: 840 s, seed 2). Without
``--swarms`` it trains the legacy policy on the env's observation of one scenario, a residual on a
hand-written prior: PD (15) plus a pass-on-the-right deadlock breaker (``--prior pd`` for PD alone,
``--prior none`` from scratch); see ``agents.learned`` and ``train.vec_env``.
TensorBoard: ``tensorboard --logdir runs``.
"""

from __future__ import annotations

import argparse
import ast
import csv
import dataclasses
import inspect
import itertools
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Args:
    """Arguments of a training run (each field is a ``--kebab-case`` flag)."""

    exp_name: str = "billiard_ppo"
    """Name of the run; logs and checkpoints go to ``runs/{exp_name}__{seed}__{unix time}``."""
    seed: int = 1
    """Seed of torch, numpy, the action sampling and the training scenes (env e resets with seed + e)."""
    scenario: str = "billiard"
    """Scenario to train on (the parallel env's ``scenario`` option)."""
    shield: str = "cascaded"
    """Shield during training: "cascaded", "fl_qp2" or "none"."""
    n_envs: int = 4
    """Swarms stepped as one batch; the VecEnv has n_envs * N entries (one per robot)."""
    max_steps: int = 2000
    """Episode truncation during training [steps of 0.02 s] (evaluation uses the env default, 4000)."""
    prior: str = "pd_pass_right"
    """Prior the policy is a residual on (agents.learned.PRIORS): "pd_pass_right", "pd" or "none" (from scratch)."""
    residual_scale: float = 1.0
    """Command = clip(prior(obs) + residual_scale * gate * action) [m/s^2 per unit action]."""
    gate: bool = True
    """Gate the residual off inside the goal tolerance (agents.learned.residual_gate): it cannot move the rest point."""
    total_timesteps: int = 4_000_000
    """Robot transitions to train for (env steps x N x n_envs)."""
    learning_rate: float = 3e-4
    """Adam step size."""
    n_steps: int = 256
    """Rollout length per VecEnv entry between updates (a batch is n_steps * n_envs * N transitions)."""
    batch_size: int = 768
    """Minibatch size of the PPO update."""
    n_epochs: int = 5
    """Passes over each rollout."""
    gamma: float = 0.995
    """Discount (0.995: a 4 s horizon at dt = 0.02 s)."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_range: float = 0.2
    """PPO ratio clip."""
    ent_coef: float = 0.0
    """Entropy bonus."""
    log_std_init: float = -2.0
    """Initial log std of the Gaussian policy (std 0.14 on the residual: explore near the prior)."""
    swarms: tuple[str, ...] = ()
    """Train the swarm-feature policy (``agents.features``, any N) on these swarms, ``NAME`` or ``NAME:N``
    each (one parallel env per swarm); empty = the env-observation policy on ``scenario`` (67 for billiard)."""
    swarm_prior: str = "orca_pd"
    """Swarm-feature runs: the prior of the residual, "orca_pd" (ORCA handing over to PD, agents.prior) or "pd"."""
    time_penalty: float = 0.0
    """Swarm-feature runs: subtracted from the team reward every step until the episode ends."""
    cost_penalty: float = 0.0
    """Swarm-feature runs: subtracted per step from robot i's reward while it is in a violation (safe-RL penalty)."""
    zero_init_residual: bool = True
    """Start the policy's mean action at exactly 0 (action layer zeroed): the untrained policy is its prior."""
    net_arch: tuple[int, ...] = (64, 64)
    """Hidden layers of the policy and value networks."""
    time_budget_s: float = 0.0
    """Stop training after this wall time [s] even before total_timesteps (0 = no limit)."""
    init_from: str = ""
    """Continue training this saved swarm-feature model (its parameters; the new run's budget adds to its own)."""
    checkpoint_freq: int = 100_000
    """Save a checkpoint every this many robot transitions."""
    eval_episodes: int = 20
    """Deterministic evaluation episodes after training (seeds eval_seed, eval_seed + 1, ...)."""
    eval_max_steps: int = 4000
    """Truncation of the evaluation episodes [steps] (the env default)."""
    eval_seed: int = 10_000
    """First seed of the final evaluation (disjoint from the training seeds)."""
    save_path: str = ""
    """Also copy the final model here (e.g. agents/checkpoints/billiard_ppo.zip); empty = only in the run dir."""
    curve_path: str = ""
    """Also plot the learning curve (episode return and success vs transitions) here, e.g. docs/training_curve.png."""
    runs_dir: str = "runs"
    """Root of TensorBoard logs, checkpoints and the episode log (episodes.csv)."""
    progress_bar: bool = True
    """SB3's progress bar (tqdm + rich)."""
    torch_threads: int = 1
    """torch.set_num_threads: 1 keeps the run to one core on a shared machine."""

    def __post_init__(self) -> None:
        positive = ("n_envs", "max_steps", "eval_max_steps", "total_timesteps", "n_steps", "batch_size", "n_epochs")
        for name in (*positive, "torch_threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.residual_scale > 0:
            raise ValueError(f"residual_scale must be > 0, got {self.residual_scale}")


def field_docs(cls) -> dict[str, str]:
    """The docstring under each dataclass field, read from the source (what tyro does, without tyro)."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body
    docs = {}
    for node, after in itertools.pairwise(body):
        if isinstance(node, ast.AnnAssign) and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant):
            docs[node.target.id] = str(after.value.value)
    return docs


def parse_dataclass(cls, argv: list[str] | None = None, description: str | None = None):
    """An instance of the dataclass ``cls`` from the command line: one flag per field, its docstring as help."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default, help=docs[f.name])
        elif f.name == "net_arch":
            parser.add_argument(flag, type=int, nargs="+", default=list(f.default), help=docs[f.name])
        elif str(f.type).startswith("tuple[str"):
            parser.add_argument(flag, type=str, nargs="*", default=list(f.default), help=docs[f.name])
        else:
            kind = {"int": int, "float": float, "str": str}[str(f.type)]
            parser.add_argument(flag, type=kind, default=f.default, help=docs[f.name])
    values = vars(parser.parse_args(argv))
    for name, value in values.items():
        if isinstance(value, list):
            values[name] = tuple(value)
    return cls(**values)


def parse_args(argv: list[str] | None = None) -> Args:
    """Args of this script from the command line."""
    return parse_dataclass(Args, argv, __doc__)


def make_callbacks(run_dir: Path, args: Args, vec_env):
    """Episode log (CSV + TensorBoard: cost, success) and periodic checkpoints."""
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback

    class EpisodeLog(BaseCallback):
        """Writes every finished episode to episodes.csv and logs cost and success to TensorBoard."""

        def _on_training_start(self) -> None:
            self._file = open(run_dir / "episodes.csv", "w", newline="")
            self._csv = csv.writer(self._file)
            self._csv.writerow(["timesteps", "wall_s", "return", "length", "cost", "success", "scenario"])
            self._t0 = time.time()
            self._recent: list[tuple[float, bool]] = []

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                episode = info.get("episode")
                if episode is None:
                    continue
                self._csv.writerow(
                    [
                        self.num_timesteps,
                        round(time.time() - self._t0, 2),
                        episode["r"],
                        episode["l"],
                        episode["cost"],
                        int(episode["success"]),
                        episode.get("scenario", args.scenario),
                    ]
                )
                self._file.flush()
                self._recent = [*self._recent[-19:], (episode["cost"], episode["success"])]
                self.logger.record("rollout/ep_cost_mean", float(np.mean([c for c, _ in self._recent])))
                self.logger.record("rollout/success_rate", float(np.mean([s for _, s in self._recent])))
                if "intervention" in episode:
                    self._interventions = [*getattr(self, "_interventions", [])[-19:], episode["intervention"]]
                    self.logger.record("safety/shield_intervention", float(np.mean(self._interventions)))
            self.logger.record("safety/total_cost", vec_env.total_cost)
            return not (args.time_budget_s and time.time() - self._t0 > args.time_budget_s)

        def _on_training_end(self) -> None:
            self._file.close()

    every = max(args.checkpoint_freq // vec_env.num_envs, 1)
    checkpoints = CheckpointCallback(every, str(run_dir / "checkpoints"), name_prefix=args.exp_name)
    return CallbackList([EpisodeLog(), checkpoints])


def plot_curve(episodes_csv: Path, path: Path, title: str = "") -> None:
    """Learning curve of a run from its episodes.csv: team return per episode (and a moving mean),
    the success of the stochastic training episodes and the cumulative training cost."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(episodes_csv) as f:
        rows = list(csv.DictReader(f))
    steps = np.array([float(r["timesteps"]) for r in rows])
    returns = np.array([float(r["return"]) for r in rows])
    cost = np.cumsum([float(r["cost"]) for r in rows])
    success = np.array([float(r["success"]) for r in rows])
    window = max(1, min(20, len(rows) // 5))
    smooth = np.convolve(returns, np.ones(window) / window, mode="valid")
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 3.4))
    ax.plot(steps / 1e6, returns, ".", alpha=0.3, label="episode")
    ax.plot(steps[window - 1 :] / 1e6, smooth, label=f"mean of {window}")
    ax.set_xlabel("robot transitions [M]")
    ax.set_ylabel("team return")
    ax.legend(fontsize=8)
    ax.set_title(title or episodes_csv.parent.name, fontsize=9)
    rate = np.convolve(success, np.ones(window) / window, mode="valid")
    ax2.plot(steps[window - 1 :] / 1e6, rate, label=f"success of the last {window} (stochastic policy)")
    ax2.plot(steps / 1e6, cost / max(len(rows), 1), label="cumulative training cost / episodes")
    ax2.set_xlabel("robot transitions [M]")
    ax2.set_ylim(-0.05, 1.05)
    ax2.legend(fontsize=8)
    ax2.set_title(f"training cost: {cost[-1]:.0f} robot-steps in violation over {len(rows)} episodes", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def build_model(args: Args, vec_env, tensorboard_log: str | None):
    """The PPO model with the shared MLP policy; its metadata tells ``LearnedPolicy`` how to act."""
    from stable_baselines3 import PPO

    from agents.formation import PD_ANCHOR_GAIN, PD_DAMPING, PD_GAIN
    from agents.learned import META_KEY

    model = PPO(
        "MlpPolicy",
        vec_env,
        learning_rate=args.learning_rate,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        n_epochs=args.n_epochs,
        gamma=args.gamma,
        gae_lambda=args.gae_lambda,
        clip_range=args.clip_range,
        ent_coef=args.ent_coef,
        policy_kwargs={"net_arch": list(args.net_arch), "log_std_init": args.log_std_init},
        tensorboard_log=tensorboard_log,
        seed=args.seed,
        device="cpu",
        verbose=0,
    )
    if args.swarms:
        from agents.features import K_OBSTACLES, K_ROBOTS
        from agents.learned import SWARM_FEATURES, SWARM_PLANNER_FEATURES

        meta = {
            "features": SWARM_PLANNER_FEATURES if args.swarm_prior == "orca_pd" else SWARM_FEATURES,
            "prior": args.swarm_prior,
            "residual_scale": args.residual_scale,
            "gate": True,
            "k_robots": K_ROBOTS,
            "k_obstacles": K_OBSTACLES,
            "accel_bound": vec_env.bound,
            "pd_gains": {"gain": PD_GAIN, "anchor_gain": PD_ANCHOR_GAIN, "damping": PD_DAMPING},
            "swarms": [[name, int(n)] for (name, _), n in zip(vec_env.specs, vec_env.sizes, strict=True)],
            "trained_with_shield": args.shield,
            "time_penalty": args.time_penalty,
            "cost_penalty": args.cost_penalty,
        }
        setattr(model, META_KEY, meta)
        return model
    meta = {
        "prior": args.prior,
        "residual_scale": args.residual_scale,
        "gate": args.gate,
        "pd_gains": {"gain": PD_GAIN, "anchor_gain": PD_ANCHOR_GAIN, "damping": PD_DAMPING},
        "scenario": args.scenario,
        "trained_with_shield": args.shield,
    }
    setattr(model, META_KEY, meta)  # SB3 saves instance attributes into the zip's data
    return model


def train(args: Args) -> dict:
    """Train, save, evaluate deterministically; returns a summary (also printed)."""
    import torch

    from agents.learned import make_learned_policy
    from train.evaluate import evaluate
    from train.vec_env import ResidualVecEnv, SwarmFeatureVecEnv

    torch.set_num_threads(args.torch_threads)
    run_dir = Path(args.runs_dir) / f"{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir.mkdir(parents=True, exist_ok=True)
    if args.swarms:
        vec_env = SwarmFeatureVecEnv(
            args.swarms,
            shield=args.shield,
            max_steps=args.max_steps,
            residual_scale=args.residual_scale,
            time_penalty=args.time_penalty,
            cost_penalty=args.cost_penalty,
            prior=args.swarm_prior,
        )
    else:
        vec_env = ResidualVecEnv(
            args.n_envs,
            prior=args.prior,
            residual_scale=args.residual_scale,
            gate=args.gate,
            scenario=args.scenario,
            shield=args.shield,
            max_steps=args.max_steps,
        )
    model = build_model(args, vec_env, tensorboard_log=str(run_dir))
    if args.zero_init_residual:
        import torch

        with torch.no_grad():  # mean action 0 everywhere: PPO starts from the prior, not a random residual
            model.policy.action_net.weight.zero_()
            model.policy.action_net.bias.zero_()
    if args.init_from:
        from agents.learned import load_model

        model.policy.load_state_dict(load_model(args.init_from).policy.state_dict())
    start = time.time()
    model.learn(
        args.total_timesteps,
        callback=make_callbacks(run_dir, args, vec_env),
        progress_bar=args.progress_bar,
        tb_log_name="tb",
    )
    wall = time.time() - start
    path = run_dir / f"{args.exp_name}.zip"
    model.save(path)
    if args.save_path:
        Path(args.save_path).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, args.save_path)

    if args.curve_path:
        plot_curve(run_dir / "episodes.csv", Path(args.curve_path), f"{args.exp_name}, seed {args.seed}, {wall:.0f} s")

    # final deterministic evaluation of the saved file, through the same door users take
    import safe_swarm_env

    scenario, n_agents = vec_env.specs[0] if args.swarms else (args.scenario, None)
    env = safe_swarm_env.parallel_env(
        scenario=scenario, n_agents=n_agents, shield=args.shield, max_steps=args.eval_max_steps
    )
    policy = make_learned_policy(str(path), env)
    seeds = range(args.eval_seed, args.eval_seed + args.eval_episodes)
    summary = evaluate(env, policy, seeds, progress=False)
    summary.update(
        {
            "train_wall_s": round(wall, 1),
            "train_timesteps": int(model.num_timesteps),
            "train_episodes": vec_env.episodes,
            "train_cost": vec_env.total_cost,
            "model": str(path),
            "run_dir": str(run_dir),
        }
    )
    print(" ".join(f"{k}={v}" for k, v in summary.items()))
    vec_env.close()
    return summary


def main(argv: list[str] | None = None) -> None:
    train(parse_args(argv))


if __name__ == "__main__":
    from safe_swarm_env.extras import exit_on_missing_extra

    with exit_on_missing_extra("python -m train.ppo"):  # a missing extra: one line naming it
        main(sys.argv[1:])
