"""Property tests (hypothesis) of the shield's contract on small swarms: finite, within every limit,
CBF rows kept whenever QP2 solved exactly, coincident robots and unsafe starts pushed back out."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from safe_swarm_env import dynamics
from shields import BARRIER_TOLERANCE, CascadedCBFShield, ShieldConfig
from shields.barriers import cartesian, headway_rows, unicycle_matrix
from shields.unicycle import input_bounds

CONFIG = ShieldConfig()
SHIELD = CascadedCBFShield(CONFIG)
SLOW = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def swarms(draw, min_robots=1, max_robots=5, side=1.5):
    """States (N, 4) in a small square (so rows bind), speeds within v_max, commands up to 10 a_max,
    and 0-2 obstacles."""
    n = draw(st.integers(min_robots, max_robots))
    coord = st.floats(-side, side, allow_nan=False)
    xy = draw(arrays(float, (n, 2), elements=coord))
    v = draw(arrays(float, (n,), elements=st.floats(-CONFIG.v_max, CONFIG.v_max)))
    phi = draw(arrays(float, (n,), elements=st.floats(-np.pi, np.pi)))
    u = draw(arrays(float, (n, 2), elements=st.floats(-10 * CONFIG.a_max, 10 * CONFIG.a_max)))
    m = draw(st.integers(0, 2))
    obstacles = None
    if m:
        centres = draw(arrays(float, (m, 2), elements=coord))
        radii = draw(arrays(float, (m, 1), elements=st.floats(0.0, 0.5)))
        obstacles = np.hstack([centres, radii])
    return np.column_stack([xy, v, phi]), u, obstacles


def _rows(states, obstacles):
    p, v = cartesian(states)
    i, j = np.triu_indices(states.shape[0], k=1)
    return headway_rows(p, v, i, j, obstacles, CONFIG.safe_distance, CONFIG.headway)


@settings(max_examples=150, deadline=None)
@given(swarms())
def test_output_is_finite_and_within_every_limit(swarm):
    states, u_nominal, obstacles = swarm
    u, info = SHIELD.filter(states, u_nominal, obstacles)
    assert u.shape == (states.shape[0], 2) and np.isfinite(u).all()
    assert np.abs(u[:, 0]).max() <= CONFIG.a_max + 1e-9
    assert np.abs(u[:, 1]).max() <= CONFIG.omega_max + 1e-9
    assert np.abs(states[:, 2] + u[:, 0] * CONFIG.dt).max() <= CONFIG.v_max + 1e-9
    assert info["qp2_status"] in ("optimal", "relaxed", "failed")
    assert info["fallback"] == (info["qp1_status"] in ("relaxed", "failed") or info["qp2_status"] != "optimal")


@settings(max_examples=150, deadline=None)
@given(swarms(min_robots=2))
def test_exact_qp2_keeps_every_cbf_row(swarm):
    states, u_nominal, obstacles = swarm
    u, info = SHIELD.filter(states, u_nominal, obstacles)
    rows = _rows(states, obstacles)
    lhs = rows.drift + unicycle_matrix(rows, states) @ u.ravel() + CONFIG.alpha_fn(rows.h)
    if info["qp2_status"] == "optimal":
        assert lhs.min() >= -1e-6 * (1 + np.abs(rows.drift + CONFIG.alpha_fn(rows.h)).max())
    else:  # the ladder says so, and the slack it reports is what the rows miss by
        assert info["fallback"]
        if info["qp2_status"] == "relaxed":
            assert info["qp2_slack"] >= -lhs.min() - 1e-6


@settings(max_examples=80, deadline=None)
@given(swarms(), st.floats(1.0, 1.5))
def test_a_robot_pushed_beyond_v_max_brakes_back_within_the_limit(swarm, factor):
    states, u_nominal, obstacles = swarm
    states = states.copy()
    states[0, 2] = factor * CONFIG.v_max * (1 if states[0, 2] >= 0 else -1)
    u, _ = SHIELD.filter(states, u_nominal, obstacles)
    lo, hi = input_bounds(states, CONFIG)
    assert np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
    excess = abs(states[0, 2]) - CONFIG.v_max
    braking = -np.sign(states[0, 2]) * u[0, 0]  # deceleration towards v = 0
    if excess > CONFIG.a_max * CONFIG.dt + 1e-12:  # no admissible input is back within v_max in one step
        assert braking == CONFIG.a_max
    elif excess > 1e-9:  # back within v_max after one step: it brakes at least excess / dt
        assert braking >= excess / CONFIG.dt - 1e-9


def _run(states, u_nominal, obstacles, seconds):
    for _ in range(round(seconds / CONFIG.dt)):
        u, _ = SHIELD.filter(states, u_nominal(states), obstacles)
        states = dynamics.step(states, u, CONFIG.dt)
        assert np.isfinite(states).all()
    return states


@SLOW
@given(
    st.integers(2, 4),
    st.floats(-np.pi, np.pi),
    arrays(float, (4,), elements=st.floats(-np.pi, np.pi)),
    st.floats(0.0, 1.0),
)
def test_coincident_robots_separate(n, direction, headings, push):
    """Robots sharing one centre, at rest, any headings, commanded at each other: they end at least
    D_s - tolerance apart within 6 s (a zero-measure case the shield resolves with a fixed normal)."""
    states = np.zeros((n, 4))
    states[:, 3] = headings[:n]
    towards = lambda s: push * (s[:, :2].mean(0) - s[:, :2])  # noqa: E731
    final = _run(states, towards, None, 6.0)
    rows = _rows(final, None)
    assert rows.h.min() >= -BARRIER_TOLERANCE


@SLOW
@given(swarms(min_robots=2, max_robots=4, side=0.2))
def test_unsafe_starts_are_pushed_back_out(swarm):
    """Any packed start at rest (pairs and obstacles overlapping), zero command: back inside the
    safe set within 6 s, never NaN."""
    states, _, obstacles = swarm
    states = states.copy()
    states[:, 2] = 0.0
    final = _run(states, lambda s: np.zeros((s.shape[0], 2)), obstacles, 6.0)
    assert _rows(final, obstacles).h.min(initial=np.inf) >= -BARRIER_TOLERANCE
