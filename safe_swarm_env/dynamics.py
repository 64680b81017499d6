"""The unicycle model (11), the one place its equations live: x_dot = [v cos phi, v sin phi, a, omega].

``step`` integrates one sample period under zero-order hold exactly: with a and omega constant,
v(t) = v0 + a t, phi(t) = phi0 + omega t, and the position moves by
    x + i y  +=  e^{i phi0} (v0 T E1(omega T) + a T^2 E2(omega T)),
    E1(th) = int_0^1 e^{i th s} ds,   E2(th) = int_0^1 s e^{i th s} ds,
evaluated by their power series for small |omega T| (no 0/0 as omega -> 0) and in closed form above.
"""

from __future__ import annotations

import numpy as np

from shields import kernels

_SERIES_BELOW = 0.5  # |omega T| under which the series is used; 14 terms keep the error < 1e-16
_SERIES_TERMS = 14
_FACT = np.cumprod(np.concatenate([[1.0], np.arange(1, _SERIES_TERMS + 1)]))  # k!


def _kernels(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """E1, E2 (complex, shape of theta) of the closed-form position update."""
    small = np.abs(theta) < _SERIES_BELOW
    k = np.arange(_SERIES_TERMS)
    powers = (1j * theta[..., None]) ** k  # (..., K)
    e1_series = (powers / _FACT[k + 1]).sum(-1)  # sum (i th)^k / (k+1)!
    e2_series = (powers / (_FACT[k] * (k + 2))).sum(-1)  # sum (i th)^k / (k! (k+2))
    safe = np.where(small, 1.0, theta)
    ith = 1j * safe
    eith = np.exp(ith)
    e1_closed = (eith - 1) / ith
    e2_closed = eith / ith - (eith - 1) / ith**2
    return np.where(small, e1_series, e1_closed), np.where(small, e2_series, e2_closed)


def step(states: np.ndarray, inputs: np.ndarray, dt: float, disturbance: np.ndarray | None = None) -> np.ndarray:
    """Advance unicycle states (N, 4) [x, y, v, phi] by dt under inputs (N, 2) [a, omega] held constant.

    ``disturbance`` (N, 4), optional, is an additive term w of x_dot held over the step (Remark 5):
    its v and phi parts act like extra a and omega, its x and y parts drift the position linearly.
    The heading is returned wrapped to [-pi, pi).
    """
    if kernels.ENABLED:  # the same step, compiled (tests/test_kernels.py compares the two)
        w = np.zeros(states.shape) if disturbance is None else np.asarray(disturbance, dtype=float)
        return kernels.unicycle_step(states, inputs, dt, w, _SERIES_BELOW, _SERIES_TERMS)
    a, omega = inputs[:, 0], inputs[:, 1]
    drift_xy = np.zeros((states.shape[0], 2))
    if disturbance is not None:
        a = a + disturbance[:, 2]
        omega = omega + disturbance[:, 3]
        drift_xy = disturbance[:, :2] * dt
    x, y, v, phi = states.T
    e1, e2 = _kernels(omega * dt)
    move = np.exp(1j * phi) * (v * dt * e1 + a * dt**2 * e2)  # (N,) complex displacement
    new_phi = (phi + omega * dt + np.pi) % (2 * np.pi) - np.pi
    return np.stack([x + move.real + drift_xy[:, 0], y + move.imag + drift_xy[:, 1], v + a * dt, new_phi], axis=1)


def derivative(states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """x_dot = f(x) + g(x) u of (11), (N, 4); the reference the tests integrate with scipy."""
    v, phi = states[:, 2], states[:, 3]
    return np.stack([v * np.cos(phi), v * np.sin(phi), inputs[:, 0], inputs[:, 1]], axis=1)
