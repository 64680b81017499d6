"""Versioned entry, PettingZoo style: ``from safe_swarm_env import safe_swarm_v0; safe_swarm_v0.parallel_env()``."""

from . import env, parallel_env, raw_env

__all__ = ["env", "parallel_env", "raw_env"]
