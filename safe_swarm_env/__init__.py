"""Simulator of shielded unicycle swarms: dynamics, scenarios, rollouts and the RL environments.

``parallel_env(**options)`` is the PettingZoo parallel env, ``env(**options)`` its AEC view,
``vector_env(num_envs, **options)`` B swarms as one stable-baselines3 VecEnv, and
``import safe_swarm_env`` registers the centralized Gymnasium view as ``"SafeSwarm-v0"``.
"""

DEFAULT_MAX_STEPS = 4000  # 80 s at dt = 0.02 s; the paper's billiard scene needs about 55 s
GYM_ID = "SafeSwarm-v0"

from .aec import env, raw_env  # noqa: E402  (needs DEFAULT_MAX_STEPS above)
from .parallel_env import SafeSwarmParallelEnv  # noqa: E402


def parallel_env(render_mode: str | None = None, **options) -> SafeSwarmParallelEnv:
    """The native PettingZoo parallel env; options as in ``SafeSwarmParallelEnv``."""
    return SafeSwarmParallelEnv(render_mode=render_mode, **options)


def vector_env(num_envs: int = 1, **options):
    """B = ``num_envs`` shielded swarms as one stable-baselines3 VecEnv, one entry per robot
    (``vector.SwarmVecEnv``; needs the ``train`` extra for stable-baselines3)."""
    from .vector import vector_env as make

    return make(num_envs, **options)


def _register() -> None:
    """The one place SafeSwarm-v0 is registered."""
    import gymnasium

    if GYM_ID not in gymnasium.registry:
        gymnasium.register(
            id=GYM_ID, entry_point="safe_swarm_env.gym_env:SafeSwarmGymEnv", max_episode_steps=DEFAULT_MAX_STEPS
        )


_register()

__all__ = ["DEFAULT_MAX_STEPS", "GYM_ID", "SafeSwarmParallelEnv", "env", "parallel_env", "raw_env", "vector_env"]
