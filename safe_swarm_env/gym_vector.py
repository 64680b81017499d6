"""B centralized swarms as one ``gymnasium.vector.VectorEnv``: the vector entry point of "SafeSwarm-v0".

``gym.make_vec("SafeSwarm-v0", num_envs=B)`` builds this class: every sub-env is the single-agent
view of ``gym_env.SafeSwarmGymEnv``, and all B swarms go through one batched shield call per step.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .batch import SwarmBatch


class SafeSwarmVectorEnv(VectorEnv):
    """``num_envs`` = B swarms, each the centralized ``SafeSwarmGymEnv`` of ``gym.make("SafeSwarm-v0", **options)``.

    **Spaces**: ``single_observation_space`` (N obs_dim,) float32 and ``single_action_space``
    (2 N,) float32 in [-1, 1] are the gym env's; ``observation_space`` and ``action_space`` batch
    them to (B, ...). Options are the parallel env's, with ``action_type="acceleration"`` and no
    rendering; ``max_episode_steps`` (what ``gym.make_vec`` passes from the registration) truncates
    like the gym env's ``TimeLimit``.

    **Step**: actions (B, 2 N) -> one ``CascadedCBFShield.filter_batch`` call for all B swarms, one
    exact dynamics step, one batched observation. Returns observations (B, N obs_dim) float32,
    rewards (B,) float64, terminations and truncations (B,) bool, and infos as a dict of arrays with
    a leading B axis and the ``_key`` masks of Gymnasium's vector API: ``cost`` (B,), ``costs``
    (B, N), ``min_distance`` and ``min_barrier`` (B,), ``shield_intervention`` (B, N),
    ``shield_fallback`` (B,) bool, ``shield_status`` (B,) int (``SHIELD_STATUSES``; one batched QP,
    so one status for all swarms), ``nominal_action`` and ``applied_action`` (B, N, 2).

    **Auto-reset**: ``metadata["autoreset_mode"]`` is ``AutoresetMode.NEXT_STEP``, Gymnasium's
    default and that of ``SyncVectorEnv``: the step after a swarm ends resets it (its action is
    ignored, its reward is 0, its terminated and truncated are False, its info is the reset info).

    **Seeding**: ``reset(seed=s)`` seeds swarm b with ``s + b`` (a list gives one seed per swarm),
    as ``SyncVectorEnv`` does its sub-envs: swarm b then runs the episodes of a
    ``gym.make("SafeSwarm-v0", **options)`` reset with that seed, with the same actions (equal up to
    the QP solver's tolerance: the batch is one QP). ``reset(options={"states": (N, 4)})`` starts
    every reset swarm there; ``options={"reset_mask": (B,) bool}`` resets only those swarms.
    """

    metadata: ClassVar[dict] = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, max_episode_steps: int | None = None, **options) -> None:
        if max_episode_steps is not None and (
            not isinstance(max_episode_steps, (int, np.integer)) or isinstance(max_episode_steps, bool)
        ):
            raise ValueError(f"max_episode_steps must be a positive integer or None, got {max_episode_steps!r}")
        if max_episode_steps is not None and max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be a positive integer or None, got {max_episode_steps!r}")
        self._batch = batch = SwarmBatch(num_envs, **options)
        self.num_envs = batch.n_swarms
        self.n_agents = batch.n_agents
        self.options, self.shield_config = batch.options, batch.shield_config
        self.render_mode = None
        self.max_episode_steps = max_episode_steps
        n = self.n_agents
        low, high = batch.layout.bounds()
        self.single_observation_space = spaces.Box(np.tile(low, n), np.tile(high, n), dtype=np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, (2 * n,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._scale = np.tile(batch.action_high, n)  # (2N,) symmetric bounds, as the gym env's
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._running = False

    # ------------------------------------------------------------------ VectorEnv API
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        b = self.num_envs
        if seed is None or isinstance(seed, (int, np.integer)):
            seeds = [None if seed is None else int(seed) + k for k in range(b)]
        else:
            seeds = list(seed)
            if len(seeds) != b:
                raise ValueError(f"seed must be None, an int or a list of {b} seeds, got {len(seeds)}")
        options = dict(options or {})
        mask = np.asarray(options.pop("reset_mask", np.ones(b, dtype=bool)))
        if mask.shape != (b,) or mask.dtype != np.bool_:
            raise ValueError(f"options['reset_mask'] must be a ({b},) bool array, got {mask!r}")
        batch = self._batch
        if mask.all():
            batch.reset_shield()  # its warm-start memory spans steps, never episodes of a full reset
        swarms = np.flatnonzero(mask)
        for k in swarms:
            batch.reset_swarm(int(k), seeds[k], options)
        self._autoreset[swarms] = False
        self._running = True
        obs = batch.observe().obs.reshape(b, -1)
        infos = self._reset_infos(swarms, {})
        return obs, infos

    def step(self, actions):
        if not self._running:
            raise RuntimeError("step() called before reset()")
        b, batch = self.num_envs, self._batch
        commands = self._commands(actions)
        resetting = self._autoreset.copy()
        result = batch.step(commands, frozen=resetting)
        obs = result.seen.obs.reshape(b, -1)
        terminated = result.terminated.copy()
        truncated = result.truncated.copy()
        if self.max_episode_steps is not None:
            truncated |= batch.steps >= self.max_episode_steps
        reward = result.reward.astype(np.float64)
        infos = {
            "cost": result.cost.max(axis=1),
            "costs": result.cost,
            "min_distance": result.seen.min_distance.min(axis=1),
            "min_barrier": result.min_barrier.min(axis=1),
            "shield_intervention": result.intervention,
            "shield_fallback": result.fallback,
            "shield_status": np.full(b, result.status),
            "nominal_action": result.commands.copy(),
            "applied_action": result.applied.copy(),
        }
        swarms = np.flatnonzero(resetting)
        if swarms.size:  # NEXT_STEP: the swarms that ended last step start anew, their step is discarded
            for k in swarms:
                batch.reset_swarm(int(k), None, {})
            obs[swarms] = batch.observe(swarms).obs.reshape(swarms.size, -1)
            reward[swarms] = 0.0
            terminated[swarms] = truncated[swarms] = False
            self._reset_infos(swarms, infos)
        infos.update({f"_{key}": np.ones(b, dtype=bool) for key in list(infos)})
        self._autoreset = terminated | truncated
        return obs, reward, terminated, truncated, infos

    def close_extras(self, **kwargs: Any) -> None:
        self._running = False

    # ------------------------------------------------------------------ swarms
    def states(self) -> np.ndarray:
        """States (B, N, 4) [x, y, v, phi] of every swarm (a copy)."""
        return self._batch.states.copy()

    def _commands(self, actions) -> np.ndarray:
        """Actions (B, 2N) in [-1, 1] -> clipped commands (B, N, 2) float64 in the parallel env's bounds."""
        try:
            actions = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(
                f"actions must be a numeric array of shape ({self.num_envs}, {2 * self.n_agents})"
            ) from err
        if actions.shape != (self.num_envs, 2 * self.n_agents):
            raise ValueError(f"actions must have shape ({self.num_envs}, {2 * self.n_agents}), got {actions.shape}")
        if not np.isfinite(actions).all():
            bad = np.flatnonzero(~np.isfinite(actions).all(axis=1))
            raise ValueError(f"actions of swarms {bad.tolist()} contain NaN or inf")
        scaled = np.clip(actions, -1.0, 1.0) * self._scale
        return self._batch.clip(scaled.reshape(self.num_envs, self.n_agents, 2))

    def _reset_infos(self, swarms: np.ndarray, infos: dict) -> dict:
        """Write the reset infos of the given swarms into ``infos`` (B-leading arrays, created if missing)."""
        b, n = self.num_envs, self.n_agents
        seen, cost, min_barrier = self._batch.reset_measures(swarms)
        values = {
            "cost": cost.max(axis=1),
            "costs": cost,
            "min_distance": seen.min_distance.min(axis=1),
            "min_barrier": min_barrier.min(axis=1),
            "shield_intervention": np.zeros((swarms.size, n)),
            "shield_fallback": np.zeros(swarms.size, dtype=bool),
            "shield_status": np.zeros(swarms.size, dtype=int),
            "nominal_action": np.zeros((swarms.size, n, 2)),
            "applied_action": np.zeros((swarms.size, n, 2)),
        }
        for key, value in values.items():
            if key not in infos:
                infos[key] = np.zeros((b, *value.shape[1:]), dtype=value.dtype)
                infos[f"_{key}"] = np.zeros(b, dtype=bool)
            infos[key][swarms] = value
            if f"_{key}" in infos:
                infos[f"_{key}"][swarms] = True
        return infos


def make_vector_env(num_envs: int = 1, **options) -> SafeSwarmVectorEnv:
    """The ``vector_entry_point`` of "SafeSwarm-v0"; see ``SafeSwarmVectorEnv``."""
    return SafeSwarmVectorEnv(num_envs, **options)


__all__ = ["SafeSwarmVectorEnv", "make_vector_env"]
