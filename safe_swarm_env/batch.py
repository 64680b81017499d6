"""B swarms of one option set stepped together: one batched shield call, one dynamics step, one observation.

``SwarmBatch`` is the closed loop (``core.SwarmLoop``) of ``vector.SwarmVecEnv`` (stable-baselines3)
and ``gym_vector.SafeSwarmVectorEnv`` (Gymnasium); it needs neither library, and each swarm runs the
episodes of ``parallel_env(**options)`` (same scene draws, disturbances and step: the same loop, B = 1).
"""

from __future__ import annotations

import numpy as np

from shields import CascadedCBFShield, ShieldConfig

from .core import BatchStep, SwarmLoop, unshielded
from .parallel_env import SafeSwarmParallelEnv


class SwarmBatch(SwarmLoop):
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
        super().__init__(
            int(num_envs), prototype.options, prototype.shield_config, prototype.observation_layout, prototype.n
        )
        self.prototype = prototype
        self.shield_config: ShieldConfig = prototype.shield_config
        self.shield = prototype.shield
        self.action_low, self.action_high = prototype.action_low, prototype.action_high
        self._shield = CascadedCBFShield(self.shield_config) if self.shield != "none" else None

    def reset_shield(self) -> None:
        """Forget the shield's warm-start memory (on a full reset: it spans steps, never episodes)."""
        if self._shield is not None:
            self._shield.reset()

    def clip(self, commands: np.ndarray) -> np.ndarray:
        """Finite commands (B, N, 2) clipped to the action box."""
        return np.clip(commands, self.action_low, self.action_high)

    def command_filter(self, states, commands, obstacles) -> tuple[np.ndarray, dict]:
        """One batched shield call: u (B, N, 2) [a, omega] and its info."""
        if self._shield is not None:
            return self._shield.filter_batch(states, commands, obstacles)
        return unshielded(self.shield_config, states, commands, obstacles)


__all__ = ["BatchStep", "SwarmBatch"]
