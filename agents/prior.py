"""The learned policy's hand-written prior: an ORCA planner that hands over to PD when a robot is blocked.

``PlannerPrior`` is the command the learned residual sits on (``agents.learned.SwarmPolicy`` with
``prior="orca_pd"``). It is deliberately simple, and documented because the issue allows a prior
only if it is stated:

1. **ORCA phase.** Every robot follows ``agents.orca.ORCAPlanner`` (issue 15's velocity-obstacle
   planner, its defaults, limits from the ``ShieldConfig``) towards its slot ``scenario.goals``:
   robots plan around each other instead of driving into the shield's headway barrier.
2. **Hand-over.** ORCA alone can deadlock (on billiard a robot whose slot is already walled in by
   its neighbours stalls in front of them: 20% of tuning seeds 1000-1029). When any robot has been
   slower than ``slow`` while farther than ``far`` from its slot for ``stall_s`` seconds, the whole
   swarm switches to PD (15) (``make_policy("pd", env)``'s controller) for the rest of the episode.
   PD's formation coupling moves the wall of neighbours and lets the robot in.

Before the first stall the prior is a pure function of the state; the hand-over makes it depend on
the episode's history (a counter per robot and one flag), so one ``PlannerPrior`` serves one episode:
``SwarmTask.from_scenario`` builds a new one with every scene. Calling it twice on the same state
does not advance it (the learned policy's features and a test may both ask).

Tuned on billiard tuning seeds 1000-1029 only (stall 0.5 / 1 / 2 s, slow 0.05 / 0.1 m/s, far 0.2 /
0.4 m; ORCA's right bias, horizon and bias distance left at their issue-15 values, which measured best).
"""

from __future__ import annotations

import numpy as np

from .formation import PDFormationController
from .orca import ORCAPlanner

STALL_S = 1.0
"""A robot blocked this long [s] hands the swarm over to PD."""
SLOW = 0.1
"""... blocked: |v| below this [m/s] ..."""
FAR = 0.2
"""... while farther than this from its slot [m]."""


class PlannerPrior:
    """``PlannerPrior(planner, pd, goals, dt)(states)``: ORCA's commands (N, 2) [m/s^2] until a robot is
    blocked for ``stall_s``, PD's (``pd``) after. ``handed_over`` says which phase the episode is in."""

    def __init__(
        self,
        planner: ORCAPlanner,
        pd: PDFormationController,
        goals: np.ndarray,
        dt: float,
        stall_s: float = STALL_S,
        slow: float = SLOW,
        far: float = FAR,
    ) -> None:
        if not (stall_s > 0 and slow > 0 and far > 0 and dt > 0):
            raise ValueError("stall_s, slow, far and dt must be > 0")
        self.planner, self.pd = planner, pd
        self.goals = np.asarray(goals, dtype=float)
        self.dt, self.stall_s, self.slow, self.far = float(dt), float(stall_s), float(slow), float(far)
        self.blocked = np.zeros(self.goals.shape[0], dtype=int)  # consecutive blocked steps per robot
        self.handed_over = False
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    @classmethod
    def for_scenario(cls, scenario, config, pd: PDFormationController, **options) -> PlannerPrior:
        """The prior of a ``safe_swarm_env`` scenario behind a shield with ``ShieldConfig`` ``config``."""
        planner = ORCAPlanner.for_shield(scenario.goals, config)
        return cls(planner, pd, scenario.goals, config.dt, **options)

    def __call__(self, states: np.ndarray) -> np.ndarray:
        states = np.asarray(states, dtype=float)
        if self._last is not None and np.array_equal(self._last[0], states):
            return self._last[1].copy()  # the same state again: no new step
        if not self.handed_over:
            distance = np.hypot(*(states[:, :2] - self.goals).T)
            blocked = (np.abs(states[:, 2]) < self.slow) & (distance > self.far)
            self.blocked = np.where(blocked, self.blocked + 1, 0)
            self.handed_over = bool(self.blocked.max(initial=0) * self.dt >= self.stall_s)
        command = self.pd(states) if self.handed_over else self.planner(states)
        self._last = (states.copy(), command.copy())
        return command


__all__ = ["FAR", "SLOW", "STALL_S", "PlannerPrior"]
