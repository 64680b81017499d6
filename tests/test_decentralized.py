"""Decentralized mode: the batched planar QP solver, share of responsibility, and the closed loop."""

import numpy as np
import pytest
import qpsolvers

from shields import DISTANCE_TOLERANCE, CascadedCBFShield, ShieldConfig
from shields.barriers import cartesian, headway_rows, unicycle_constraints
from shields.decentralized import capability_split, shares, solve_planar_qps
from shields.unicycle import input_bounds

from .conftest import random_states


def test_planar_solver_matches_a_qp_backend(rng):
    checked = infeasible = 0
    for _ in range(100):
        n, k = 6, 7
        ref = rng.normal(size=(n, 2))
        G = rng.normal(size=(n, k, 2))
        c = rng.normal(size=(n, k)) + 1.0
        mask = rng.random((n, k)) < 0.8
        y, feasible = solve_planar_qps(ref, G, c, mask)
        for r in range(n):
            rows = mask[r]
            if not rows.any():
                np.testing.assert_array_equal(y[r], ref[r])
                continue
            x = qpsolvers.solve_qp(np.eye(2), -ref[r], -G[r][rows], c[r][rows], solver="daqp")
            if x is None:
                assert not feasible[r]
                infeasible += 1
                continue
            assert feasible[r]
            np.testing.assert_allclose(y[r], x, atol=1e-8)
            checked += 1
    assert checked > 200 and infeasible > 20


def test_shares_add_up_to_the_pair_rows(rng):
    """Any inputs meeting both robots' shares meet the joint pair row: the safety of the split."""
    config = ShieldConfig()
    states = random_states(rng, 5, side=0.8)
    p, v = cartesian(states)
    i, j = np.triu_indices(5, k=1)
    rows = headway_rows(p, v, i, j, np.array([[2.0, 2.0, 0.3]]), config.safe_distance, config.headway)
    cons = unicycle_constraints(rows, states, config.alpha_fn(rows.h))
    lo, hi = input_bounds(states, config)
    split = capability_split(cons, lo, hi)
    G, c, mask, _ = shares(cons, 5, None, split)
    for _ in range(200):
        u = rng.uniform(lo, hi)
        own = np.einsum("nkd,nd->nk", G, u) + c
        share_ok = np.all((own >= 0) | ~mask, axis=1)  # (N,) robot meets every share it holds
        joint = cons.residual(u)
        pair_ok = share_ok[cons.i] & np.where(cons.j >= 0, share_ok[np.maximum(cons.j, 0)], True)
        assert np.all(joint[pair_ok] >= -1e-12)


def test_capability_split_keeps_a_lone_row_feasible():
    # robot 0 at rest, side-on to robot 1: it cannot act on the row, so robot 1 takes the deficit
    states = np.array([[0.0, 0.0, 0.0, np.pi / 2], [0.5, 0.0, -0.3, 0.0]])  # robot 1 reverses towards 0
    config = ShieldConfig()
    p, v = cartesian(states)
    rows = headway_rows(p, v, np.array([0]), np.array([1]), None, config.safe_distance, config.headway)
    cons = unicycle_constraints(rows, states, config.alpha_fn(rows.h))
    lo, hi = input_bounds(states, config)
    assert cons.c[0] < 0
    split = capability_split(cons, lo, hi)
    assert split[0] == pytest.approx(0.0)
    u, info = CascadedCBFShield(ShieldConfig(mode="decentralized")).filter(states, np.zeros((2, 2)))
    assert info["qp2_status"] == "optimal"
    assert cons.residual(u)[0] >= -1e-9


@pytest.mark.parametrize("seed", range(3))
def test_decentralized_keeps_sparse_scenes_safe(seed):
    from agents import scenario_policy
    from evaluation.rollout import rollout
    from safe_swarm_env.scenarios import make_scenario

    scenario = make_scenario("random", np.random.default_rng(seed), n_agents=8)
    config = ShieldConfig()
    traj = rollout(scenario, scenario_policy(scenario), config, "decentralized", steps=600)
    assert traj.min_distance.min() >= config.safe_distance - DISTANCE_TOLERANCE
    assert traj.min_clearance.min() >= -DISTANCE_TOLERANCE
    assert np.all(np.isfinite(traj.states))


def test_communication_radius_hides_far_robots():
    states = np.array([[0.0, 0.0, 0.9, 0.0], [2.2, 0.0, 0.9, np.pi]])  # head-on, 2.2 m apart
    push = np.array([[1.0, 0.0], [-1.0, 0.0]])
    blind = CascadedCBFShield(ShieldConfig(mode="decentralized", communication_radius=2.0))
    seeing = CascadedCBFShield(ShieldConfig(mode="decentralized", communication_radius=3.0))
    u_blind, _ = blind.filter(states, push)
    u_seeing, _ = seeing.filter(states, push)
    assert u_blind[0, 0] > 0.5 and u_seeing[0, 0] < 0  # only the robot that sees the other brakes


def test_communication_radius_below_the_derived_minimum_is_rejected():
    config = ShieldConfig(mode="decentralized")
    assert config.min_communication_radius == pytest.approx(0.3 + 2 * 0.8 * 1.0 + 2 * 1.0 * 0.02)
    with pytest.raises(ValueError, match=r"communication_radius.*minimum for these limits is 1\.94 m"):
        ShieldConfig(mode="decentralized", communication_radius=1.0)
    ShieldConfig(mode="decentralized", communication_radius=config.min_communication_radius)  # the bound itself is fine
    slow = ShieldConfig(mode="decentralized", v_max=0.25, communication_radius=1.0)  # slower robots need less
    assert slow.min_communication_radius < 1.0


# --- deadlock resolution ----------------------------------------------------------------------


def _swap(n, shield, resolve, steps=1500, seed=0):
    from agents import scenario_policy
    from evaluation.rollout import rollout
    from safe_swarm_env.scenarios import make_scenario

    scenario = make_scenario("antipodal", np.random.default_rng(seed), n_agents=n)
    traj = rollout(scenario, scenario_policy(scenario), ShieldConfig(), shield, steps, resolve_deadlocks=resolve)
    home = np.linalg.norm(traj.states[-1, :, :2] - scenario.goals, axis=1) < 0.1
    return home.mean(), traj.min_distance.min()


def test_right_hand_detours_resolve_the_fl_qp2_deadlock():
    stuck, _ = _swap(4, "fl_qp2", resolve=False)
    resolved, dmin = _swap(4, "fl_qp2", resolve=True)
    assert stuck == 0.0 and resolved == 1.0
    assert dmin >= ShieldConfig().safe_distance - DISTANCE_TOLERANCE  # detours go through the shield


def test_decentralized_with_resolution_completes_a_swap_safely():
    home, dmin = _swap(8, "decentralized", resolve=True)
    assert home == 1.0 and dmin >= ShieldConfig().safe_distance - DISTANCE_TOLERANCE


@pytest.mark.parametrize(
    ("kwargs", "match"), [({"stall_time": 0.0}, "stall_time"), ({"turn": 4.0}, "turn"), ({"min_command": -1}, "min")]
)
def test_resolver_rejects_bad_parameters(kwargs, match):
    from shields import DeadlockResolver

    with pytest.raises(ValueError, match=match):
        DeadlockResolver(CascadedCBFShield(), **kwargs)


def test_round_two_stops_at_its_exact_rung_and_round_three_gives_the_same_inputs():
    """Round 2 of the decentralized QP2 (the robots whose share is infeasible, solved jointly) stops at its exact
    rung: when that joint QP is infeasible, round 3 re-solves every robot round 2 did, so a relaxed round 2 would
    be thrown away. On a 30-robot crossing whose jam makes round 2 infeasible, the shield's inputs equal, call for
    call, those of a shield whose round 2 relaxes, and round 2 is infeasible in some calls."""
    from benchmarks.command_scale import crossing_scene, pd
    from safe_swarm_env import dynamics

    config = ShieldConfig(mode="decentralized")
    states, goals = crossing_scene(30, 0)
    ours, relaxing = CascadedCBFShield(config), CascadedCBFShield(config)
    solve, exact_solve = relaxing._strategy._joint.solve, ours._strategy._joint.solve
    round_two, asked = [], []  # the relaxing shield's round-2 outcomes; our rounds' relax flags

    def relaxed_solve(*args, relax=True, **kwargs):
        result = solve(*args, **kwargs)  # relaxed when the exact rung fails, whichever round asks
        if not relax:
            round_two.append(result.status)
        return result

    def recorded_solve(*args, relax=True, **kwargs):
        asked.append(relax)
        return exact_solve(*args, relax=relax, **kwargs)

    relaxing._strategy._joint.solve, ours._strategy._joint.solve = relaxed_solve, recorded_solve
    for _ in range(120):
        u_nominal = pd(states, goals, config.a_max)
        u, info = ours.filter(states, u_nominal)
        u_relaxing, info_relaxing = relaxing.filter(states, u_nominal)
        np.testing.assert_array_equal(u, u_relaxing)
        assert info["qp2_status"] == info_relaxing["qp2_status"]
        states = dynamics.step(states, u, config.dt)
    assert round_two.count("relaxed") >= 10  # round 2's joint QP had no exact optimum in these calls
    assert asked.count(False) == len(round_two)  # our round 2 asked for its exact rung alone, every time


def test_a_large_overlapping_crowd_relaxes_instead_of_braking():
    """600 robots on a 0.28 m grid (D_s = 0.3 m: every neighbour pair overlaps), moving: nearly every QP2 share is
    infeasible, rounds 2 and 3 fail exactly, and round 3's relaxed rung is one slack QP over the whole crowd (too
    large for the interior point), solved by generation through piqp. With that QP's cost as it stood (rho = 1e6)
    piqp ran out of iterations and the crowd braked (34 s, "failed"); it must relax, within the box, finite."""
    from benchmarks.command_scale import pd

    n = 600
    rng = np.random.default_rng(3)
    side = int(np.ceil(np.sqrt(n)))
    cells = np.stack(np.meshgrid(np.arange(side), np.arange(side)), axis=-1).reshape(-1, 2)[:n] * 0.28
    states = np.column_stack([cells - cells.mean(axis=0) + rng.normal(0.0, 0.03, (n, 2)), rng.uniform(-1, 1, n),
                              rng.uniform(-np.pi, np.pi, n)])  # fmt: skip
    goals = rng.uniform(-10.0, 10.0, (n, 2))
    config = ShieldConfig(mode="decentralized", warm_start=False)
    u, info = CascadedCBFShield(config).filter(states, pd(states, goals, config.a_max))
    assert info["infeasible_robots"].sum() > n // 2
    assert info["qp2_status"] == "relaxed"
    lo, hi = input_bounds(states, config)
    assert np.isfinite(u).all() and np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
