"""B swarms of one option set stepped together: one batched shield call, one dynamics step, one observation.

``SwarmBatch`` is the closed loop of ``vector.SwarmVecEnv`` (stable-baselines3) and
``gym_vector.SafeSwarmVectorEnv`` (Gymnasium); it needs neither library, and each swarm runs the
episodes of ``parallel_env(**options)`` (same scene draws, disturbances and step).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shields import CascadedCBFShield, ShieldConfig, feedback_linearize, wrap_angle
from shields.barriers import barrier_rows, batch_obstacle_pairs, candidate_pairs, cartesian
from shields.unicycle import clip_to_limits

from . import dynamics
from .observations import Observation, SceneArrays, observe, per_agent_min, scene_arrays, violation_cost
from .parallel_env import _STATUS_CODE, SafeSwarmParallelEnv, reset_states_option, state_barriers
from .scenarios import make_scenario


@dataclass(frozen=True)
class BatchStep:
    """What one step of B swarms of N robots measured."""

    seen: Observation  # observations (B, N, obs_dim), distances, formation error, arrival
    reward: np.ndarray  # (B,) the swarm's shared reward
    cost: np.ndarray  # (B, N) 1.0 for a robot in a violation
    truncated: np.ndarray  # (B,) max_cycles reached without arrival
    min_barrier: np.ndarray  # (B, N) smallest barrier over each robot's shield rows
    intervention: np.ndarray  # (B, N) |u - unshielded u|
    fallback: np.ndarray  # (B,) bool: the QP ladder relaxed or braked in that swarm
    status: int  # QP2 status of the one batched call, an index of SHIELD_STATUSES
    commands: np.ndarray  # (B, N, 2) the clipped nominal commands
    applied: np.ndarray  # (B, N, 2) [a, omega] applied

    @property
    def terminated(self) -> np.ndarray:
        """(B,) bool: the formation is reached at rest."""
        return self.seen.reached


class SwarmBatch:
    """B = ``num_envs`` swarms of ``SafeSwarmParallelEnv(**options)``, state (B, N, 4), one shield.

    Options are the parallel env's (checked by building one), with ``action_type="acceleration"``
    (the batched shield filters Cartesian commands) and no rendering.
    """

    def __init__(self, num_envs: int = 1, **options) -> None:
        if not isinstance(num_envs, (int, np.integer)) or isinstance(num_envs, bool) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if options.get("render_mode") is not None:
            raise ValueError("a batch of swarms does not render; build a parallel_env(render_mode=...) to watch one")
        options.pop("render_mode", None)
        prototype = SafeSwarmParallelEnv(**options)  # parses and checks the options exactly as one swarm does
        if prototype.action_type != "acceleration":
            raise ValueError(
                "action_type must be 'acceleration' here: the batched shield filters Cartesian commands "
                "(for unicycle actions step separate envs, e.g. gym.make_vec(..., vectorization_mode='sync'))"
            )
        self.prototype = prototype
        self.options = prototype.options
        self.shield_config: ShieldConfig = prototype.shield_config
        self.shield = prototype.shield
        self.dt = prototype.dt
        self.n_swarms, self.n_agents = int(num_envs), prototype.n
        self.layout = prototype._layout
        self.action_low, self.action_high = prototype._action_low, prototype._action_high
        self._shield = CascadedCBFShield(self.shield_config) if self.shield != "none" else None
        self._lag_keep = prototype._lag_keep
        self._bound = prototype._bound
        b, n = self.n_swarms, self.n_agents
        self.rngs: list[np.random.Generator | None] = [None] * b
        self.states = np.zeros((b, n, 4))  # (B, N, 4) [x, y, v, phi]
        self.applied = np.zeros((b, n, 2))  # (B, N, 2) input held by the lag
        self.steps = np.zeros(b, dtype=int)
        probe = make_scenario(self.options.scenario, np.random.default_rng(0), self.options.n_agents)
        self.scene = SceneArrays.stack([scene_arrays(probe, self.layout, self.shield_config.safe_distance)] * b)

    def reset_shield(self) -> None:
        """Forget the shield's warm-start memory (on a full reset: it spans steps, never episodes)."""
        if self._shield is not None:
            self._shield.reset()

    def reset_swarm(self, b: int, seed: int | None, options: dict | None) -> None:
        """Swarm b's reset, step for step the parallel env's: generator, scene, states, scene arrays."""
        if seed is not None or self.rngs[b] is None:
            self.rngs[b] = np.random.default_rng(seed)
        scenario = make_scenario(self.options.scenario, self.rngs[b], self.options.n_agents)
        states = scenario.states.copy()
        if options and "states" in options:
            states = reset_states_option(options["states"], self.n_agents)
        states[:, 3] = wrap_angle(states[:, 3])
        self.states[b] = states
        self.scene.assign(b, scene_arrays(scenario, self.layout, self.shield_config.safe_distance))
        self.applied[b] = 0.0
        self.steps[b] = 0

    def observe(self, swarms: np.ndarray | None = None) -> Observation:
        """The observation of every swarm, or of the given swarm indices."""
        opts = self.options
        if swarms is None:
            return observe(self.states, self.scene, self.layout, opts.goal_tolerance, opts.rest_speed)
        return observe(self.states[swarms], self.scene.take(swarms), self.layout, opts.goal_tolerance, opts.rest_speed)

    def reset_measures(self, swarms: np.ndarray) -> tuple[Observation, np.ndarray, np.ndarray]:
        """Observation, cost (S, N) and per-robot minimum barrier (S, N) of the given swarms at rest after a reset."""
        seen = self.observe(swarms)
        cost = violation_cost(
            seen.min_distance, seen.clearance, self.shield_config.safe_distance, self.options.collision_tolerance
        )
        n = self.n_agents
        min_barrier = np.empty((len(swarms), n))
        for row, b in enumerate(swarms):
            obstacles = self.scene.obstacles[b] if self.scene.obstacles.shape[1] else None
            rows = state_barriers(self.shield_config, self.states[b], obstacles)
            min_barrier[row] = per_agent_min(rows.h, rows.i, rows.j, n)
        return seen, cost, min_barrier

    def clip(self, commands: np.ndarray) -> np.ndarray:
        """Finite commands (B, N, 2) clipped to the action box."""
        return np.clip(commands, self.action_low, self.action_high)

    def step(self, commands: np.ndarray, frozen: np.ndarray | None = None) -> BatchStep:
        """Step every swarm with clipped commands (B, N, 2); swarms where ``frozen`` (B,) is True draw no
        disturbance (their result is about to be discarded by a reset)."""
        b, n, opts = self.n_swarms, self.n_agents, self.options
        obstacles = self.scene.obstacles if self.scene.obstacles.shape[1] else None
        u, info = self._filter(self.states, commands, obstacles)
        if opts.disturbance == "lag":
            u = self._lag_keep * self.applied + (1.0 - self._lag_keep) * u
        self.applied = u
        w = None
        if opts.disturbance == "bounded":  # each swarm's own generator, as in the parallel env
            w = np.zeros((b, n, 4))
            for k, rng in enumerate(self.rngs):
                if frozen is None or not frozen[k]:
                    w[k] = rng.uniform(-self._bound, self._bound, (n, 4))
            w = w.reshape(-1, 4)
        self.states = dynamics.step(self.states.reshape(-1, 4), u.reshape(-1, 2), self.dt, w).reshape(b, n, 4)
        self.steps += 1

        seen = self.observe()
        cost = violation_cost(
            seen.min_distance, seen.clearance, self.shield_config.safe_distance, opts.collision_tolerance
        )
        reward = -self.dt * seen.formation_error + np.where(seen.reached, opts.success_bonus, 0.0)  # (B,)
        pairs = info["barrier_pairs"]
        min_barrier = per_agent_min(info["barrier_values"], pairs[:, 0], pairs[:, 1], b * n).reshape(b, n)
        return BatchStep(
            seen=seen,
            reward=reward,
            cost=cost,
            truncated=(self.steps >= opts.max_cycles) & ~seen.reached,
            min_barrier=min_barrier,
            intervention=np.asarray(info["intervention"]).reshape(b, n),
            fallback=np.asarray(info["fallback"], dtype=bool).reshape(b),
            status=_STATUS_CODE[info["qp2_status"]],
            commands=commands,
            applied=u,
        )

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


__all__ = ["BatchStep", "SwarmBatch", "unshielded_batch"]
