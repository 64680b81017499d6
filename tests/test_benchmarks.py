"""A seeded slice of the benchmark suite: its control-loop windows are real consecutive states, and
the Robotarium comparison and summary report both of its measurements."""

import numpy as np
import pytest

from benchmarks import robotarium, run, sampled_cost
from benchmarks.common import sample_pool
from safe_swarm_env import dynamics
from shields import CascadedCBFShield, ShieldConfig


@pytest.fixture(scope="module")
def pool():
    return sample_pool(6, 4, quick=True)


def test_windows_are_consecutive_closed_loop_states(pool):
    """Each window replays its rollout: the cascaded shield on step t and the exact dynamics give step t + 1."""
    assert pool.windows and len(pool.samples) == 4
    config = ShieldConfig()
    shield = CascadedCBFShield(ShieldConfig(warm_start=False))
    for window in pool.windows:
        assert window.states.shape[0] == window.u_nominal.shape[0] == 25 + 1
        for t in range(window.states.shape[0] - 1):
            u, _ = shield.filter(window.states[t], window.u_nominal[t], window.obstacles)
            np.testing.assert_allclose(dynamics.step(window.states[t], u, config.dt), window.states[t + 1], atol=1e-9)


def test_robotarium_comparison_reports_loop_and_independent_calls(pool):
    if not robotarium.robotarium_available():
        pytest.skip("robotarium-python-simulator not installed (the bench extra)")
    result = robotarium.compare(pool, repeats=1, loop_repeats=1)
    assert result.calls == len(pool.samples)
    assert result.loop_calls == sum(w.states.shape[0] - 1 for w in pool.windows)
    for value in (result.robotarium, result.loop_robotarium, *result.ours.values(), *result.loop.values()):
        assert np.isfinite(value) and value > 0
    text = run.summary({"robotarium": [result]})
    assert "N = 6, nominal `pd`, control loop" in text and "N = 6, nominal `pd`, independent calls" in text
    assert "control loop" in robotarium.table([result]) and "independent calls" in robotarium.table([result])


def test_sampled_cost_times_both_variants_on_the_same_windows(pool):
    results = sampled_cost.run({6: pool}, rounds=1)
    calls = sum(w.states.shape[0] - 1 for w in pool.windows)
    assert [r.variant for r in results] == [label for label, _ in sampled_cost.VARIANTS]
    assert all(r.calls == calls and 0 < r.median <= r.p90 <= r.p99 for r in results)
    assert "median vs continuous" in sampled_cost.table(results)


def test_issue_14_tables_render_a_small_run(monkeypatch):
    """The command-scale suite's pieces on tiny inputs: closed-loop crossings (one of them whole, so its phases and
    the targets read off it render), the sweep, the seeds, the tables, the summary."""
    from benchmarks import command_scale

    monkeypatch.setattr(command_scale, "WHOLE_SECONDS", 0.1)  # five calls make a whole crossing here
    monkeypatch.setattr(command_scale, "PHASES", ((0.0, 0.04), (0.04, 0.1)))
    config = ShieldConfig(qp1_bounds="reachable")
    label = command_scale.QP1_VARIANTS["reachable"]
    crossing = [
        command_scale.closed_loop(n, config, None, 5, float("inf"), label=f"unbounded PD, QP1 {label}")
        for n in (100, 1000)
    ]
    assert all(r.calls == 5 == len(r.times) and r.whole and np.isfinite(r.stats["median"]) for r in crossing)
    assert all(r.min_distance > config.safe_distance - 0.01 and r.home == 0.0 for r in crossing)  # 0.1 s: none home
    first, rest = crossing[0].phase(0.0, 0.04), crossing[0].phase(0.04, 0.1)
    assert first["max"] == max(crossing[0].times[:2]) and rest["max"] == max(crossing[0].times[2:])
    cut = command_scale.closed_loop(100, config, None, 50, 0.0, label="cut by its budget")
    assert cut.calls == 1 and not cut.whole
    sweep = command_scale.run_sweep(True, config, n=64)
    assert [s["k"] for s in sweep] == list(command_scale.SWEEP) * len(command_scale.QP1_VARIANTS)
    seeds = command_scale.run_seeds(True, config)
    per_seed = 1 + 2 * len(command_scale.DENSITIES)  # per seed: the crossing, then densities x 2 commands
    assert len(seeds) == len(command_scale.SEEDS) * per_seed
    assert sorted(r["seed"] for r in seeds) == sorted(s for s in command_scale.SEEDS for _ in range(per_seed))
    assert all(np.isfinite(r["stats"]["median"]) and r["calls"] >= 1 for r in seeds)
    orca = command_scale.run_orca(True, config)
    assert [(r["n"], r["states"]) for r in orca] == [(100, 2)]
    found = {"crossing": crossing, "sweep": sweep, "slow": [], "orca": orca, "seeds": seeds}
    text = command_scale.tables(**found)
    assert "Grid crossing" in text and "Command magnitude" in text and "t(1000) / t(100)" in text
    assert "by phase" in text and "0.04-0.1" in text and "2 over 0.2 s" in text
    assert "other seeds" in text and "robots/m^2" in text
    summary = run.summary({"command_scale": found})
    assert "random dense N = 1000" in summary and "whole crossing" in summary and "slowest phase" in summary


def test_env_throughput_finds_mpe2_under_either_name():
    """mpe2 1.2 ships simple_spread_v4 (1.1: v3); the comparison must find whichever is installed, not skip it."""
    pytest.importorskip("mpe2")
    from benchmarks.env_throughput import _mpe2_spread

    found = _mpe2_spread()
    assert found is not None and found[1].startswith("simple_spread_v")
    assert callable(found[0].parallel_env)


def test_a_partial_run_keeps_summary_md(monkeypatch, capsys):
    """``--only`` with a suite that feeds summary.md prints that suite's rows and leaves summary.md (which holds the
    other suites' figures) alone."""
    rows = [
        {"env": "MPE2 simple_spread", "shield": "-", "rate": 1000.0},
        {"env": "safe_swarm billiard", "shield": "cascaded", "rate": 3500.0},
    ]
    written = []
    monkeypatch.setattr(run.env_throughput, "run", lambda *args: rows)
    monkeypatch.setattr(run.env_throughput, "table", lambda found: "table")
    monkeypatch.setattr(run, "write", lambda name, *args: written.append(name))
    run.main(["--quick", "--only", "env_throughput"])
    assert written == ["env_throughput.md"]
    assert "3.50x (3,500 vs 1,000 steps/s)" in capsys.readouterr().out


def test_the_allocator_suite_times_the_same_loop_in_both_environments(monkeypatch):
    """``benchmarks.allocator`` runs a child process per environment: each reports one time and one fault count per
    call of the seeded crossing, the tuned child gets ``GLIBC_TUNABLES`` and the plain one does not inherit it, and
    the table has a row for each."""
    from benchmarks import allocator

    if not allocator.available():
        pytest.skip("not a glibc Linux")
    seen = []
    spawn = allocator._spawn

    def spy(scene, tuned):
        seen.append(tuned)
        return spawn(scene, tuned)

    monkeypatch.setenv("GLIBC_TUNABLES", allocator.TUNED)  # must not leak into the plain child
    monkeypatch.setattr(allocator, "_spawn", spy)
    monkeypatch.setattr(allocator, "QUICK_SCENES", (("cascaded", "unbounded PD", 20, allocator.SKIP_CALLS + 5),))
    got = allocator.run(quick=True)
    assert seen == [False, True]
    for tuned in (False, True):
        found = got[0]["found"][tuned]
        assert len(found["times"]) == len(found["faults"]) == 5
        assert all(t > 0 for t in found["times"]) and all(f >= 0 for f in found["faults"])
    text = allocator.table(got)
    assert "as it comes" in text and "`TUNED`" in text and "N = 20" in text


def test_a_child_of_the_allocator_suite_sees_only_its_own_tunables(monkeypatch):
    """The plain child runs without ``GLIBC_TUNABLES`` even when the parent has it; the tuned one with ``TUNED``."""
    from benchmarks import allocator

    captured = []
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.check=0")

    def fake(args, env, **kwargs):
        captured.append(env.get("GLIBC_TUNABLES"))
        return type("Done", (), {"stdout": '{"times": [1.0], "faults": [0]}\n'})()

    monkeypatch.setattr(allocator.subprocess, "run", fake)
    for tuned in (False, True):
        assert allocator._spawn(("cascaded", "unbounded PD", 5, 1), tuned) == {"times": [1.0], "faults": [0]}
    assert captured == [None, allocator.TUNED]
