"""B shielded swarms stepped as one stable-baselines3 VecEnv, one batched shield call per step.

``vector_env(num_envs=B, **options)`` is the parameter-sharing layout: one VecEnv entry per robot of
every swarm, swarm-major (entry ``b * N + i`` is robot i of swarm b), the spaces of one robot.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices

from shields import ShieldConfig
from shields.config import real_array

from .batch import SwarmBatch


class SwarmVecEnv(VecEnv):
    """``num_envs`` = B swarms of ``SafeSwarmParallelEnv`` x N robots = B N entries of one SB3 VecEnv.

    **Options**: those of ``SafeSwarmParallelEnv`` (a misspelt one is a ``TypeError``, a bad value a
    ``ValueError``), with ``action_type="acceleration"`` (the batched shield is the Cartesian cascade;
    unicycle actions are a ``ValueError``) and no rendering. Every swarm has the scenario's N robots; each draws its
    own scene (start, graph, obstacles) on reset.

    **Spaces**: ``observation_space`` and ``action_space`` are those of one robot (obs_dim float32,
    [a_x, a_y] float32); ``step`` takes actions (B N, 2) and returns observations (B N, obs_dim),
    rewards (B N,) float32 (the swarm's shared reward on each of its robots), dones (B N,) bool and
    B N info dicts with ``cost``, ``min_distance``, ``obstacle_clearance``, ``min_barrier``,
    ``shield_intervention``, ``shield_fallback`` as in the parallel env.

    **Step** (``batch.SwarmBatch``, shared with the Gymnasium ``SafeSwarmVectorEnv``): actions are
    clipped to the action space, all B swarms go through one
    ``CascadedCBFShield.filter_batch`` call (``shield="none"``: FL and the actuator box, batched),
    one exact dynamics step and one batched observation. Non-finite actions are a ``ValueError``.

    **Auto-reset** (SB3's contract): a swarm whose formation is reached (terminated) or whose
    ``max_cycles`` ran out (truncated) is reset inside ``step``; its robots' infos then carry
    ``terminal_observation`` (the last observation of the episode) and ``TimeLimit.truncated``,
    and the returned observations are the new episode's first.

    **Seeding**: ``seed(s)`` makes swarm b reset with seed ``s + b`` on the next ``reset()``; later
    episodes continue that swarm's generator, which also draws its disturbances. So swarm b runs
    exactly the episodes of ``parallel_env(**options)`` reset with seed ``s + b`` and then without a
    seed, with the same actions (equal up to the QP solver's tolerance: the batch is one QP).
    ``set_options({"states": (N, 4)})`` starts every swarm from the given states on the next reset.

    **Attributes**: ``n_swarms`` (B), ``n_agents`` (N), ``shield_config``; ``states()`` (B, N, 4)
    and ``obstacles`` (B, M, 3) of the running episodes; ``get_attr``/``set_attr``/``env_method``
    act on this object (there are no per-entry sub-envs).
    """

    def __init__(self, num_envs: int = 1, **options) -> None:
        self._batch = batch = SwarmBatch(num_envs, **options)
        self.render_mode = None
        self.options = batch.options
        self.shield_config: ShieldConfig = batch.shield_config
        self.shield = batch.shield
        self.dt = batch.dt
        self.n_swarms, self.n_agents = batch.n_swarms, batch.n_agents
        self._layout = batch.layout
        self.action_low, self.action_high = batch.action_low, batch.action_high  # (2,) the action box
        prototype = batch.prototype
        agent = prototype.possible_agents[0]
        super().__init__(
            self.n_swarms * self.n_agents, prototype.observation_space(agent), prototype.action_space(agent)
        )
        self._swarm_seeds: list[int | None] = [None] * self.n_swarms
        self._actions: np.ndarray | None = None
        self._running = False

    # ------------------------------------------------------------------ VecEnv API
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Swarm b takes ``seed + b`` at the next reset; returns the seed of each entry (its swarm's)."""
        if seed is None:
            seed = int(np.random.default_rng().integers(0, np.iinfo(np.uint32).max))
        self._swarm_seeds = [seed + b for b in range(self.n_swarms)]
        self._seeds = list(np.repeat(self._swarm_seeds, self.n_agents).tolist())
        return self._seeds

    def reset(self) -> np.ndarray:
        batch = self._batch
        batch.reset_shield()
        for b in range(self.n_swarms):
            batch.reset_swarm(b, self._swarm_seeds[b], self._options[b * self.n_agents])
        self._swarm_seeds = [None] * self.n_swarms
        self._reset_seeds()
        self._reset_options()
        self._running = True
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return batch.observe().obs.reshape(self.num_envs, -1)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        if not self._running:
            raise RuntimeError("step() called before reset()")
        n, batch = self.n_agents, self._batch
        result = batch.step(self._commands(self._actions))
        seen = result.seen
        done = seen.reached | result.truncated
        fallback = np.repeat(result.fallback, n).tolist()
        infos = [
            {
                "cost": c,
                "min_distance": d,
                "obstacle_clearance": o,
                "min_barrier": h,
                "shield_intervention": s,
                "shield_fallback": f,
            }
            for c, d, o, h, s, f in zip(
                result.cost.ravel().tolist(),
                seen.min_distance.ravel().tolist(),
                seen.clearance.ravel().tolist(),
                result.min_barrier.ravel().tolist(),
                result.intervention.ravel().tolist(),
                fallback,
                strict=True,
            )
        ]
        obs = seen.obs
        finished = np.flatnonzero(done)
        if finished.size:
            obs = obs.copy()
            for k in finished:
                time_limit = bool(result.truncated[k])
                for e in range(k * n, (k + 1) * n):
                    infos[e]["terminal_observation"] = seen.obs[k, e - k * n]
                    infos[e]["TimeLimit.truncated"] = time_limit
                batch.reset_swarm(int(k), None, {})
            obs[finished] = batch.observe(finished).obs
        rewards = np.repeat(result.reward, n).astype(np.float32)
        return obs.reshape(self.num_envs, -1), rewards, np.repeat(done, n), infos

    def close(self) -> None:
        self._running = False

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None] * self.num_envs

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        method = getattr(self, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    # ------------------------------------------------------------------ swarms
    def states(self) -> np.ndarray:
        """States (B, N, 4) [x, y, v, phi] of every swarm (a copy)."""
        return self._batch.states.copy()

    @property
    def obstacles(self) -> np.ndarray:
        """Obstacles (B, M, 3) [x, y, r] of every swarm's current scene."""
        return self._batch.scene.obstacles

    def _commands(self, actions) -> np.ndarray:
        """Actions (B N, 2) -> clipped commands (B, N, 2) float64."""
        commands = real_array("actions", actions).astype(np.float64, copy=False)
        if commands.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), got {commands.shape}")
        if not np.isfinite(commands).all():
            bad = np.flatnonzero(~np.isfinite(commands).all(axis=1))
            raise ValueError(f"actions of entries {bad.tolist()} contain NaN or inf")
        return self._batch.clip(commands.reshape(self.n_swarms, self.n_agents, 2))


def vector_env(num_envs: int = 1, **options) -> SwarmVecEnv:
    """B = ``num_envs`` shielded swarms as one SB3 VecEnv of B N robot entries; see ``SwarmVecEnv``."""
    return SwarmVecEnv(num_envs, **options)


__all__ = ["SwarmVecEnv", "vector_env"]
