"""AEC view of the parallel env, for libraries that expect PettingZoo's turn-based API.

The env is parallel at heart: the view collects one action per robot and steps them together.
"""

from __future__ import annotations

from pettingzoo.utils.conversions import parallel_to_aec, parallel_to_aec_wrapper


def raw_env(render_mode: str | None = None, **options) -> parallel_to_aec_wrapper:
    """AEC view without PettingZoo's order-enforcing wrapper; options as in ``SafeSwarmParallelEnv``."""
    from .parallel_env import SafeSwarmParallelEnv

    return parallel_to_aec_wrapper(SafeSwarmParallelEnv(render_mode=render_mode, **options))


def env(render_mode: str | None = None, **options):
    """AEC view with PettingZoo's order enforcing: the usual ``env()`` of a PettingZoo module."""
    from .parallel_env import SafeSwarmParallelEnv

    return parallel_to_aec(SafeSwarmParallelEnv(render_mode=render_mode, **options))
