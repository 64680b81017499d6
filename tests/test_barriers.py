"""Barrier values and their input-affine derivative rows, for both robot models."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from safe_swarm_env import dynamics
from shields.barriers import (
    braking_rows,
    cartesian,
    double_integrator_matrix,
    headway_rows,
    unicycle_input_map,
    unicycle_matrix,
)

from .conftest import random_states

TAU, DS = 0.8, 0.3


def _rows(states, obstacles=None):
    i, j = np.triu_indices(states.shape[0], k=1)
    p, v = cartesian(states)
    return headway_rows(p, v, i, j, obstacles, DS, TAU)


def test_unicycle_row_is_the_time_derivative_of_h(rng):
    obstacles = np.array([[0.5, 0.5, 0.2], [-1.0, 0.3, 0.4]])
    for _ in range(20):
        states = random_states(rng, 5, side=2.0)
        u = np.column_stack([rng.uniform(-1, 1, 5), rng.uniform(-6, 6, 5)])
        rows = _rows(states, obstacles)
        predicted = rows.drift + unicycle_matrix(rows, states) @ u.ravel()
        eps = 1e-6
        later = _rows(dynamics.step(states, u, eps), obstacles)
        earlier = _rows(dynamics.step(states, u, -eps), obstacles)
        np.testing.assert_allclose(predicted, (later.h - earlier.h) / (2 * eps), rtol=1e-5, atol=1e-5)


def test_double_integrator_row_is_the_time_derivative_of_h(rng):
    for _ in range(20):
        p, v = rng.uniform(-2, 2, (4, 2)), rng.uniform(-1, 1, (4, 2))
        acc = rng.uniform(-2, 2, (4, 2))
        i, j = np.triu_indices(4, k=1)
        rows = headway_rows(p, v, i, j, None, DS, TAU)
        predicted = rows.drift + double_integrator_matrix(rows, 4) @ acc.ravel()
        eps = 1e-6

        later = headway_rows(p + v * eps + 0.5 * acc * eps**2, v + acc * eps, i, j, None, DS, TAU).h
        earlier = headway_rows(p - v * eps + 0.5 * acc * eps**2, v - acc * eps, i, j, None, DS, TAU).h
        np.testing.assert_allclose(predicted, (later - earlier) / (2 * eps), rtol=1e-5, atol=1e-5)


def test_unicycle_input_map_gives_cartesian_acceleration(rng):
    states = random_states(rng, 6)
    u = rng.uniform(-1, 1, (6, 2))
    eps = 1e-6
    vel = lambda s: cartesian(s)[1]  # noqa: E731
    fd = (vel(dynamics.step(states, u, eps)) - vel(dynamics.step(states, u, -eps))) / (2 * eps)
    np.testing.assert_allclose(np.einsum("nkl,nl->nk", unicycle_input_map(states), u), fd, atol=1e-6)


def test_headway_barrier_matches_eq14_and_obstacles_use_own_share():
    p = np.array([[0.0, 0.0], [1.0, 0.0]])
    v = np.array([[0.5, 0.0], [-0.25, 0.0]])  # approaching at 0.75 m/s
    rows = headway_rows(p, v, np.array([0]), np.array([1]), np.array([[0.0, 2.0, 0.5]]), DS, TAU)
    assert np.isclose(rows.h[0], 1.0 - DS - TAU * 0.75)
    # obstacle at distance 2 with radius 0.5: keep 0.5 + D_s/2; robot 0 moves sideways (no approach)
    assert np.isclose(rows.h[1], 2.0 - 0.5 - DS / 2)
    assert rows.j.tolist() == [1, -1, -1]


def test_coincident_robots_give_finite_rows():
    p = np.zeros((3, 2))
    v = np.array([[0.1, 0.0], [0.0, 0.0], [0.0, -0.2]])
    i, j = np.triu_indices(3, k=1)
    for rows in (headway_rows(p, v, i, j, None, DS, TAU), braking_rows(p, v, i, j, None, DS, 1.0)):
        assert np.all(np.isfinite(rows.h)) and np.all(np.isfinite(rows.drift))
        assert np.all(np.isfinite(rows.normal)) and np.allclose(np.hypot(*rows.normal.T), 1.0)


@settings(max_examples=300, deadline=None)
@given(
    distance=st.floats(0.0, 5.0),
    speeds=st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)),
    angles=st.tuples(st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi)),
    a_max=st.floats(0.2, 3.0),
    slack=st.floats(1.0, 3.0),
)
def test_proposition_1_headway_implies_braking(distance, speeds, angles, a_max, slack):
    """h^II >= 0 implies h^I >= 0 whenever tau >= v_max / (2 a_max), with |v| <= v_max = 1."""
    tau = slack * 1.0 / (2 * a_max)
    p = np.array([[0.0, 0.0], [distance + DS, 0.0]])
    v = np.array([[s * np.cos(a), s * np.sin(a)] for s, a in zip(speeds, angles, strict=True)])
    i, j = np.array([0]), np.array([1])
    h2 = headway_rows(p, v, i, j, None, DS, tau).h[0]
    h1 = braking_rows(p, v, i, j, None, DS, a_max).h[0]
    if h2 >= 0:
        assert h1 >= -1e-9
