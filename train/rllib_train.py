"""Scale-out: the same task (shared policy, residual on PD, shield on) through Ray RLlib's PPO.

RLlib sees the native parallel env through its ``ParallelPettingZooEnv`` wrapper; every robot maps
to the one policy ``"shared"`` (parameter sharing), and ``--num-env-runners`` processes collect
episodes in parallel (on one machine, or on a cluster with ``--address``). Needs the ``rllib``
extra (``ray[rllib]``). Example: ``python -m train.rllib_train --num-env-runners 4 --iterations 50``.
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from pettingzoo.utils import BaseParallelWrapper

import safe_swarm_env
from agents.learned import residual_command
from train.ppo import parse_dataclass

ENV_NAME = "safe_swarm_residual_pd"
POLICY_ID = "shared"


@dataclass(frozen=True)
class RLlibArgs:
    """Arguments of an RLlib training run (each field is a ``--kebab-case`` flag)."""

    iterations: int = 20
    """``algo.train()`` calls; each collects ``train_batch_size`` env steps."""
    num_env_runners: int = 2
    """Env-runner processes collecting episodes in parallel (0 = sample in the driver)."""
    scenario: str = "billiard"
    """Scenario (the parallel env's ``scenario`` option)."""
    shield: str = "cascaded"
    """Shield during training."""
    max_steps: int = 2000
    """Episode truncation [steps of 0.02 s]."""
    prior: str = "pd_pass_right"
    """Prior the policy is a residual on (agents.learned.PRIORS)."""
    residual_scale: float = 1.0
    """Command = clip(prior(obs) + residual_scale * gate * action)."""
    gate: bool = True
    """Gate the residual off inside the goal tolerance (agents.learned.residual_gate)."""
    train_batch_size: int = 2000
    """Env steps per iteration over all env runners (RLlib counts env steps; each is N robot transitions)."""
    minibatch_size: int = 1024
    """PPO minibatch."""
    num_epochs: int = 5
    """Passes over each batch."""
    lr: float = 3e-4
    """Adam step size."""
    gamma: float = 0.995
    """Discount."""
    seed: int = 1
    """Seed of RLlib (env runners seed their envs from it)."""
    address: str = ""
    """Ray cluster address ("auto" to join a running cluster); empty = start a local Ray instance."""
    num_cpus: int = 0
    """CPUs of the local Ray instance (0 = num_env_runners + 1)."""
    checkpoint_dir: str = "runs/rllib"
    """Where the final RLlib checkpoint goes (empty = no checkpoint)."""


class ResidualPrior(BaseParallelWrapper):
    """The agent's action is a residual on the hand-written prior, as in ``train.ppo``:
    command = clip(prior(obs) + residual_scale * gate(obs) * action) (``agents.learned.residual_command``)."""

    def __init__(self, env, prior: str = "pd_pass_right", residual_scale: float = 1.0, gate: bool = True) -> None:
        super().__init__(env)
        self.meta = {"prior": prior, "residual_scale": float(residual_scale), "gate": bool(gate)}
        self._last: dict = {}
        base = env.unwrapped
        space = base.action_space(base.possible_agents[0])
        self._low, self._high = space.low.astype(np.float64), space.high.astype(np.float64)

    def reset(self, seed=None, options=None):
        observations, infos = self.env.reset(seed=seed, options=options)
        self._last = observations
        return observations, infos

    def step(self, actions: dict):
        agents = list(actions)
        base = self.env.unwrapped
        obs = np.stack([self._last[a] for a in agents])
        residual = np.stack([np.asarray(actions[a], dtype=np.float64) for a in agents])
        commands = residual_command(obs, residual, base.n, base.options.k_robots, self.meta)
        commands = np.clip(commands, self._low, self._high)
        result = self.env.step(dict(zip(agents, commands, strict=True)))
        self._last = result[0]
        return result


def make_env(config: dict):
    """The RLlib env: native parallel env -> ResidualPrior -> RLlib's ParallelPettingZooEnv."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    config = dict(config)
    residual = {k: config.pop(k) for k in ("prior", "residual_scale", "gate") if k in config}
    return ParallelPettingZooEnv(ResidualPrior(safe_swarm_env.parallel_env(**config), **residual))


def build_config(args: RLlibArgs):
    """RLlib PPOConfig: one shared RLModule for every robot, several env runners."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    env_config = {
        "scenario": args.scenario,
        "shield": args.shield,
        "max_steps": args.max_steps,
        "prior": args.prior,
        "residual_scale": args.residual_scale,
        "gate": args.gate,
    }
    return (
        PPOConfig()
        .environment(ENV_NAME, env_config=env_config)
        .framework("torch")
        .env_runners(num_env_runners=args.num_env_runners, num_envs_per_env_runner=1, num_cpus_per_env_runner=1)
        .multi_agent(policies={POLICY_ID}, policy_mapping_fn=lambda agent_id, *_, **__: POLICY_ID)
        .rl_module(
            rl_module_spec=MultiRLModuleSpec(
                rl_module_specs={POLICY_ID: RLModuleSpec(model_config={"fcnet_hiddens": [64, 64]})}
            )
        )
        .training(
            train_batch_size_per_learner=args.train_batch_size,
            minibatch_size=args.minibatch_size,
            num_epochs=args.num_epochs,
            lr=args.lr,
            gamma=args.gamma,
        )
        .learners(num_learners=0)
        .debugging(seed=args.seed)
    )


def train(args: RLlibArgs) -> list[dict]:
    """Run ``iterations`` RLlib PPO iterations; returns one summary per iteration (also printed)."""
    import ray
    from ray.tune.registry import register_env

    if not ray.is_initialized():
        if args.address:
            ray.init(address=args.address)
        else:
            ray.init(num_cpus=args.num_cpus or args.num_env_runners + 1, include_dashboard=False)
    register_env(ENV_NAME, make_env)
    algo = build_config(args).build_algo()
    history = []
    start = time.time()
    try:
        for iteration in range(args.iterations):
            result = algo.train()
            runners = result.get("env_runners", {})
            summary = {
                "iteration": iteration + 1,
                "wall_s": round(time.time() - start, 1),
                "env_steps": int(runners.get("num_env_steps_sampled_lifetime", 0)),
                "episodes": int(runners.get("num_episodes_lifetime", 0)),
                "episode_return_mean": float(runners.get("episode_return_mean", float("nan"))),
            }
            history.append(summary)
            print(" ".join(f"{k}={v}" for k, v in summary.items()), flush=True)
        if args.checkpoint_dir:
            path = Path(args.checkpoint_dir).resolve()
            path.mkdir(parents=True, exist_ok=True)
            algo.save_to_path(str(path))
            print(f"checkpoint -> {path}; run args {asdict(args)}")
    finally:
        algo.stop()
    return history


def main(argv: list[str] | None = None) -> None:
    train(parse_dataclass(RLlibArgs, argv, __doc__))


if __name__ == "__main__":
    from safe_swarm_env.extras import exit_on_missing_extra

    with exit_on_missing_extra("python -m train.rllib_train"):  # a missing extra: one line naming it
        main(sys.argv[1:])
