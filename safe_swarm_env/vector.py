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

from shields import CascadedCBFShield, ShieldConfig, feedback_linearize, wrap_angle
from shields.barriers import barrier_rows, batch_obstacle_pairs, candidate_pairs, cartesian
from shields.unicycle import clip_to_limits

from . import dynamics
from .observations import SceneArrays, observe, per_agent_min, scene_arrays, violation_cost
from .parallel_env import SafeSwarmParallelEnv
from .scenarios import make_scenario


class SwarmVecEnv(VecEnv):
    """``num_envs`` = B swarms of ``SafeSwarmParallelEnv`` x N robots = B N entries of one SB3 VecEnv.

    **Options**: those of ``SafeSwarmParallelEnv`` (a misspelt one is a ``ValueError``), with
    ``action_type="acceleration"`` (the batched shield is the Cartesian cascade; unicycle actions
    are a ``ValueError``) and no rendering. Every swarm has the scenario's N robots; each draws its
    own scene (start, graph, obstacles) on reset.

    **Spaces**: ``observation_space`` and ``action_space`` are those of one robot (obs_dim float32,
    [a_x, a_y] float32); ``step`` takes actions (B N, 2) and returns observations (B N, obs_dim),
    rewards (B N,) float32 (the swarm's shared reward on each of its robots), dones (B N,) bool and
    B N info dicts with ``cost``, ``min_distance``, ``obstacle_clearance``, ``min_barrier``,
    ``shield_intervention``, ``shield_fallback`` as in the parallel env.

    **Step**: actions are clipped to the action space, all B swarms go through one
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
        if not isinstance(num_envs, (int, np.integer)) or isinstance(num_envs, bool) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if options.get("render_mode") is not None:
            raise ValueError("vector_env does not render; build a parallel_env(render_mode=...) to watch one swarm")
        options.pop("render_mode", None)
        self.render_mode = None
        prototype = SafeSwarmParallelEnv(**options)  # parses and checks the options exactly as one swarm does
        if prototype.action_type != "acceleration":
            raise ValueError(
                "vector_env needs action_type='acceleration': the batched shield filters Cartesian commands"
            )
        self.options = prototype.options
        self.shield_config: ShieldConfig = prototype.shield_config
        self.shield = prototype.shield
        self.dt = prototype.dt
        self.n_swarms, self.n_agents = int(num_envs), prototype.n
        self._layout = prototype._layout
        self._action_low, self._action_high = prototype._action_low, prototype._action_high
        agent = prototype.possible_agents[0]
        super().__init__(
            self.n_swarms * self.n_agents, prototype.observation_space(agent), prototype.action_space(agent)
        )
        self._shield = CascadedCBFShield(self.shield_config) if self.shield != "none" else None
        self._lag_keep = prototype._lag_keep
        self._bound = prototype._bound
        b, n = self.n_swarms, self.n_agents
        self._rngs: list[np.random.Generator | None] = [None] * b
        self._states = np.zeros((b, n, 4))  # (B, N, 4) [x, y, v, phi]
        self._applied = np.zeros((b, n, 2))  # (B, N, 2) input held by the lag
        self._steps = np.zeros(b, dtype=int)
        probe = scene_arrays(_probe(self.options), self._layout, self.shield_config.safe_distance)
        self._scene = SceneArrays.stack([probe] * b)
        self._swarm_seeds: list[int | None] = [None] * b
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
        if self._shield is not None:
            self._shield.reset()  # its warm-start memory spans steps, never episodes of a full reset
        for b in range(self.n_swarms):
            self._reset_swarm(b, self._swarm_seeds[b], self._options[b * self.n_agents])
        self._swarm_seeds = [None] * self.n_swarms
        self._reset_seeds()
        self._reset_options()
        self._running = True
        seen = observe(self._states, self._scene, self._layout, self.options.goal_tolerance, self.options.rest_speed)
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return seen.obs.reshape(self.num_envs, -1)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        if not self._running:
            raise RuntimeError("step() called before reset()")
        b, n, opts = self.n_swarms, self.n_agents, self.options
        commands = self._commands(self._actions)
        obstacles = self._scene.obstacles if self._scene.obstacles.shape[1] else None
        u, info = self._filter(self._states, commands, obstacles)
        if opts.disturbance == "lag":
            u = self._lag_keep * self._applied + (1.0 - self._lag_keep) * u
        self._applied = u
        w = None
        if opts.disturbance == "bounded":  # each swarm's own generator, as in the parallel env
            w = np.concatenate([rng.uniform(-self._bound, self._bound, (n, 4)) for rng in self._rngs])
        self._states = dynamics.step(self._states.reshape(-1, 4), u.reshape(-1, 2), self.dt, w).reshape(b, n, 4)
        self._steps += 1

        seen = observe(self._states, self._scene, self._layout, opts.goal_tolerance, opts.rest_speed)
        cost = violation_cost(
            seen.min_distance, seen.clearance, self.shield_config.safe_distance, opts.collision_tolerance
        )
        reward = -self.dt * seen.formation_error + np.where(seen.reached, opts.success_bonus, 0.0)  # (B,)
        truncated = self._steps >= opts.max_cycles
        done = seen.reached | truncated
        pairs = info["barrier_pairs"]
        h_agent = per_agent_min(info["barrier_values"], pairs[:, 0], pairs[:, 1], b * n)
        fallback = np.repeat(np.asarray(info["fallback"], dtype=bool), n).tolist()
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
                cost.ravel().tolist(),
                seen.min_distance.ravel().tolist(),
                seen.clearance.ravel().tolist(),
                h_agent.tolist(),
                np.asarray(info["intervention"]).ravel().tolist(),
                fallback,
                strict=True,
            )
        ]
        obs = seen.obs
        finished = np.flatnonzero(done)
        if finished.size:
            obs = obs.copy()
            for k in finished:
                time_limit = bool(truncated[k] and not seen.reached[k])
                for e in range(k * n, (k + 1) * n):
                    infos[e]["terminal_observation"] = seen.obs[k, e - k * n]
                    infos[e]["TimeLimit.truncated"] = time_limit
                self._reset_swarm(int(k), None, {})
            fresh = observe(
                self._states[finished],
                self._scene.take(finished),
                self._layout,
                opts.goal_tolerance,
                opts.rest_speed,
            )
            obs[finished] = fresh.obs
        rewards = np.repeat(reward, n).astype(np.float32)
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
        return self._states.copy()

    @property
    def obstacles(self) -> np.ndarray:
        """Obstacles (B, M, 3) [x, y, r] of every swarm's current scene."""
        return self._scene.obstacles

    def _reset_swarm(self, b: int, seed: int | None, options: dict) -> None:
        """Swarm b's reset, step for step the parallel env's: generator, scene, states, scene arrays."""
        if seed is not None or self._rngs[b] is None:
            self._rngs[b] = np.random.default_rng(seed)
        scenario = make_scenario(self.options.scenario, self._rngs[b], self.options.n_agents)
        states = scenario.states.copy()
        if options and "states" in options:
            states = np.array(options["states"], dtype=np.float64)
            if states.shape != (self.n_agents, 4) or not np.all(np.isfinite(states)):
                raise ValueError(
                    f"reset option states must be a finite ({self.n_agents}, 4) array, got shape {states.shape}"
                )
        states[:, 3] = wrap_angle(states[:, 3])
        self._states[b] = states
        self._scene.assign(b, scene_arrays(scenario, self._layout, self.shield_config.safe_distance))
        self._applied[b] = 0.0
        self._steps[b] = 0

    def _commands(self, actions) -> np.ndarray:
        """Actions (B N, 2) -> clipped commands (B, N, 2) float64."""
        commands = np.asarray(actions, dtype=np.float64)
        if commands.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), got {commands.shape}")
        if not np.isfinite(commands).all():
            bad = np.flatnonzero(~np.isfinite(commands).all(axis=1))
            raise ValueError(f"actions of entries {bad.tolist()} contain NaN or inf")
        return np.clip(commands, self._action_low, self._action_high).reshape(self.n_swarms, self.n_agents, 2)

    def _filter(self, states, commands, obstacles) -> tuple[np.ndarray, dict]:
        """One batched shield call: u (B, N, 2) [a, omega] and its info."""
        if self._shield is not None:
            return self._shield.filter_batch(states, commands, obstacles)
        return unshielded_batch(self.shield_config, states, commands, obstacles)


def unshielded_batch(config: ShieldConfig, states, commands, obstacles) -> tuple[np.ndarray, dict]:
    """``shield="none"`` for B swarms: FL (10), (18)-(19) and the actuator box; barriers measured, no safety.

    states (B, N, 4), commands (B, N, 2), obstacles (B, M, 3) or None; info as ``filter_batch``'s
    (``barrier_pairs`` index the flattened B N robots).
    """
    n_swarms, n = states.shape[:2]
    flat = states.reshape(-1, 4)
    u = clip_to_limits(flat, feedback_linearize(flat, commands.reshape(-1, 2), config), config)
    positions, velocities = cartesian(flat)
    i, j = candidate_pairs(positions, None, config.dense_below, n_swarms)
    flat_obstacles, obstacle_pairs = None, None
    if obstacles is not None:
        obstacle_pairs = batch_obstacle_pairs(n_swarms, n, obstacles.shape[1])  # each swarm's own obstacles
        flat_obstacles = obstacles.reshape(-1, 3)
    rows = barrier_rows(
        config.barrier,
        positions,
        velocities,
        i,
        j,
        flat_obstacles,
        config.safe_distance,
        config.headway,
        config.a_max,
        obstacle_pairs,
    )
    info = {
        "barrier_values": rows.h,
        "barrier_pairs": np.column_stack((rows.i, rows.j)),
        "qp1_status": "skipped",
        "qp2_status": "skipped",
        "fallback": np.zeros(n_swarms, dtype=bool),
        "braking_fallback": np.zeros(n_swarms, dtype=bool),
        "intervention": np.zeros((n_swarms, n)),
    }
    return u.reshape(n_swarms, n, 2), info


def _probe(options):
    return make_scenario(options.scenario, np.random.default_rng(0), options.n_agents)


def vector_env(num_envs: int = 1, **options) -> SwarmVecEnv:
    """B = ``num_envs`` shielded swarms as one SB3 VecEnv of B N robot entries; see ``SwarmVecEnv``."""
    return SwarmVecEnv(num_envs, **options)


__all__ = ["SwarmVecEnv", "unshielded_batch", "vector_env"]
