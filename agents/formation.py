"""The relative-state PD formation controller (15) on the task's formation graph, and its reference gains.

The graph (incidence matrix D, z_ref) is the task's: ``safe_swarm_env.formation.FormationGraph``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from safe_swarm_env.formation import FormationGraph
from safe_swarm_env.scenarios import Scenario


@dataclass(frozen=True)
class PDFormationController:
    """u_NC = k D (e + e_dot) (15), plus an optional anchor term k_a ((p*_i - p_i) - v_i) and damping.

    The relative term alone leaves the formation's common motion undamped; anchoring one or more
    robots (``anchors``: index -> target position) makes the whole formation come to rest there.
    """

    graph: FormationGraph
    gain: float = 1.0
    """k of (15) [1/s^2 on position error, 1/s on velocity error]."""
    anchors: dict = field(default_factory=dict)
    """Robot index -> target position (2,) [m]."""
    anchor_gain: float = 1.0
    """k_a of the anchor term [1/s^2]."""
    damping: float = 0.0
    """k_d of an optional absolute damping -k_d v_i on every robot [1/s]; 0 is the paper's (15)."""
    max_accel: float | None = None
    """Saturation of each robot's command norm [m/s^2]; None leaves (15) unbounded."""

    def __post_init__(self) -> None:
        if not self.gain > 0 or not self.anchor_gain > 0:
            raise ValueError("gain and anchor_gain must be > 0")
        if not self.damping >= 0:
            raise ValueError(f"damping must be >= 0, got {self.damping}")
        if self.max_accel is not None and not self.max_accel > 0:
            raise ValueError(f"max_accel must be > 0 or None, got {self.max_accel}")
        for index in self.anchors:
            if not 0 <= int(index) < self.graph.n_agents:
                raise ValueError(f"anchor index {index} is not an agent of the graph")

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """Cartesian accelerations (N, 2) for unicycle states (N, 4) [x, y, v, phi]."""
        positions = states[:, :2]
        velocities = states[:, 2:3] * np.stack([np.cos(states[:, 3]), np.sin(states[:, 3])], axis=1)
        d = self.graph.incidence
        e = self.graph.error(positions)  # (E, 2)
        e_dot = -d.T @ velocities  # z_ref is constant
        u = self.gain * d @ (e + e_dot) - self.damping * velocities  # (N, 2)
        for index, target in self.anchors.items():
            u[index] += self.anchor_gain * (np.asarray(target) - positions[index] - velocities[index])
        if self.max_accel is not None:  # scale, not clip, so the direction is kept
            norm = np.hypot(u[:, 0], u[:, 1])
            u *= np.minimum(1.0, self.max_accel / np.maximum(norm, 1e-12))[:, None]
        return u


# Gains of the default PD controller, tuned on billiard/random/line (formation in ~15-30 s):
PD_GAIN = 2.0  # k of (15)
PD_ANCHOR_GAIN = 3.0  # k_a of the anchor term
PD_DAMPING = 0.5  # k_d of the absolute damping; 0 leaves the formation's common motion underdamped


def scenario_policy(
    scenario: Scenario,
    gain: float = PD_GAIN,
    anchor_gain: float = PD_ANCHOR_GAIN,
    damping: float = PD_DAMPING,
    max_accel: float | None = None,
) -> PDFormationController:
    """The paper's PD formation controller (15) for a scenario's graph and anchors.

    ``max_accel`` scales each command down to that norm (keeping its direction). An env that
    clips actions per component needs it: clipping [a_x, a_y] to a box turns commands, and on the
    billiard scene that alone deadlocks 11 of 16 seeds (README, "The environments").
    """
    return PDFormationController(
        scenario.graph,
        gain=gain,
        anchors=scenario.anchors,
        anchor_gain=anchor_gain,
        damping=damping,
        max_accel=max_accel,
    )
