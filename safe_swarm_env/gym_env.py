"""Centralized single-agent Gymnasium view of the swarm, registered as "SafeSwarm-v0".

One controller sees every robot's observation and commands every robot: the view SB3 and other
single-agent libraries train on. The physics, shield, reward and cost are the parallel env's.
"""

from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from shields.config import real_array

from .parallel_env import SafeSwarmParallelEnv


class SafeSwarmGymEnv(gym.Env):
    """The parallel env seen by one centralized agent.

    Options are those of ``SafeSwarmParallelEnv`` (``gym.make("SafeSwarm-v0", scenario="antipodal",
    n_agents=8)``); the registration adds a ``TimeLimit`` of ``DEFAULT_MAX_STEPS`` (pass
    ``max_episode_steps=`` to ``gym.make`` to change it, and ``max_cycles=`` for the inner limit).

    **Observation**: the N per-robot observations concatenated in agent order, float32, shape
    ``(N * obs_dim,)``; see ``SafeSwarmParallelEnv`` for the per-robot layout.

    **Action**: ``(2 N,)`` float32 in ``[-1, 1]``, robot k's action at ``[2k, 2k + 2)``, scaled by the
    parallel env's action bounds (acceleration: ``accel_bound``, default a_max = 1 m/s^2, so the
    scale is 1; unicycle: ``[a_max, omega_max]``). A normalized box is what SB3 recommends. Out of
    bounds values are clipped; NaN/inf or a wrong shape is a ``ValueError``.

    **Reward**: the team reward of the parallel env (every robot gets the same). **End**: terminated
    when the formation is reached at rest, truncated at ``max_cycles``.

    **info**: ``cost`` (1.0 if any robot is in a violation), ``costs`` (N,), ``min_distance`` and
    ``min_barrier`` (over the swarm), ``shield_intervention`` (N,), ``shield_fallback``,
    ``shield_status`` (int code, ``SHIELD_STATUSES``), ``nominal_action`` and ``applied_action`` (N, 2).

    **Randomness**: ``reset(seed)`` seeds the parallel env's generator, which is also this env's
    ``np_random``: one generator for everything.

    **Vectorized**: ``gym.make_vec("SafeSwarm-v0", num_envs=B)`` builds ``gym_vector.SafeSwarmVectorEnv``,
    B of these views stepped by one batched shield call; ``safety_gymnasium.SafetyGymnasiumEnv`` gives
    Safety-Gymnasium's six-value step.
    """

    metadata: ClassVar[dict] = {
        "render_modes": ["human", "rgb_array"],
        "render_fps": SafeSwarmParallelEnv.metadata["render_fps"],
    }

    def __init__(self, render_mode: str | None = None, **options) -> None:
        self.parallel = SafeSwarmParallelEnv(render_mode=render_mode, **options)
        self.render_mode = render_mode
        par = self.parallel
        self.n = par.n
        self._scale = np.tile(par.action_high, self.n)  # (2N,) symmetric bounds
        obs_space = par.observation_space(par.possible_agents[0])
        self.observation_space = spaces.Box(
            np.tile(obs_space.low, self.n), np.tile(obs_space.high, self.n), dtype=np.float32
        )
        self.action_space = spaces.Box(-1.0, 1.0, (2 * self.n,), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        observations, infos = self.parallel.reset(seed=seed, options=options)
        self._np_random = self.parallel.rng  # one generator: the parallel env's
        return self._joint(observations), self._joint_info(infos)

    def step(self, action):
        action = real_array("action", action).astype(np.float64, copy=False)
        if action.shape != (2 * self.n,):
            raise ValueError(f"action must have shape ({2 * self.n},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError("action contains NaN or inf")
        scaled = (np.clip(action, -1.0, 1.0) * self._scale).reshape(self.n, 2)
        actions = {a: scaled[k] for k, a in enumerate(self.parallel.agents)}
        observations, rewards, terminations, truncations, infos = self.parallel.step(actions)
        first = self.parallel.possible_agents[0]
        return (
            self._joint(observations),
            float(rewards[first]),
            bool(terminations[first]),
            bool(truncations[first]),
            self._joint_info(infos),
        )

    def _joint(self, observations: dict) -> np.ndarray:
        return np.concatenate([observations[a] for a in self.parallel.possible_agents])

    def _joint_info(self, infos: dict) -> dict:
        per = [infos[a] for a in self.parallel.possible_agents]
        costs = np.array([i["cost"] for i in per])
        return {
            "cost": float(costs.max()),
            "costs": costs,
            "min_distance": min(i["min_distance"] for i in per),
            "min_barrier": min(i["min_barrier"] for i in per),
            "shield_intervention": np.array([i["shield_intervention"] for i in per]),
            "shield_fallback": per[0]["shield_fallback"],
            "shield_status": per[0]["shield_status"],
            "nominal_action": np.array([i["nominal_action"] for i in per]),
            "applied_action": np.array([i["applied_action"] for i in per]),
        }

    def state(self) -> np.ndarray:
        """Joint state (N, 4) [x, y, v, phi] of the robots."""
        return self.parallel.state()

    def render(self):
        return self.parallel.render()

    def close(self) -> None:
        self.parallel.close()
