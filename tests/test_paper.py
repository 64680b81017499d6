"""The paper's figures, reproduced: Fig. 2 recovery, Fig. 4 formation, Sec. IV.C deadlock claim."""

import numpy as np
import pytest

from agents import scenario_policy
from evaluation.paper import antipodal_table, fig2, fig2_metrics, fig4, fig4_metrics
from evaluation.rollout import rollout
from safe_swarm_env.scenarios import make_scenario
from shields import BARRIER_TOLERANCE, DISTANCE_TOLERANCE, ShieldConfig


def test_fig2_robots_starting_inside_the_unsafe_set_recover():
    scenario, traj = fig2(seed=0)
    m = fig2_metrics(scenario, traj)
    assert m.initial_distance == pytest.approx(0.2, abs=0.02)
    assert m.initial_barrier == pytest.approx(-0.4, abs=0.02)
    assert m.moved_apart_first  # pushed apart although commanded towards each other
    assert m.recovery_time <= 3.5  # the paper: back to D_s within about 3.5 s
    assert m.barrier_never_below_start
    assert m.min_barrier_after_recovery >= -BARRIER_TOLERANCE


@pytest.fixture(scope="module")
def billiard_run():
    return fig4(seed=0, seconds=40.0)


def test_fig4_every_pairwise_cbf_stays_non_negative_within_tolerance(billiard_run):
    scenario, traj = billiard_run
    m = fig4_metrics(scenario, traj)
    assert m.min_pair_barrier >= -BARRIER_TOLERANCE
    assert m.min_obstacle_barrier >= -BARRIER_TOLERANCE
    assert m.min_distance >= ShieldConfig().safe_distance - DISTANCE_TOLERANCE
    assert m.min_obstacle_clearance >= -DISTANCE_TOLERANCE
    assert m.fallback_steps == 0


def test_fig4_formation_is_reached_and_limits_hold(billiard_run):
    scenario, traj = billiard_run
    m = fig4_metrics(scenario, traj)
    assert m.formation_time < 40.0
    assert m.final_formation_error < 0.05
    cfg = ShieldConfig()
    assert np.abs(traj.states[:, :, 2]).max() <= cfg.v_max + 1e-9
    assert np.abs(traj.inputs[:, :, 0]).max() <= cfg.a_max + 1e-9
    assert np.abs(traj.inputs[:, :, 1]).max() <= cfg.omega_max + 1e-9


def test_unshielded_billiard_collides():
    """The shield is what keeps Fig. 4 safe: the same PD loop without it violates D_s."""
    _, traj = fig4(seed=0, seconds=20.0, shield="none")
    assert traj.min_distance.min() < ShieldConfig().safe_distance - DISTANCE_TOLERANCE


def test_sec4c_cascaded_resolves_swaps_that_deadlock_fl_qp2():
    rows = {r.shield: r for r in antipodal_table(sizes=(6,), seeds=range(2), seconds=25.0)}
    assert rows["cascaded"].home_fraction == 1.0
    assert rows["fl_qp2"].home_fraction < 0.5  # the unicycle CBF-QP alone stalls (Sec. IV.C)
    for row in rows.values():
        assert row.min_distance >= ShieldConfig().safe_distance - DISTANCE_TOLERANCE


@pytest.mark.parametrize("seed", range(4))
def test_seeded_random_rollouts_stay_safe(seed):
    rng = np.random.default_rng(seed)
    scenario = make_scenario("random", rng, n_agents=int(rng.integers(3, 10)))
    traj = rollout(scenario, scenario_policy(scenario), ShieldConfig(), "cascaded", steps=500)
    assert traj.min_distance.min() >= ShieldConfig().safe_distance - DISTANCE_TOLERANCE
    assert traj.min_clearance.min() >= -DISTANCE_TOLERANCE
    assert traj.barriers.min() >= -BARRIER_TOLERANCE
    assert np.all(np.isfinite(traj.states))


def test_rollouts_are_deterministic():
    a = fig2(seed=3, seconds=2.0)[1]
    b = fig2(seed=3, seconds=2.0)[1]
    np.testing.assert_array_equal(a.states, b.states)


def test_paper_plots_leave_the_callers_matplotlib_backend_alone(tmp_path):
    import matplotlib

    from evaluation.paper import fig2, plot_fig2

    before = matplotlib.get_backend()
    matplotlib.use("svg")
    try:
        scenario, traj = fig2(0, 0.5)
        plot_fig2(scenario, traj, tmp_path / "fig2.png")
        assert matplotlib.get_backend() == "svg" and (tmp_path / "fig2.png").stat().st_size > 0
    finally:
        matplotlib.use(before)
