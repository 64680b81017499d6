"""Simulator of shielded unicycle swarms: dynamics, scenarios, rollouts and the RL environments.

``parallel_env(**options)`` is the PettingZoo parallel env, ``env(**options)`` its AEC view, and
``import safe_swarm_env`` registers the centralized Gymnasium view as ``"SafeSwarm-v0"``.
"""

DEFAULT_MAX_STEPS = 4000  # 80 s at dt = 0.02 s; the paper's billiard scene needs about 55 s
GYM_ID = "SafeSwarm-v0"

from .aec import env, raw_env  # noqa: E402  (needs DEFAULT_MAX_STEPS above)
from .parallel_env import SafeSwarmParallelEnv  # noqa: E402


def parallel_env(render_mode: str | None = None, **options) -> SafeSwarmParallelEnv:
    """The native PettingZoo parallel env; options as in ``SafeSwarmParallelEnv``."""
    return SafeSwarmParallelEnv(render_mode=render_mode, **options)


def _register() -> None:
    """The one place SafeSwarm-v0 is registered."""
    import gymnasium

    if GYM_ID not in gymnasium.registry:
        gymnasium.register(
            id=GYM_ID, entry_point="safe_swarm_env.gym_env:SafeSwarmGymEnv", max_episode_steps=DEFAULT_MAX_STEPS
        )


_register()

__all__ = ["DEFAULT_MAX_STEPS", "GYM_ID", "SafeSwarmParallelEnv", "env", "parallel_env", "raw_env"]
