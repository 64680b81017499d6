"""One-line shielding of a user's policy or of a safe_swarm env built with ``shield="none"``.

Neither wrapper imports the simulator: the env wrapper only uses the env's documented hook.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from .cascade import CascadedCBFShield
from .config import ShieldConfig


class ShieldedPolicy:
    """Wrap ``policy(states (N, 4)) -> Cartesian accelerations (N, 2)`` into shielded ``[a, omega]`` (N, 2).

    ``ShieldedPolicy(policy, config, obstacles)(states)`` runs ``policy`` and the cascaded shield
    (QP1 -> FL -> QP2, or FL -> QP2 with ``config.mode="fl_qp2"``); the shield's info of the last
    call is ``last_info``. ``obstacles`` (M, 3) [x, y, r] can also be passed per call.
    """

    def __init__(
        self,
        policy: Callable[[np.ndarray], np.ndarray],
        config: ShieldConfig | None = None,
        obstacles: np.ndarray | None = None,
    ) -> None:
        if not callable(policy):
            raise ValueError(f"policy must be callable states -> accelerations, got {type(policy).__name__}")
        self.policy = policy
        self.shield = CascadedCBFShield(config)
        self.obstacles = obstacles
        self.last_info: dict = {}

    @property
    def config(self) -> ShieldConfig:
        return self.shield.config

    def reset(self) -> None:
        """Forget the shield's warm-start memory (``CascadedCBFShield.reset``), e.g. between episodes."""
        self.shield.reset()

    def __call__(self, states: np.ndarray, obstacles: np.ndarray | None = None) -> np.ndarray:
        obstacles = obstacles if obstacles is not None else self.obstacles
        u, self.last_info = self.shield.filter(states, self.policy(states), obstacles)
        return u


class ShieldWrapper:
    """Shield a safe_swarm parallel env built with ``shield="none"``: ``env = ShieldWrapper(env)``.

    The env applies ``env.unwrapped.command_filter(states, commands, obstacles) -> (u, info)`` to
    every step; the wrapper installs a ``CascadedCBFShield`` there (its ``filter`` for acceleration
    actions, ``filter_unicycle``, QP2 alone, for unicycle actions), configured with the env's own
    ``shield_config`` (its limits, safe distance and dt) and ``mode``, or with ``config``. The
    result steps exactly like the env built with that shield; everything else is delegated, so the
    wrapped env is still a PettingZoo parallel env (``reset``, ``step``, spaces, ``state``, ``render``).
    """

    def __init__(self, env, mode: str = "cascaded", config: ShieldConfig | None = None) -> None:
        base = env.unwrapped
        if getattr(base, "shield", None) != "none" or not hasattr(base, "command_filter"):
            shield = getattr(base, "shield", None)
            raise ValueError(f"ShieldWrapper needs a safe_swarm env built with shield='none', got shield={shield!r}")
        config = replace(config if config is not None else base.shield_config, mode=mode)
        self.env = env
        self.shield = CascadedCBFShield(config)
        base.command_filter = self.shield.filter if base.action_type == "acceleration" else self.shield.filter_unicycle
        base.shield = mode
        base.shield_config = config

    @property
    def unwrapped(self):
        return self.env.unwrapped

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.env, name)

    def reset(self, seed: int | None = None, options: dict | None = None):
        return self.env.reset(seed=seed, options=options)

    def step(self, actions: dict):
        return self.env.step(actions)

    def observation_space(self, agent):
        return self.env.observation_space(agent)

    def action_space(self, agent):
        return self.env.action_space(agent)

    def render(self):
        return self.env.render()

    def close(self) -> None:
        self.env.close()

    def __str__(self) -> str:
        return f"ShieldWrapper<{self.env}>"
