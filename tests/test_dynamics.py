"""The exact zero-order-hold step of (11) against scipy's RK45 at tight tolerance."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from safe_swarm_env import dynamics


def _reference(state, u, dt, w=None):
    w = np.zeros(4) if w is None else w

    def rhs(_t, x):
        return dynamics.derivative(x[None], u[None])[0] + w

    return solve_ivp(rhs, (0.0, dt), state, method="RK45", rtol=1e-10, atol=1e-12).y[:, -1]


def _angle_gap(a, b):
    return np.abs((a - b + np.pi) % (2 * np.pi) - np.pi)


@pytest.mark.parametrize("omega", [0.0, 1e-12, 1e-7, 1e-3, 0.3, -2.0, 2 * np.pi, 24.9, 25.1, -40.0])
def test_step_matches_rk45_including_omega_to_zero(rng, omega):
    # 25 rad/s * 0.02 s = 0.5 is the switch between the series and the closed form
    for _ in range(5):
        state = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi)])
        u = np.array([rng.uniform(-1, 1), omega])
        got = dynamics.step(state[None], u[None], 0.02)[0]
        ref = _reference(state, u, 0.02)
        assert np.max(np.abs(got[:3] - ref[:3])) < 1e-8
        assert _angle_gap(got[3], ref[3]) < 1e-8


def test_step_matches_rk45_on_long_steps_and_batches(rng):
    states = np.column_stack([rng.uniform(-3, 3, (20, 2)), rng.uniform(-1, 1, 20), rng.uniform(-np.pi, np.pi, 20)])
    inputs = np.column_stack([rng.uniform(-1, 1, 20), rng.uniform(-7, 7, 20)])
    got = dynamics.step(states, inputs, 0.7)
    for k in range(20):
        ref = _reference(states[k], inputs[k], 0.7)
        assert np.max(np.abs(got[k, :3] - ref[:3])) < 1e-8
        assert _angle_gap(got[k, 3], ref[3]) < 1e-8


def test_disturbance_is_an_additive_state_derivative(rng):
    state = np.array([0.3, -0.2, 0.5, 1.0])
    u = np.array([0.4, 1.5])
    w = np.array([0.05, -0.03, 0.1, -0.2])
    got = dynamics.step(state[None], u[None], 0.02, w[None])[0]
    ref = _reference(state, u, 0.02, w)
    assert np.max(np.abs(got[:3] - ref[:3])) < 1e-8
    assert _angle_gap(got[3], ref[3]) < 1e-8


def test_straight_line_and_heading_wrap():
    out = dynamics.step(np.array([[0.0, 0.0, 1.0, np.pi - 0.01]]), np.array([[0.0, 1.0]]), 0.02)
    assert -np.pi <= out[0, 3] < np.pi
    line = dynamics.step(np.array([[1.0, 2.0, 0.5, 0.0]]), np.array([[1.0, 0.0]]), 2.0)
    np.testing.assert_allclose(line[0], [1.0 + 0.5 * 2 + 0.5 * 4, 2.0, 2.5, 0.0], atol=1e-12)
