"""The unicycle model (11), the one place its equations live: x_dot = [v cos phi, v sin phi, a, omega].

``step`` integrates one sample period under zero-order hold exactly: with a and omega constant,
v(t) = v0 + a t, phi(t) = phi0 + omega t, and the position moves by
    x + i y  +=  e^{i phi0} (v0 T E1(omega T) + a T^2 E2(omega T)),
    E1(th) = int_0^1 e^{i th s} ds,   E2(th) = int_0^1 s e^{i th s} ds,
evaluated by their power series for small |omega T| (no 0/0 as omega -> 0) and in closed form above.
"""

from __future__ import annotations

import math

import numpy as np

from shields._compile import jit, registers_warm_up

_SERIES_BELOW = 0.5  # |omega T| under which the series is used; 14 terms keep the error < 1e-16
_SERIES_TERMS = 14
_NO_DISTURBANCE: dict[int, np.ndarray] = {}  # zeros (N, 4) per swarm size, never written


@jit
def _step(states, inputs, dt, drift, series_below, series_terms):
    """``step`` robot by robot: the exact zero-order-hold step of (11), drift (N, 4) the additive w.

    With th = omega dt, the position moves by e^{i phi} (v dt E1(th) + a dt^2 E2(th)); E1, E2 by
    their power series for |th| < series_below and in closed form above.
    """
    n = states.shape[0]
    out = np.empty((n, 4))
    for k in range(n):
        a = inputs[k, 0] + drift[k, 2]
        omega = inputs[k, 1] + drift[k, 3]
        x, y, v, phi = states[k, 0], states[k, 1], states[k, 2], states[k, 3]
        theta = omega * dt
        if abs(theta) < series_below:
            e1, e2 = 0j, 0j
            power, factorial = 1.0 + 0j, 1.0  # (i th)^m and m!
            for m in range(series_terms):
                e1 += power / (factorial * (m + 1))
                e2 += power / (factorial * (m + 2))
                power *= 1j * theta
                factorial *= m + 1
        else:
            ith = 1j * theta
            eith = np.exp(ith)
            e1 = (eith - 1) / ith
            e2 = eith / ith - (eith - 1) / (ith * ith)
        move = np.exp(1j * phi) * (v * dt * e1 + a * dt * dt * e2)
        out[k, 0] = x + move.real + drift[k, 0] * dt
        out[k, 1] = y + move.imag + drift[k, 1] * dt
        out[k, 2] = v + a * dt
        out[k, 3] = (phi + omega * dt + math.pi) % (2 * math.pi) - math.pi
    return out


def step(states: np.ndarray, inputs: np.ndarray, dt: float, disturbance: np.ndarray | None = None) -> np.ndarray:
    """Advance unicycle states (N, 4) [x, y, v, phi] by dt under inputs (N, 2) [a, omega] held constant.

    ``disturbance`` (N, 4), optional, is an additive term w of x_dot held over the step (Remark 5):
    its v and phi parts act like extra a and omega, its x and y parts drift the position linearly.
    The heading is returned wrapped to [-pi, pi).
    """
    if disturbance is None:
        n = states.shape[0]
        disturbance = _NO_DISTURBANCE.get(n)
        if disturbance is None:
            disturbance = _NO_DISTURBANCE[n] = np.zeros((n, 4))
    else:
        disturbance = np.ascontiguousarray(disturbance, dtype=float)
    return _step(states, inputs, dt, disturbance, _SERIES_BELOW, _SERIES_TERMS)


@registers_warm_up
def _warm_up() -> None:
    _step(np.zeros((1, 4)), np.zeros((1, 2)), 0.02, np.zeros((1, 4)), _SERIES_BELOW, _SERIES_TERMS)


def derivative(states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """x_dot = f(x) + g(x) u of (11), (N, 4); the reference the tests integrate with scipy."""
    v, phi = states[:, 2], states[:, 3]
    return np.stack([v * np.cos(phi), v * np.sin(phi), inputs[:, 0], inputs[:, 1]], axis=1)
