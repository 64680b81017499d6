"""BenchMARL tasks of the shielded swarm, as BenchMARL's docs describe custom tasks (needs the ``benchmarl`` extra).

``SafeSwarmTask.BILLIARD.get_task({"max_cycles": 400})`` is a ``TaskClass`` for ``benchmarl.Experiment``:
one group ``robot`` of N agents with continuous actions, built through TorchRL's ``PettingZooWrapper``
around ``parallel_env(scenario=..., **config)``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

from benchmarl.environments.common import Task, TaskClass
from torchrl.data import Composite
from torchrl.envs import EnvBase, PettingZooWrapper

from . import DEFAULT_MAX_STEPS
from .parallel_env import SafeSwarmParallelEnv


class SafeSwarmTaskClass(TaskClass):
    """One scenario of ``SafeSwarmParallelEnv``; ``config`` holds its options (``max_cycles`` included).

    The env's ``state()`` is (N, 4), which BenchMARL's MLP critics cannot take, so no state is
    declared: MAPPO's centralized critic reads every robot's observation instead. The infos (all
    numeric) are kept under each group's ``info`` and logged by BenchMARL.
    """

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None, device) -> Callable[[], EnvBase]:
        if not continuous_actions:
            raise ValueError("continuous_actions must be True: the swarm's actions are accelerations (Box)")
        config = copy.deepcopy(self.config)
        config.setdefault("scenario", self.name.lower())
        return lambda: PettingZooWrapper(
            env=SafeSwarmParallelEnv(**config), device=device, seed=seed, use_mask=False, return_state=False
        )

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return int(self.config.get("max_cycles", self.config.get("max_steps", DEFAULT_MAX_STEPS)))

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return env.group_map

    def _group_keys(self, env: EnvBase, keep: str) -> Composite:
        spec = env.observation_spec.clone()
        for group in self.group_map(env):
            for key in list(spec[group].keys()):
                if key != keep:
                    del spec[group][key]
        return spec

    def observation_spec(self, env: EnvBase) -> Composite:
        return self._group_keys(env, "observation")

    def info_spec(self, env: EnvBase) -> Composite | None:
        return self._group_keys(env, "info")

    def state_spec(self, env: EnvBase) -> Composite | None:
        return None

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return None

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec

    @staticmethod
    def env_name() -> str:
        return "safe_swarm"


class SafeSwarmTask(Task):
    """One member per scenario of ``scenarios.SCENARIOS``; ``get_task(config)`` adds options."""

    BILLIARD = None
    TWO_ROBOTS = None
    ANTIPODAL = None
    RANDOM = None
    LINE = None
    CIRCLE = None
    CROSSING = None
    REFLECTION = None

    @staticmethod
    def associated_class():
        return SafeSwarmTaskClass

    def get_task(self, config: dict[str, Any] | None = None) -> TaskClass:
        """The task with the env's defaults, updated by ``config`` (no yaml: the defaults live in the env)."""
        return SafeSwarmTaskClass(name=self.name, config=dict(config or {}))


__all__ = ["SafeSwarmTask", "SafeSwarmTaskClass"]
