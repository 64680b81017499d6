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
from stable_baselines3.common.vec_env import VecEnvWrapper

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
        self._low, self._high = inner._action_low, inner._action_high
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
