"""Deadlock detection and resolution around any shield mode, without touching its safety constraints.

A robot is *stalled* when it is slower than ``stall_speed``, its nominal command still asks for
more than ``min_command`` (it has not arrived), and the shield is holding it back (its intervention
exceeds ``min_intervention``). A robot stalled for ``stall_time`` gets a right-hand-rule detour for
``detour_time``: its nominal command is rotated clockwise by ``turn``. Every robot of a symmetric
jam turning right makes the jam rotate and unwind. Only the *nominal* command changes; the shield
filters the detour like any other command, so no barrier is relaxed.
"""

from __future__ import annotations

import numpy as np

from .cascade import CascadedCBFShield, _checked
from .config import MAX_MAGNITUDE, real_number


class DeadlockResolver:
    """``DeadlockResolver(shield).filter(states, u_nominal, obstacles)``: the shield's contract, plus detours.

    Stateful (per-robot timers); ``reset()`` between episodes. ``info["detour"]`` (N,) bool marks the
    robots on a detour this step, ``info["stalled_time"]`` (N,) their stall timers [s].
    """

    def __init__(
        self,
        shield: CascadedCBFShield,
        stall_speed: float = 0.05,
        min_command: float = 0.2,
        min_intervention: float = 0.05,
        stall_time: float = 1.0,
        detour_time: float = 1.5,
        turn: float = np.pi / 2,
    ) -> None:
        for name, value in {
            "stall_speed": stall_speed,
            "min_command": min_command,
            "min_intervention": min_intervention,
            "stall_time": stall_time,
            "detour_time": detour_time,
        }.items():
            number = real_number(value)
            if number is None or not np.isfinite(number) or number <= 0:
                raise ValueError(f"DeadlockResolver.{name} must be a finite number > 0, got {value!r:.80}")
        number = real_number(turn)
        if number is None or not 0 < number < np.pi:
            raise ValueError(f"DeadlockResolver.turn must be a number in (0, pi), got {turn!r:.80}")
        if not callable(getattr(shield, "filter", None)) or not hasattr(shield, "config"):
            raise ValueError(f"DeadlockResolver.shield must be a shield with filter() and config, got {shield!r:.80}")
        self.shield = shield
        self.stall_speed, self.min_command, self.min_intervention = stall_speed, min_command, min_intervention
        self.stall_time, self.detour_time, self.turn = stall_time, detour_time, turn
        self._stalled: np.ndarray | None = None  # (N,) seconds stalled
        self._detour: np.ndarray | None = None  # (N,) seconds of detour left

    @property
    def config(self):
        return self.shield.config

    def reset(self) -> None:
        """Clear the stall and detour timers, and the wrapped shield's warm-start memory."""
        self._stalled = self._detour = None
        self.shield.reset()

    def filter(self, states, u_nominal, obstacles=None) -> tuple[np.ndarray, dict]:
        states = _checked("states", states, 4, bound=MAX_MAGNITUDE)
        u_nominal = _checked("u_nominal", u_nominal, 2, states.shape[0], MAX_MAGNITUDE).copy()  # info returns it
        n = states.shape[0]
        if self._stalled is None or self._stalled.shape[0] != n:
            self._stalled, self._detour = np.zeros(n), np.zeros(n)
        detour = self._detour > 0
        c, s = np.cos(-self.turn), np.sin(-self.turn)  # clockwise: the right-hand rule
        rotated = u_nominal @ np.array([[c, s], [-s, c]])
        command = np.where(detour[:, None], rotated, u_nominal) if n else u_nominal
        u, info = self.shield.filter(states, command, obstacles)
        dt = self.shield.config.dt
        held_back = np.maximum(info["intervention"], info.get("intervention_qp1", 0.0)) > self.min_intervention
        stalled = (
            (np.abs(states[:, 2]) < self.stall_speed)
            & (np.hypot(u_nominal[:, 0], u_nominal[:, 1]) > self.min_command)
            & held_back
            & ~detour
        )
        self._stalled = np.where(stalled, self._stalled + dt, 0.0)
        start = self._stalled >= self.stall_time
        self._detour = np.where(start, self.detour_time, np.maximum(self._detour - dt, 0.0))
        self._stalled[start] = 0.0
        info = dict(info)
        info.update(detour=detour, stalled_time=self._stalled.copy(), u_nominal=u_nominal, u_command=command)
        return u, info
