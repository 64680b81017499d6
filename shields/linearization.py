"""Dynamic feedback linearization (10) of the unicycle, with the singularity handling (18)-(19)."""

from __future__ import annotations

import numpy as np

from . import kernels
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
    if kernels.ENABLED:
        c = config
        return kernels.feedback_linearize(states, accel, c.singular_speed, c.dt, c.align_gain, c.align_tolerance)
    phi, v = states[:, 3], states[:, 2]
    c, s = np.cos(phi), np.sin(phi)
    ax, ay = accel[:, 0], accel[:, 1]
    out = np.empty((states.shape[0], 2))  # [a, omega]
    out[:, 0] = c * ax + s * ay  # the first row of (10), defined for every v
    singular = np.abs(v) < config.singular_speed
    regular = ~singular
    out[regular, 1] = (c[regular] * ay[regular] - s[regular] * ax[regular]) / v[regular]
    if singular.any():
        sax, say, sv = ax[singular], ay[singular], v[singular]
        error = wrap_angle(np.arctan2(say, sax) - phi[singular])
        commanded = np.hypot(sax, say) > 1e-9
        aligned = np.abs(error) <= config.align_tolerance
        out[singular, 0] = np.where(aligned | ~commanded, out[singular, 0], -sv / config.dt)
        out[singular, 1] = np.where(commanded, config.align_gain * error, 0.0)
    return out
