"""Dynamic feedback linearization (10) of the unicycle, with the singularity handling (18)-(19)."""

from __future__ import annotations

import math

import numpy as np

from ._compile import jit, registers_warm_up
from .config import ShieldConfig


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Minimum angle difference operator: maps to [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def feedback_linearize(states: np.ndarray, accel: np.ndarray, config: ShieldConfig) -> np.ndarray:
    """Map Cartesian accelerations (N, 2) to unicycle inputs [a, omega] (N, 2).

    Regular robots (|v| >= singular_speed), forward or reversing, use (10):
        a = cos(phi) ax + sin(phi) ay,   omega = (-sin(phi) ax + cos(phi) ay) / v,
    which reproduces the commanded acceleration exactly for either sign of v: a reversing robot
    keeps tracking it while driving backwards.

    Near-singular robots (|v| < singular_speed) use (18)-(19): turn on the spot towards
    phi* = atan2(ay, ax) (the paper prints atan2(ax, ay); the heading of (ax, ay) is atan2(ay, ax))
    with omega = k_p (phi* - phi) and, until aligned within ``align_tolerance``, a = 0 (18) for a
    robot at rest. A robot inside the band that still rolls is brought to rest first,
    a = -v / T_s (QP2 bounds it by a_max): with a = 0 it would keep its small speed while turning
    and drift in circles around its goal. Once aligned, a = cos(phi) ax + sin(phi) ay (the first
    row of (10), positive once aligned), so a robot at rest always starts forwards. A zero command
    leaves omega = 0 and a = the same first row (zero for a zero command).
    """
    c = config
    return _feedback_linearize(states, accel, c.singular_speed, c.dt, c.align_gain, c.align_tolerance)


@jit
def _feedback_linearize(states, accel, singular_speed, dt, align_gain, align_tolerance):
    """``feedback_linearize`` robot by robot: (10) for |v| >= singular_speed, else (18)-(19)."""
    n = states.shape[0]
    out = np.empty((n, 2))
    for k in range(n):
        phi, v = states[k, 3], states[k, 2]
        c, s = math.cos(phi), math.sin(phi)
        ax, ay = accel[k, 0], accel[k, 1]
        a = c * ax + s * ay
        if abs(v) >= singular_speed:
            out[k, 0], out[k, 1] = a, (c * ay - s * ax) / v
            continue
        error = (math.atan2(ay, ax) - phi + math.pi) % (2 * math.pi) - math.pi
        commanded = math.hypot(ax, ay) > 1e-9
        aligned = abs(error) <= align_tolerance
        out[k, 0] = a if (aligned or not commanded) else -v / dt
        out[k, 1] = align_gain * error if commanded else 0.0
    return out


@registers_warm_up
def _warm_up() -> None:
    states = np.array([[0.0, 0.0, 0.5, 0.0], [1.0, 0.0, 0.02, 3.0]])
    _feedback_linearize(states, np.ones((2, 2)), 0.05, 0.02, 5.0, 0.1)
