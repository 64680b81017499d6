"""Simulator of shielded unicycle swarms: the task (scenes, formation graphs), dynamics, closed loop and RL envs.

``parallel_env(**options)`` is the PettingZoo parallel env, ``env(**options)`` its AEC view,
``vector_env(num_envs, **options)`` B swarms as one stable-baselines3 VecEnv, and
``import safe_swarm_env`` registers ``"SafeSwarm-v0"``: with Gymnasium, the centralized view
(``gym.make``) and B of them batched (``gym.make_vec``), and with PettingZoo (``pettingzoo.make("parallel"
| "aec", "SafeSwarm-v0")``).
"""

DEFAULT_MAX_STEPS = 4000  # 80 s at dt = 0.02 s; the paper's billiard scene needs about 55 s
GYM_ID = "SafeSwarm-v0"

from .aec import env, raw_env  # noqa: E402  (needs DEFAULT_MAX_STEPS above)
from .extras import missing_extra  # noqa: E402
from .parallel_env import SHIELD_STATUSES, SafeSwarmParallelEnv  # noqa: E402


def parallel_env(render_mode: str | None = None, **options) -> SafeSwarmParallelEnv:
    """The native PettingZoo parallel env; options as in ``SafeSwarmParallelEnv``."""
    return SafeSwarmParallelEnv(render_mode=render_mode, **options)


def vector_env(num_envs: int = 1, **options):
    """B = ``num_envs`` shielded swarms as one stable-baselines3 VecEnv, one entry per robot
    (``vector.SwarmVecEnv``; needs the ``train`` extra for stable-baselines3)."""
    try:
        from .vector import vector_env as make
    except ModuleNotFoundError as err:
        message = missing_extra(err)
        if message is None:
            raise
        hint = "; gym.make_vec('SafeSwarm-v0', num_envs=B) batches the shield without it"
        raise ModuleNotFoundError(f"vector_env: {message}{hint}", name=err.name) from err
    return make(num_envs, **options)


def safety_env(render_mode: str | None = None, **options):
    """``gym.make("SafeSwarm-v0", **options)`` with Safety-Gymnasium's step: ``obs, reward, cost,
    terminated, truncated, info`` (``safety_gymnasium.SafetyGymnasiumEnv``)."""
    from .safety_gymnasium import safety_env as make

    return make(render_mode, **options)


def safety_parallel_env(render_mode: str | None = None, **options):
    """``parallel_env(**options)`` with Safety-Gymnasium's multi-agent step: per-agent ``costs`` dict
    beside the rewards (``safety_gymnasium.SafetyGymnasiumParallelEnv``)."""
    from .safety_gymnasium import safety_parallel_env as make

    return make(render_mode, **options)


def _register() -> None:
    """The one place SafeSwarm-v0 is registered: with Gymnasium (``gym.make``, and ``gym.make_vec``
    through the batched ``gym_vector.SafeSwarmVectorEnv``) and with PettingZoo (parallel and AEC)."""
    import gymnasium
    import pettingzoo

    if GYM_ID not in gymnasium.registry:
        gymnasium.register(
            id=GYM_ID,
            entry_point="safe_swarm_env.gym_env:SafeSwarmGymEnv",
            vector_entry_point="safe_swarm_env.gym_vector:make_vector_env",
            max_episode_steps=DEFAULT_MAX_STEPS,
        )
    # no registry default for max_cycles: the env's own is DEFAULT_MAX_STEPS, and a registry default
    # would clash with an explicit max_steps (its alias) passed to pettingzoo.make
    for env_type, entry_point in (("parallel", "safe_swarm_env:parallel_env"), ("aec", "safe_swarm_env:env")):
        registry = pettingzoo.parallel_registry if env_type == "parallel" else pettingzoo.aec_registry
        if GYM_ID not in registry:
            pettingzoo.register(env_type, GYM_ID, entry_point)


_register()

__all__ = [
    "DEFAULT_MAX_STEPS",
    "GYM_ID",
    "SHIELD_STATUSES",
    "SafeSwarmParallelEnv",
    "env",
    "parallel_env",
    "raw_env",
    "safety_env",
    "safety_parallel_env",
    "vector_env",
]
