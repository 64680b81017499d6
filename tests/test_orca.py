"""The ORCA nominal planner (agents.orca): RVO2's half-planes, and swarms that get home under the shield."""

from dataclasses import replace

import numpy as np
import pytest

from agents.orca import CROWD_ALPHA, ORCAPlanner, crowd_config, orca_half_planes
from evaluation.rollout import rollout
from safe_swarm_env.dynamics import step
from safe_swarm_env.scenarios import make_scenario
from shields import BARRIER_TOLERANCE, DISTANCE_TOLERANCE, CascadedCBFShield, ShieldConfig


def test_half_planes_are_rvo2s_orca_lines(rng):
    rvo2 = pytest.importorskip("rvo2", reason="the RVO2 oracle needs the bench extra (pyrvo2-danieldugas)")
    n, radius, horizon, dt = 8, 0.15, 2.0, 0.02
    positions = rng.uniform(-1.0, 1.0, (n, 2))
    positions[1] = positions[0] + [0.2, 0.05]  # an overlapping pair takes the one-step branch
    velocities = rng.uniform(-1.0, 1.0, (n, 2))
    sim = rvo2.PyRVOSimulator(dt, 5.0, n, horizon, horizon, radius, 2.0)
    for p, v in zip(positions, velocities, strict=True):
        sim.addAgent(tuple(p), 5.0, n, horizon, horizon, radius, 2.0, tuple(v))
    for k, v in enumerate(velocities):
        sim.setAgentPrefVelocity(k, tuple(v))
    sim.doStep()  # builds every agent's lines from the positions and velocities above
    checked = 0
    for a in range(n):
        for slot in range(sim.getAgentNumAgentNeighbors(a)):
            b = sim.getAgentAgentNeighbor(a, slot)
            px, py, dx, dy = sim.getAgentORCALine(a, slot)
            G, c = orca_half_planes(positions, velocities, np.array([a]), np.array([b]), radius, horizon, dt)
            np.testing.assert_allclose(G[0], [-dy, dx], atol=1e-5)  # same line direction (RVO2 is float32)
            assert G[0] @ [px, py] + c[0] == pytest.approx(0.0, abs=1e-5)  # through the same point
            checked += 1
    assert checked == n * (n - 1)


def test_half_planes_keep_a_head_on_pair_apart():
    positions = np.array([[0.0, 0.0], [1.0, 0.0]])
    velocities = np.array([[1.0, 0.0], [-1.0, 0.0]])  # collide in 0.25 s at radius 0.25
    G, c = orca_half_planes(positions, velocities, np.array([0, 1]), np.array([1, 0]), 0.25, 1.0, 0.02)
    assert G[0] @ velocities[0] + c[0] < 0 and G[1] @ velocities[1] + c[1] < 0  # both must change
    assert G[0] @ [0.0, 0.0] + c[0] >= 0 and G[1] @ [0.0, 0.0] + c[1] >= 0  # both stopping is allowed


def _home_run(scene, n, seconds, seed=0, crowd=False, **planner):
    scenario = make_scenario(scene, np.random.default_rng(seed), n_agents=n)
    config = crowd_config(ShieldConfig()) if crowd else ShieldConfig()
    factory = ORCAPlanner.for_crowd if crowd else ORCAPlanner.for_shield
    policy = factory(scenario.goals, config, **planner)
    traj = rollout(scenario, policy, config, "decentralized", steps=int(seconds / config.dt))
    final = traj.states[-1]
    home = (np.linalg.norm(final[:, :2] - scenario.goals, axis=1) < 0.1) & (np.abs(final[:, 2]) < 0.05)
    return home, traj.min_distance.min(), config, traj


def test_antipodal_swap_of_8_gets_every_robot_home_safely():
    home, dmin, config, _ = _home_run("antipodal", 8, seconds=15.0)
    assert home.all(), f"{(~home).sum()} of 8 robots not home"
    assert dmin >= config.safe_distance - DISTANCE_TOLERANCE


def test_without_the_right_hand_bias_the_8_swap_stalls():
    """ORCA's own symmetry breaking is not enough once the robots lag its velocities (unicycle, a_max)."""
    home, dmin, config, _ = _home_run("antipodal", 8, seconds=15.0, right_bias=0.0)
    assert not home.any()
    assert dmin >= config.safe_distance - DISTANCE_TOLERANCE


def test_crossing_of_20_gets_every_robot_home_safely():
    home, dmin, config, _ = _home_run("crossing", 20, seconds=25.0)
    assert home.all(), f"{(~home).sum()} of 20 robots not home"
    assert dmin >= config.safe_distance - DISTANCE_TOLERANCE


@pytest.mark.parametrize(
    ("scene", "n", "seconds", "seed"),
    [
        ("antipodal", 8, 15.0, 0),
        ("crossing", 20, 25.0, 0),
        # the whole swarm meets at the centre, within 2 m of most goals: with the bias and the blocked turn cut off
        # 2 m from the goal (until session 9) 8 and 11 of the 36 stood there for good; now all home by 13 and 16 s
        ("reflection", 36, 30.0, 0),
        ("reflection", 36, 30.0, 1),
    ],
)
def test_crowd_settings_get_every_robot_home_safely(scene, n, seconds, seed):
    home, dmin, config, traj = _home_run(scene, n, seconds=seconds, seed=seed, crowd=True)
    assert config.alpha == CROWD_ALPHA and config.mode == "decentralized" and config.headway == config.min_headway
    assert home.all(), f"{(~home).sum()} of {n} robots not home"
    assert dmin >= config.safe_distance - DISTANCE_TOLERANCE
    assert set(traj.qp2_status) == {"optimal"}  # QP2 exact at every step: the sampled-data guarantee holds throughout
    assert traj.barriers.min() >= -BARRIER_TOLERANCE


def _head_on_pass(config, offset, seconds=3.0):
    """Two robots at 1 m/s meeting head-on ``offset`` m apart sideways, both commanded to keep their velocity.

    Returns the largest |[a, omega]| the decentralized shield applied and the closest distance at the samples.
    """
    shield = CascadedCBFShield(config)
    states = np.array([[-2.0, offset / 2, 1.0, 0.0], [2.0, -offset / 2, 1.0, np.pi]])
    largest, closest = 0.0, np.inf
    for _ in range(int(seconds / config.dt)):
        u, _ = shield.filter(states, np.zeros((2, 2)))
        largest = max(largest, float(np.abs(u).max()))
        states = step(states, u, config.dt)  # the exact unicycle of the env
        closest = min(closest, float(np.hypot(*(states[0, :2] - states[1, :2]))))
    return largest, closest


def test_crowd_headway_lets_a_head_on_pair_pass_closer_at_full_speed():
    """The crowd settings' headway, (13)'s minimum 0.5 s: h >= 0 all along a straight pass 0.85 m apart, so the
    shield leaves both robots at full speed; at the paper's 0.8 s (same gain) the pass needs 1.02 m: the shield acts."""
    crowd = crowd_config(ShieldConfig())
    largest, closest = _head_on_pass(crowd, 0.85)
    assert largest < 1e-6 and closest < 0.86  # untouched: they passed at full speed, 0.85 m apart
    largest, _ = _head_on_pass(replace(crowd, headway=0.8), 0.85)
    assert largest > 0.1


def test_blocked_turn_moves_a_robot_that_orca_holds_still():
    """Three robots at home in an arc between robot 0 and its goal leave it only a backward cone: ORCA's closest
    velocity to the (biased) preferred one is standing still, and the blocked turn re-plans it sideways-back."""
    arc = 0.305 * np.array([[np.cos(a), np.sin(a)] for a in np.radians([-60.0, 0.0, 60.0])])
    positions = np.vstack(([0.0, 0.0], arc))
    goals = np.vstack(([5.0, 0.0], arc))
    states = np.column_stack((positions, np.zeros(4), np.zeros(4)))
    options = {"radius": 0.15, "time_horizon": 2.0, "right_bias": 0.25}
    held = ORCAPlanner(goals, **options).velocities(states)[0]
    turned = ORCAPlanner(goals, blocked_turn=np.pi / 2, **options).velocities(states)[0]
    assert np.hypot(*held) < 0.05
    assert np.hypot(*turned) > 0.3 and turned[0] < 0  # away from the arc, not into it


def test_right_hand_bias_turns_only_for_a_neighbour_in_the_way():
    """Robot 0 heads for (1, 0): a neighbour at (0.6, 0.2) is in its way and turns its preferred velocity clockwise;
    one at (1.5, 0.2), beyond the goal by more than the pair's radius, cannot block it and leaves it straight."""
    from agents.orca import _biased

    goals = np.array([[1.0, 0.0], [9.0, 9.0]])
    preferred = np.array([[1.0, 0.0], [0.0, 0.0]])
    index, count = np.array([[1], [0]]), np.array([1, 0])
    for neighbour, turned in (([0.6, 0.2], True), ([1.5, 0.2], False)):
        positions = np.array([[0.0, 0.0], neighbour])
        out = _biased(positions, preferred, goals, index, count, 0.2, 0.5, 0.3)
        expected = [np.cos(0.2), -np.sin(0.2)] if turned else [1.0, 0.0]
        np.testing.assert_allclose(out[0], expected, atol=1e-12)


def test_crowd_config_changes_only_the_class_k_gain_the_headway_and_the_mode(recwarn):
    base = ShieldConfig(safe_distance=0.4, headway=0.9, v_max=1.5, a_max=1.2)
    crowd = crowd_config(base)
    assert not [w for w in recwarn if "(13)" in str(w.message)]  # condition (13) holds with equality
    assert crowd == replace(base, alpha=CROWD_ALPHA, mode="decentralized", headway=base.v_max / (2 * base.a_max))
    assert crowd.headway == crowd.min_headway
    assert crowd.min_communication_radius < base.min_communication_radius <= crowd.communication_radius
    planner = ORCAPlanner.for_crowd(np.zeros((2, 2)), crowd)
    assert planner.radius == crowd.safe_distance / 2 and planner.right_bias > 0  # the swaps need the bias
    assert planner.blocked_distance == crowd.safe_distance


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"radius": 0.0}, "radius"),
        ({"time_horizon": np.inf}, "time_horizon"),
        ({"max_neighbors": 0}, "max_neighbors"),
        ({"right_bias": -0.1}, "right_bias"),
        ({"blocked_turn": 4.0}, "blocked_turn"),
        ({"blocked_distance": -1.0}, "blocked_distance"),
        ({"bias_distance": np.inf}, "bias_distance"),
        ({"velocity_gain": "fast"}, "velocity_gain"),
        ({"max_neighbors": 2.5}, "max_neighbors"),
        ({"goals": np.zeros((3, 3))}, "goals"),
    ],
)
def test_planner_rejects_bad_parameters(kwargs, match):
    kwargs = {"goals": np.zeros((3, 2))} | kwargs
    with pytest.raises(ValueError, match=match):
        ORCAPlanner(**kwargs)


def test_for_shield_takes_the_shields_limits():
    config = ShieldConfig(safe_distance=0.6, v_max=0.5, a_max=2.0, dt=0.05)
    planner = ORCAPlanner.for_shield(np.zeros((2, 2)), config, time_horizon=3.0)
    assert planner.radius > config.safe_distance / 2  # plans with room to spare round the barrier
    assert (planner.max_speed, planner.max_accel, planner.dt, planner.time_horizon) == (0.5, 2.0, 0.05, 3.0)


def test_planner_rejects_a_swarm_of_another_size():
    with pytest.raises(ValueError, match="goals"):
        ORCAPlanner(np.zeros((3, 2)))(np.zeros((4, 4)))


def test_compiled_rows_and_neighbours_match_the_numpy_reference(rng):
    """The planner's kernels: RVO2's lines as ``orca_half_planes`` builds them, the k nearest as cKDTree finds them."""
    from scipy.spatial import cKDTree

    from agents.orca import _nearest, _orca_rows

    n, k, reach = 60, 10, 1.5
    positions = rng.uniform(-3.0, 3.0, (n, 2))
    positions[1] = positions[0] + [0.2, 0.05]  # an overlapping pair takes the one-step branch
    velocities = rng.uniform(-1.0, 1.0, (n, 2))
    index, count = _nearest(positions, k, reach)
    distance, tree = cKDTree(positions).query(positions, k=k + 1, distance_upper_bound=reach)
    np.testing.assert_array_equal(count, np.isfinite(distance[:, 1:]).sum(axis=1))
    for i in range(n):
        assert set(index[i, : count[i]]) == set(tree[i, 1 : count[i] + 1])
    G, c, mask = np.zeros((n, k, 2)), np.zeros((n, k)), np.zeros((n, k), dtype=bool)
    _orca_rows(positions, velocities, index, count, 0.25, 1.0, 0.02, G, c, mask)
    rows, slots = np.nonzero(mask)
    Gp, cp = orca_half_planes(positions, velocities, rows, index[rows, slots], 0.25, 1.0, 0.02)
    assert rows.size == count.sum() > n
    np.testing.assert_allclose(G[rows, slots], Gp, atol=1e-12)
    np.testing.assert_allclose(c[rows, slots], cp, atol=1e-12)


@pytest.mark.parametrize("n", [1, 2, 12, 60, 600])  # 600: the k-d tree neighbours (BRUTE_FORCE_ROBOTS)
@pytest.mark.parametrize(
    "options",
    [
        {},
        {"right_bias": 0.0},
        {"right_bias": 0.3, "max_neighbors": 3},
        {"right_bias": 0.25, "blocked_turn": 1.5},
        {"right_bias": 0.25, "blocked_turn": 1.5, "bias_distance": 2.0, "blocked_distance": 0.3},  # separate gates
    ],
)
def test_compiled_planner_matches_the_numpy_reference(rng, n, options):
    """The fused kernels (preferred velocity, bias, command) against ``oracles.orca_command``."""
    from tests import oracles

    side = np.sqrt(n)  # about one robot per m^2, so most have neighbours and the bias fires for some
    goals = rng.uniform(-side, side, (n, 2))
    states = np.column_stack(
        (rng.uniform(-side, side, (n, 2)), rng.uniform(-1.0, 1.0, n), rng.uniform(-np.pi, np.pi, n))
    )
    planner = ORCAPlanner(goals, **options)
    command, v_orca = oracles.orca_command(planner, states)
    np.testing.assert_allclose(planner.velocities(states), v_orca, atol=1e-12)
    np.testing.assert_allclose(planner(states), command, atol=1e-12)
