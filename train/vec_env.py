"""The training VecEnv: the batched swarms of ``safe_swarm_env.vector`` with the action as a residual.

Parameter sharing comes from ``safe_swarm_env.vector.vector_env`` (B swarms x N robots = B N VecEnv
entries, one batched shield call per step; 2.4x the throughput of stepping B parallel envs, and
cleaner than SuperSuit's pettingzoo_env_to_vec_env_v1 + concat_vec_envs_v1, which would turn each
robot into its own agent slot to bookkeep). This wrapper adds what training needs on top: the
residual-on-prior action and episode statistics (return, length, cost, success).
"""

from __future__ import annotations

import time

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from agents.learned import PRIORS, residual_command


class ResidualVecEnv(VecEnvWrapper):
    """``vector_env(n_envs, **env_options)`` whose action is a residual on a hand-written prior.

    ``prior`` (``agents.learned.PRIORS``, computed from each robot's own observation): the agent's
    action r in [-1, 1]^2 becomes the command clip(prior(obs) + residual_scale g r) with
    g = ``agents.learned.residual_gate`` (1 when ``gate`` is False); ``prior="none"``,
    ``residual_scale=1``, ``gate=False``: the action is the command. The same transform is what
    ``agents.learned.LearnedPolicy`` applies at deployment (the model's metadata records it).

    The first robot of a finished swarm carries ``episode = {r, l, t, cost, success}`` in its info
    (team return, length, wall time [s], robot-steps in violation, formation reached), which SB3's
    logger and ``train.ppo``'s episode log read; ``total_cost`` sums the cost of every step taken.
    """

    def __init__(
        self,
        n_envs: int = 1,
        prior: str = "pd_pass_right",
        residual_scale: float = 1.0,
        gate: bool = True,
        **env_options,
    ) -> None:
        from safe_swarm_env.vector import vector_env

        if prior not in PRIORS:
            raise ValueError(f"prior must be one of {PRIORS}, got {prior!r}")
        if not residual_scale > 0:
            raise ValueError(f"residual_scale must be > 0, got {residual_scale}")
        super().__init__(vector_env(n_envs, **env_options))
        inner = self.venv
        self.n = inner.n_agents
        self.k_robots = inner.options.k_robots
        self.meta = {"prior": prior, "residual_scale": float(residual_scale), "gate": bool(gate)}
        self._low, self._high = inner.action_low, inner.action_high
        self._obs: np.ndarray | None = None
        self._stats = np.zeros((n_envs, 3))  # per swarm: return, length, cost
        self._t0 = np.full(n_envs, time.time())
        self.total_cost = 0.0
        self.episodes = 0

    def commands(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Commands (B N, 2) sent to the swarms for agent actions (B N, 2) at observations (B N, obs_dim)."""
        return np.clip(residual_command(obs, actions, self.n, self.k_robots, self.meta), self._low, self._high)

    def reset(self) -> np.ndarray:
        self._obs = self.venv.reset()
        self._stats[:] = 0.0
        self._t0[:] = time.time()
        return self._obs

    def step_async(self, actions: np.ndarray) -> None:
        self.venv.step_async(self.commands(self._obs, actions))

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        n = self.n
        cost = np.array([info["cost"] for info in infos]).reshape(-1, n).sum(axis=1)  # (B,)
        self.total_cost += float(cost.sum())
        self._stats += np.column_stack([rewards[::n], np.ones(len(cost)), cost])
        for b in np.flatnonzero(dones[::n]):
            first = infos[b * n]
            r, length, c = self._stats[b]
            first["episode"] = {
                "r": float(r),
                "l": int(length),
                "t": round(time.time() - self._t0[b], 6),
                "cost": float(c),
                "success": not first["TimeLimit.truncated"],
            }
            self._stats[b] = 0.0
            self._t0[b] = time.time()
            self.episodes += 1
        self._obs = obs
        return obs, rewards, dones, infos


TRAIN_SEED_BASE = 1_000_000
"""Training scenes: swarm b of a run with seed s first resets with seed TRAIN_SEED_BASE + 1000 s + b, then
continues its generator, so no training scene is an evaluation scene (seeds 0..99 and 10_000..)."""


def parse_swarm(spec: str) -> tuple[str, int | None]:
    """``"antipodal:8"`` -> ("antipodal", 8); ``"billiard"`` -> ("billiard", None)."""
    name, _, size = spec.partition(":")
    if size and not size.isdigit():
        raise ValueError(f"swarm spec must be NAME or NAME:N, got {spec!r}")
    return name, int(size) if size else None


class SwarmFeatureVecEnv(VecEnv):
    """Swarms of any scenarios and sizes as one SB3 VecEnv over ``agents.features`` (parameter sharing).

    ``swarms``: specs ``NAME`` or ``NAME:N`` (``parse_swarm``), one ``safe_swarm_env.parallel_env``
    each; every robot of every swarm is one entry (swarm-major), so the entry count is the sum of
    their sizes. The observation of an entry is its robot's ``robot_features`` (built from the env's
    state and scene, not from its observation) and the action r in [-1, 1]^2 becomes the command
    ``agents.features.residual_command(u_PD, gate, r, residual_scale, bound)``: what ``SwarmPolicy``
    does at deployment.

    Reward of robot i: the env's team reward, minus ``time_penalty`` every step, minus
    ``cost_penalty`` times its own cost (1 while in a violation; the penalty run of the safe-RL
    comparison). Episodes end per swarm (formation reached or ``max_steps``) and auto-reset; the
    first robot of a finished swarm carries ``episode = {r, l, t, cost, success, intervention,
    scenario}`` in its info. ``total_cost`` counts every robot-step in violation since construction.
    """

    def __init__(
        self,
        swarms,
        shield: str = "cascaded",
        max_steps: int = 2000,
        residual_scale: float = 0.6,
        time_penalty: float = 0.0,
        cost_penalty: float = 0.0,
        k_robots: int = 4,
        k_obstacles: int = 3,
        prior: str = "pd",
    ) -> None:
        import safe_swarm_env
        from agents.features import SWARM_PRIORS, feature_dim

        if prior not in SWARM_PRIORS:
            raise ValueError(f"prior must be one of {SWARM_PRIORS}, got {prior!r}")
        self.prior = prior

        if not residual_scale > 0:
            raise ValueError(f"residual_scale must be > 0, got {residual_scale}")
        if time_penalty < 0 or cost_penalty < 0:
            raise ValueError("time_penalty and cost_penalty must be >= 0")
        self.specs = [parse_swarm(s) if isinstance(s, str) else tuple(s) for s in swarms]
        if not self.specs:
            raise ValueError("swarms must name at least one scenario")
        self.envs = [
            safe_swarm_env.parallel_env(scenario=name, n_agents=n, shield=shield, max_steps=max_steps)
            for name, n in self.specs
        ]
        self.sizes = [env.unwrapped.n for env in self.envs]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)])
        self.residual_scale, self.time_penalty, self.cost_penalty = float(residual_scale), time_penalty, cost_penalty
        self.k_robots, self.k_obstacles = k_robots, k_obstacles
        first = self.envs[0].unwrapped
        self.bound = float(first.options.accel_bound or first.shield_config.a_max)
        obs_space = spaces.Box(-np.inf, np.inf, (feature_dim(k_robots, k_obstacles, prior == "orca_pd"),), np.float32)
        act_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.render_mode = None
        super().__init__(int(self.offsets[-1]), obs_space, act_space)
        self._tasks: list = [None] * len(self.envs)
        self._priors = np.zeros((self.num_envs, 2))
        self._gates = np.zeros(self.num_envs)
        self._first_seeds: list[int | None] = [None] * len(self.envs)
        self._stats = np.zeros((len(self.envs), 4))  # return, length, cost, intervention
        self._t0 = np.full(len(self.envs), time.time())
        self._actions: np.ndarray | None = None
        self.total_cost = 0.0
        self.episodes = 0

    def seed(self, seed: int | None = None):
        seed = 0 if seed is None else int(seed)
        self._first_seeds = [TRAIN_SEED_BASE + 1000 * seed + b for b in range(len(self.envs))]
        return [s for s, n in zip(self._first_seeds, self.sizes, strict=True) for _ in range(n)]

    def _features(self, b: int) -> np.ndarray:
        from agents.features import robot_features

        env = self.envs[b].unwrapped
        features, prior, gate = robot_features(env.state(), self._tasks[b], self.k_robots, self.k_obstacles)
        lo, hi = self.offsets[b], self.offsets[b + 1]
        self._priors[lo:hi], self._gates[lo:hi] = prior, gate
        return features

    def _reset_swarm(self, b: int, seed: int | None) -> np.ndarray:
        from agents.features import SwarmTask

        env = self.envs[b]
        env.reset(seed=seed)
        base = env.unwrapped
        config = base.shield_config
        self._tasks[b] = SwarmTask.from_scenario(
            base.scenario, config.safe_distance, self.bound, prior=self.prior, config=config
        )
        self._stats[b] = 0.0
        self._t0[b] = time.time()
        return self._features(b)

    def reset(self) -> np.ndarray:
        obs = [self._reset_swarm(b, self._first_seeds[b]) for b in range(len(self.envs))]
        self._first_seeds = [None] * len(self.envs)
        return np.concatenate(obs)

    def commands(self, actions: np.ndarray) -> np.ndarray:
        """Commands (entries, 2) for actions (entries, 2) at the last observation."""
        from agents.features import residual_command

        return residual_command(self._priors, self._gates, actions, self.residual_scale, self.bound)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64)

    def step_wait(self):
        commands = self.commands(self._actions)
        obs, rewards, dones, infos = [], [], [], []
        for b, env in enumerate(self.envs):
            lo, hi = self.offsets[b], self.offsets[b + 1]
            agents = env.unwrapped.possible_agents
            _, reward, terminations, truncations, info = env.step(dict(zip(agents, commands[lo:hi], strict=True)))
            cost = np.array([info[a]["cost"] for a in agents])
            intervention = np.array([info[a]["shield_intervention"] for a in agents])
            team = reward[agents[0]] - self.time_penalty
            rewards.append(team - self.cost_penalty * cost)
            self.total_cost += float(cost.sum())
            self._stats[b] += [team, 1.0, cost.sum(), intervention.mean()]
            reached, truncated = any(terminations.values()), any(truncations.values())
            pairs = zip(cost.tolist(), intervention.tolist(), strict=True)
            robot_infos = [{"cost": c, "shield_intervention": s} for c, s in pairs]
            if reached or truncated:
                terminal = self._features(b)
                for k, item in enumerate(robot_infos):
                    item["terminal_observation"] = terminal[k]
                    item["TimeLimit.truncated"] = truncated and not reached
                r, length, c, s = self._stats[b]
                robot_infos[0]["episode"] = {
                    "r": float(r),
                    "l": int(length),
                    "t": round(time.time() - self._t0[b], 6),
                    "cost": float(c),
                    "success": bool(reached),
                    "intervention": float(s / length),
                    "scenario": f"{self.specs[b][0]}:{env.unwrapped.n}",
                }
                self.episodes += 1
                obs.append(self._reset_swarm(b, None))
            else:
                obs.append(self._features(b))
            dones.append(np.full(env.unwrapped.n, reached or truncated))
            infos.extend(robot_infos)
        return np.concatenate(obs), np.concatenate(rewards).astype(np.float32), np.concatenate(dones), infos

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def get_attr(self, attr_name: str, indices=None) -> list:
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        method = getattr(self, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
