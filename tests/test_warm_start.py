"""Warm starts across calls (ShieldConfig.warm_start): the same answers as independent calls, fewer daqp iterations."""

import warnings
from dataclasses import replace

import daqp
import numpy as np
import pytest

from agents import scenario_policy
from evaluation.rollout import rollout
from safe_swarm_env.scenarios import make_scenario
from shields import CascadedCBFShield, ShieldConfig, qp
from shields.barriers import PairConstraints
from shields.qp.backends import DAQP_ACTIVE_LOWER, DAQP_ACTIVE_UPPER, FEASIBILITY_TOL
from shields.qp.dense import certify, daqp_dense_solve
from shields.qp.memory import sense_flags


def memories(shield):
    """The active-set memories of a centralized shield's QP1 and QP2 layers (None where not kept)."""
    strategy = shield._strategy
    return (strategy.qp1.qp.memory if strategy.qp1 is not None else None, strategy.qp2.qp.memory)


def _trajectory(name, n, steps, seed=0, qp1_bounds="none"):
    """States and unbounded PD nominals of a cascaded rollout: consecutive control steps."""
    config = ShieldConfig(warm_start=False, qp1_bounds=qp1_bounds)
    scenario = make_scenario(name, np.random.default_rng(seed), n)
    traj = rollout(scenario, scenario_policy(scenario), config, "cascaded", steps=steps)
    obstacles = scenario.obstacles if scenario.obstacles.shape[0] else None
    return traj, obstacles


def _count_iterations(monkeypatch):
    """Spy on daqp: the iterations of every call, appended to the returned list."""
    counts = []
    real = daqp.solve

    def spy(H, f, A, upper, lower, sense, *args, **kwargs):
        x, fval, exitflag, info = real(H, f, A, upper, lower, sense, *args, **kwargs)
        counts.append(info["iterations"])
        return x, fval, exitflag, info

    monkeypatch.setattr(daqp, "solve", spy)
    return counts


@pytest.mark.parametrize(
    "name, n, steps, qp1_bounds",
    [
        ("antipodal", 12, 200, "reachable"),
        ("antipodal", 20, 160, "reachable"),
        ("random", 14, 120, "reachable"),
        ("antipodal", 80, 50, "none"),
    ],
)
def test_warm_started_calls_give_the_independent_calls_answers(monkeypatch, name, n, steps, qp1_bounds):
    """Along a rollout (one dense QP per layer, constraint generation with all pairs, obstacles, k-d tree
    neighbours), a shield carrying its active sets returns what a fresh shield returns per call,
    with the same statuses, in fewer daqp iterations. The independent calls use daqp for every
    QP (exact, like the warm path; "auto" would give N = 80's first rounds to piqp, whose
    interior-point answers were up to 1.6e-3 off the exact optimum there). N = 80 runs the paper's
    unbounded QP1 (qp1_bounds="none"): its first 50 steps pose large QP1s, where the reachable QP1's
    scaled nominal poses none yet."""
    traj, obstacles = _trajectory(name, n, steps, qp1_bounds=qp1_bounds)
    cold = CascadedCBFShield(ShieldConfig(warm_start=False, solver="daqp", qp1_bounds=qp1_bounds))
    warm = CascadedCBFShield(ShieldConfig(qp1_bounds=qp1_bounds))
    counts = _count_iterations(monkeypatch)
    iterations = {"cold": 0, "warm": 0}
    for t in range(steps):
        results = {}
        for label, shield in (("cold", cold), ("warm", warm)):
            del counts[:]
            results[label] = shield.filter(traj.states[t], traj.nominal[t], obstacles)
            iterations[label] += sum(counts)
        (u_cold, info_cold), (u_warm, info_warm) = results["cold"], results["warm"]
        assert info_warm["qp1_status"] == info_cold["qp1_status"] and info_warm["qp2_status"] == info_cold["qp2_status"]
        np.testing.assert_allclose(info_warm["u_qp1"], info_cold["u_qp1"], atol=1e-6, err_msg=f"step {t}")
        np.testing.assert_allclose(u_warm, u_cold, atol=1e-6, err_msg=f"step {t}")
    assert iterations["warm"] < iterations["cold"], iterations


def test_a_wrong_remembered_set_changes_nothing(monkeypatch):
    """Memory that flags every row and bound active (or the wrong side of each bound), or whose warm
    solves all fail, still gives the cold answer: daqp drops wrong guesses, a failed warm solve is
    retried cold."""
    traj, _ = _trajectory("antipodal", 20, 120)
    t = 100
    states, u_nominal = traj.states[t], traj.nominal[t]
    reference, info_ref = CascadedCBFShield(ShieldConfig(warm_start=False)).filter(states, u_nominal)
    shield = CascadedCBFShield(ShieldConfig())
    rows = shield._rows(states, None)
    keys = qp.row_keys(rows.i, rows.j, 20)
    for flag in (DAQP_ACTIVE_UPPER, DAQP_ACTIVE_LOWER):
        for memory in memories(shield):
            memory.store(keys, 20, np.full(keys.shape[0], flag, dtype=np.intc), np.full(40, flag, dtype=np.intc))
        u, info = shield.filter(states, u_nominal)
        assert info["qp1_status"] == info_ref["qp1_status"] and info["qp2_status"] == info_ref["qp2_status"]
        np.testing.assert_allclose(u, reference, atol=1e-6)
    real = daqp.solve

    def warm_fails(H, f, A, upper, lower, sense, *args, **kwargs):
        if np.any(sense):
            return np.full(f.shape[0], np.nan), 0.0, -1, {"lam": np.zeros(upper.shape[0])}
        return real(H, f, A, upper, lower, sense, *args, **kwargs)

    shield.filter(states, u_nominal)  # memory now holds the true active sets
    monkeypatch.setattr(daqp, "solve", warm_fails)
    u, info = shield.filter(states, u_nominal)
    assert info["qp1_status"] == "optimal" and info["qp2_status"] == info_ref["qp2_status"]
    np.testing.assert_allclose(u, reference, atol=1e-6)


def test_tiny_qps_are_not_warm_started():
    """Below 64 rows daqp needs a few iterations cold, and the memory cost more than it saved."""
    traj, _ = _trajectory("antipodal", 6, 150)
    shield = CascadedCBFShield(ShieldConfig())
    for t in range(150):
        _, info = shield.filter(traj.states[t], traj.nominal[t])
    assert info["qp1_status"] == "optimal" and all(memory.n == -1 for memory in memories(shield))


def test_memory_belongs_to_one_swarm_size_and_reset_forgets_it():
    traj, _ = _trajectory("antipodal", 20, 110)
    shield = CascadedCBFShield(ShieldConfig())
    shield.filter(traj.states[100], traj.nominal[100])
    memory1, memory2 = memories(shield)
    assert memory1.n == 20 and memory1.keys.shape[0] > 0
    assert memory1.recall(np.arange(5), 19) is None  # another swarm size: no guess
    part = slice(0, 14)  # a 14-robot call in between (91 rows: warm-started when remembered)
    u14, _ = shield.filter(traj.states[100][part], traj.nominal[100][part])
    cold = CascadedCBFShield(ShieldConfig(warm_start=False))
    np.testing.assert_allclose(u14, cold.filter(traj.states[100][part], traj.nominal[100][part])[0], atol=1e-6)
    u20, _ = shield.filter(traj.states[101], traj.nominal[101])  # back to 20: the 14-robot set is not guessed
    np.testing.assert_allclose(u20, cold.filter(traj.states[101], traj.nominal[101])[0], atol=1e-6)
    shield.reset()
    assert memory1.n == memory2.n == -1 and memory1.keys.shape[0] == 0
    assert memories(CascadedCBFShield(ShieldConfig(warm_start=False))) == (None, None)


def test_env_episodes_with_the_same_seed_are_identical_after_a_warm_episode():
    """reset() clears the shield's memory: an episode does not depend on the one before it."""
    from safe_swarm_env import parallel_env

    env = parallel_env(n_agents=6, scenario="antipodal", max_steps=60)
    actions = {a: np.array([0.8, -0.3], dtype=np.float32) for a in env.possible_agents}

    def episode():
        env.reset(seed=4)
        out = []
        for _ in range(40):
            obs, *_ = env.step(actions)
            out.append(np.stack([obs[a] for a in env.possible_agents]))
        return np.stack(out)

    first = episode()
    env.reset(seed=9)
    for _ in range(15):
        env.step(actions)
    np.testing.assert_array_equal(episode(), first)


def test_one_huge_row_does_not_loosen_the_test_of_the_others(monkeypatch):
    """A row with c = 1e7 (two robots almost on top of each other) once scaled the feasibility
    tolerance of every row by 1 + max |c|, so constraint generation accepted a row violated by 0.5.
    Each row is now checked against 1 + |c_r|, on the generation and the one-QP paths."""
    n = 3
    cons = PairConstraints(
        np.array([0, 2]), np.array([1, -1]), np.array([[1.0, 0.0], [1.0, 0.0]]), np.array([[-1.0, 0.0], [0.0, 0.0]]),
        np.array([1e7, -0.5]),
    )  # fmt: skip
    reference, free, weights = np.zeros((n, 2)), np.full((n, 2), np.inf), np.ones((n, 2))
    for all_rows_below in (0, 64):  # generation; one dense QP
        monkeypatch.setattr(qp.layer, "DENSE_ROWS_BELOW", all_rows_below)
        for solver in ("auto", "clarabel"):
            result = qp.solve_cbf_qp(weights, reference, cons, -free, free, solver, 1e6)
            assert result.status == "optimal"
            assert cons.residual(result.x)[1] >= -1e-6, (all_rows_below, solver)
            np.testing.assert_allclose(result.x[2], [0.5, 0.0], atol=1e-6)


def test_warm_start_is_a_bool():
    with pytest.raises(ValueError, match="warm_start"):
        replace(ShieldConfig(), warm_start=1)


@pytest.mark.parametrize("layer", ["qp1", "qp2"])
def test_certificate_accepts_the_true_active_set_and_rejects_wrong_ones(layer):
    """The certificate (``qp.dense.certify``) against daqp on QP1 and QP2 (bounds included) of rollout states:
    given daqp's own active set it returns daqp's optimum; missing a binding row, guessing a row that should be
    free or freeing a bound that binds, it refuses without corrections; with two it returns daqp's
    optimum or refuses (the caller then asks daqp), and repairs some previous-step sets that fail."""
    from shields.barriers import double_integrator_constraints, unicycle_constraints
    from shields.linearization import feedback_linearize
    from shields.unicycle import input_bounds

    traj, _ = _trajectory("antipodal", 20, 160, qp1_bounds="none")  # the paper's QP1: QP2's bounds bind more
    config = ShieldConfig()
    shield = CascadedCBFShield(ShieldConfig(warm_start=False))
    checked = bounded = repaired = tried = 0
    previous = None
    for t in range(40, 160):
        states, u_nominal = traj.states[t], traj.nominal[t]
        rows = shield._rows(states, None)
        alpha_h = config.alpha_fn(rows.h)
        if layer == "qp1":
            cons, ref = double_integrator_constraints(rows, alpha_h), u_nominal
            lo, hi, w = np.full((20, 2), -np.inf), np.full((20, 2), np.inf), np.ones(40)
        else:  # QP2 of mode fl_qp2 (the FL of the nominal): rows bind there, after QP1 they seldom do
            cons = unicycle_constraints(rows, states, alpha_h)
            ref = feedback_linearize(states, u_nominal, config)
            (lo, hi), w = input_bounds(states, config), np.tile(config.H, 20)
        args = (cons.i, cons.j, cons.a, cons.b, cons.c, w, ref.ravel(), lo.ravel(), hi.ravel())
        x, lam = daqp_dense_solve(*args, 20)
        if x is None or not np.any(lam[40:]):
            previous = None
            continue
        rows_flags, bound_flags = sense_flags(lam[40:]), sense_flags(lam[:40])
        ok, x_cert, flags, _ = certify(*args, rows_flags, bound_flags, FEASIBILITY_TOL, 0)
        assert ok, t
        np.testing.assert_allclose(x_cert, x, atol=1e-9)
        np.testing.assert_array_equal(flags != 0, rows_flags != 0)
        missing = rows_flags.copy()
        missing[np.argmax(np.abs(lam[40:]))] = 0  # the row with the largest multiplier left out
        assert not certify(*args, missing, bound_flags, FEASIBILITY_TOL, 0)[0], t
        extra = rows_flags.copy()
        extra[np.argmax(cons.residual(x.reshape(20, 2)))] = 3  # the slackest row forced to equality
        assert not certify(*args, extra, bound_flags, FEASIBILITY_TOL, 0)[0], t
        guesses = [missing, extra]
        if bound_flags.any():  # a bound held at the optimum: freeing it must be refused too
            freed = bound_flags.copy()
            freed[np.flatnonzero(bound_flags)[0]] = 0
            assert not certify(*args, rows_flags, freed, FEASIBILITY_TOL, 0)[0], t
            bounded += 1
        # with corrections allowed, a wrong guess is repaired to daqp's optimum, or refused
        for guess, bounds in [(g, bound_flags) for g in guesses] + ([(rows_flags, freed)] if bound_flags.any() else []):
            ok, x_fixed, _, _ = certify(*args, guess, bounds, FEASIBILITY_TOL, 2)
            if ok:
                np.testing.assert_allclose(x_fixed, x, atol=1e-8)
        # the guess a control loop has: the previous step's active set
        if previous is not None:
            first_try = certify(*args, *previous, FEASIBILITY_TOL, 0)
            ok, x_fixed, _, _ = certify(*args, *previous, FEASIBILITY_TOL, 2)
            tried += 1
            repaired += ok and not first_try[0]
            assert ok or not first_try[0], t  # corrections never lose a set that passed
            if ok:
                np.testing.assert_allclose(x_fixed, x, atol=1e-8)
        previous = (rows_flags, bound_flags)
        checked += 1
    assert checked >= 5 and (layer == "qp1" or bounded >= 3), (checked, bounded)
    assert tried >= 20 and repaired >= 1, (repaired, tried)  # some step's set was off and got repaired


def test_wrappers_reset_the_shield_they_hold():
    from shields import DeadlockResolver, ShieldedPolicy

    traj, _ = _trajectory("antipodal", 20, 110)
    resolver = DeadlockResolver(CascadedCBFShield(ShieldConfig()))
    policy = ShieldedPolicy(lambda states: traj.nominal[100])
    resolver.filter(traj.states[100], traj.nominal[100])
    policy(traj.states[100])
    assert memories(resolver.shield)[0].n == 20 and memories(policy.shield)[0].n == 20
    resolver.reset()
    policy.reset()
    assert memories(resolver.shield)[0].n == -1 and memories(policy.shield)[0].n == -1


def test_filter_unicycle_warm_starts_too():
    """QP2 alone (unicycle actions) keeps its active set across calls and gives the independent answers."""
    from shields import feedback_linearize

    traj, _ = _trajectory("antipodal", 20, 160)
    config = ShieldConfig()
    cold = CascadedCBFShield(ShieldConfig(warm_start=False, solver="daqp"))
    warm = CascadedCBFShield(config)
    for t in range(60, 160):
        reference = feedback_linearize(traj.states[t], traj.nominal[t], config)
        u_cold, info_cold = cold.filter_unicycle(traj.states[t], reference)
        u_warm, info_warm = warm.filter_unicycle(traj.states[t], reference)
        assert info_warm["qp2_status"] == info_cold["qp2_status"]
        np.testing.assert_allclose(u_warm, u_cold, atol=1e-6, err_msg=f"step {t}")
    assert warm._qp2_alone.qp.memory.n == 20


def test_large_remembered_active_set_goes_to_the_sparse_backend_and_stays_exact(monkeypatch):
    """A remembered active set of more than ``WARM_ACTIVE_SPARSE_ABOVE`` rows and bounds that no longer certifies
    is re-solved by the sparse backend (daqp's work grows with that set's size cubed), whose answer is certified
    into the exact optimum and kept as the next guess: every call equals quadprog's optimum of the full QP, with
    QP2's finite box and QP1's unbounded one, and no warning leaks into the caller's loop."""
    import qpsolvers

    from shields.qp import backends

    if backends.LARGE_SOLVER not in qpsolvers.available_solvers or "quadprog" not in qpsolvers.available_solvers:
        pytest.skip("needs the sparse backend and quadprog")
    rng = np.random.default_rng(3)
    side = 12
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), axis=-1).reshape(-1, 2)
    for box in (2.0, np.inf):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            _large_remembered_set(monkeypatch, rng, grid, side, box)


def _large_remembered_set(monkeypatch, rng, grid, side, box):
    """Six consecutive calls of one warm layer on the grid's rows, each checked against quadprog."""
    import qpsolvers

    from shields.qp import generation

    n = side * side
    i, j = [], []
    for k, (x, y) in enumerate(grid):  # 4-neighbour rows: one connected cluster of 144 robots, 264 rows
        if x + 1 < side:
            i.append(k), j.append(k + 1)
        if y + 1 < side:
            i.append(k), j.append(k + side)
    i, j = np.array(i, dtype=np.intp), np.array(j, dtype=np.intp)
    edge = grid[j] - grid[i]
    turn = rng.uniform(-0.3, 0.3, i.shape[0])  # rows along the grid's edges, each turned a little
    normal = np.column_stack(
        [np.cos(turn) * edge[:, 0] - np.sin(turn) * edge[:, 1], np.sin(turn) * edge[:, 0] + np.cos(turn) * edge[:, 1]]
    )
    lo, hi = np.full((n, 2), -box), np.full((n, 2), box)
    layer = qp.CBFQP((1.0, 1.0), "auto", 1e6, warm_start=True)
    spent = []
    real = generation._solve_rows

    def spy(*args, **kwargs):
        spent.append(kwargs.get("sparse", False))
        return real(*args, **kwargs)

    monkeypatch.setattr(generation, "_solve_rows", spy)
    for step in range(6):
        c = -0.2 + 0.1 * rng.uniform(-1.0, 1.0, i.shape[0])  # every row violated at u = 0; 11 in a row fit the box
        cons = PairConstraints(i, j, normal.copy(), -normal, c)
        reference = 0.5 * rng.normal(size=(n, 2))
        result = layer.solve(cons, reference, lo, hi)
        A = cons.dense(n_robots=n)
        expected = qpsolvers.solve_qp(
            np.eye(2 * n), -reference.ravel(), G=-A, h=c, lb=lo.ravel(), ub=hi.ravel(), solver="quadprog"
        )
        assert result.status == "optimal", step
        np.testing.assert_allclose(result.x.ravel(), expected, atol=1e-5)
    assert any(spent), "no call reached the sparse backend through a large remembered active set"


@pytest.mark.parametrize("method", ["filter", "filter_unicycle"])
def test_obstacle_rows_are_remembered_by_robot_and_obstacle_as_the_reach_changes_them(monkeypatch, method):
    """A crossing among scattered obstacles, enough that only those within each robot's reach are posed
    (``neighbours.near_obstacles``), so the obstacle rows posed change from call to call. Keyed by (robot,
    obstacle) (``BarrierRows.obstacle``, ``CBFQP.keys_for``) the memory recalls each row's own flag and the warm
    shield needs far fewer daqp iterations than with the rows keyed by their place among the obstacle rows (the
    keys before session 13, which matched the flags to other rows: 4.8x the time at N = 100-1000), through the
    cascade and through QP2 alone; the answers are the same either way."""
    from benchmarks.command_scale import crossing_scene, pd, scattered_obstacles
    from safe_swarm_env import dynamics
    from shields.linearization import feedback_linearize
    from shields.qp import layer

    states, goals = crossing_scene(60, 0)
    obstacles = scattered_obstacles(states, 150, np.random.default_rng(1))
    config = ShieldConfig()
    trajectory = []
    driver = CascadedCBFShield(ShieldConfig(warm_start=False))
    for _ in range(40):
        u, _ = driver.filter(states, pd(states, goals), obstacles)
        command = pd(states, goals)  # filter_unicycle: the nominal through FL, [a, omega], unshielded
        trajectory.append((states, command if method == "filter" else feedback_linearize(states, command, config)))
        states = dynamics.step(states, u, config.dt)
    counts = _count_iterations(monkeypatch)
    real_keys = layer.row_keys
    totals, answers = {}, {}
    for label in ("by obstacle", "by place"):
        if label == "by place":
            monkeypatch.setattr(layer, "row_keys", lambda i, j, n, obstacle=None: real_keys(i, j, n))
        shield, answers[label] = CascadedCBFShield(config), []
        del counts[:]
        for s, command in trajectory:
            answers[label].append(getattr(shield, method)(s, command, obstacles)[0])
        totals[label] = sum(counts)
    for ours, theirs in zip(answers["by obstacle"], answers["by place"], strict=True):
        np.testing.assert_allclose(ours, theirs, atol=1e-5)
    assert totals["by obstacle"] < 0.5 * totals["by place"], totals
