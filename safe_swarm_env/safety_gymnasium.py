"""Safety-Gymnasium's step API: the cost beside the reward, ``obs, reward, cost, terminated, truncated, info``.

Safe-RL code written for Safety-Gymnasium (``safety_gymnasium.make`` single-agent, ``make_ma``
multi-agent) unpacks six values from ``step``; these adapters give it that tuple, with the env's
``info["cost"]`` (1.0 on a safety violation this step) moved into the tuple. Nothing else changes.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from pettingzoo.utils import BaseParallelWrapper

from .parallel_env import SafeSwarmParallelEnv


class SafetyGymnasiumEnv(gym.Wrapper):
    """Single-agent: ``obs, reward, cost, terminated, truncated, info = env.step(action)``.

    Wraps a ``gym.make("SafeSwarm-v0", ...)`` env (or any env of this package whose info has a
    ``cost``); ``cost`` is a float, 1.0 when any robot is in a violation after the step (the
    per-robot costs stay in ``info["costs"]``). ``reset`` is unchanged: ``obs, info``.
    """

    def step(self, action) -> tuple[Any, float, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, float(info["cost"]), terminated, truncated, info


class SafetyGymnasiumParallelEnv(BaseParallelWrapper):
    """Multi-agent, Safety-Gymnasium's ``make_ma`` convention: per-agent dicts, costs beside rewards.

    ``observations, rewards, costs, terminations, truncations, infos = env.step(actions)`` with
    ``costs[agent]`` the robot's own cost (1.0 if it is in a violation after the step). Wraps a
    ``SafeSwarmParallelEnv``; every other attribute (``agents``, spaces, ``state()``, ``render``)
    is the wrapped env's.
    """

    def __init__(self, env: SafeSwarmParallelEnv) -> None:
        if not isinstance(env, SafeSwarmParallelEnv):
            raise ValueError(f"env must be a SafeSwarmParallelEnv, got {type(env).__name__}")
        super().__init__(env)  # PettingZoo's wrapper: every attribute but ``step`` is the wrapped env's

    def step(self, actions: dict):
        observations, rewards, terminations, truncations, infos = self.env.step(actions)
        costs = {agent: float(info["cost"]) for agent, info in infos.items() if agent in observations}
        return observations, rewards, costs, terminations, truncations, infos


def safety_env(render_mode: str | None = None, **options) -> SafetyGymnasiumEnv:
    """``gym.make("SafeSwarm-v0", **options)`` with Safety-Gymnasium's six-value step."""
    return SafetyGymnasiumEnv(gym.make("SafeSwarm-v0", render_mode=render_mode, **options))


def safety_parallel_env(render_mode: str | None = None, **options) -> SafetyGymnasiumParallelEnv:
    """``parallel_env(**options)`` with Safety-Gymnasium's multi-agent six-value step (per-agent costs)."""
    return SafetyGymnasiumParallelEnv(SafeSwarmParallelEnv(render_mode=render_mode, **options))


__all__ = ["SafetyGymnasiumEnv", "SafetyGymnasiumParallelEnv", "safety_env", "safety_parallel_env"]
