"""Dynamic feedback linearization (10) of the unicycle, with the singularity handling (18)-(19)."""

from __future__ import annotations

import numpy as np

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
    phi, v = states[:, 3], states[:, 2]
    c, s = np.cos(phi), np.sin(phi)
    ax, ay = accel[:, 0], accel[:, 1]
    along = c * ax + s * ay  # (N,) longitudinal part
    across = -s * ax + c * ay  # (N,) lateral part
    regular = np.abs(v) >= config.singular_speed
    omega_regular = across / np.where(regular, v, 1.0)

    error = wrap_angle(np.arctan2(ay, ax) - phi)
    commanded = np.hypot(ax, ay) > 1e-9
    aligned = np.abs(error) <= config.align_tolerance
    a_singular = np.where(aligned | ~commanded, along, -v / config.dt)
    omega_singular = np.where(commanded, config.align_gain * error, 0.0)

    a = np.where(regular, along, a_singular)
    omega = np.where(regular, omega_regular, omega_singular)
    return np.stack([a, omega], axis=1)
