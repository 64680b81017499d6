"""Reproductions of the paper's Fig. 2, Fig. 4 and the deadlock claim of Sec. IV.C.

Each ``*_metrics`` function runs the closed loop and returns plain numbers (tested); each
``plot_*`` function draws the figure from the same run (used by ``examples/`` and the CLI).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from agents import scenario_policy
from safe_swarm_env.scenarios import Scenario, make_scenario
from shields import DISTANCE_TOLERANCE, ShieldConfig

from .rollout import Trajectory, rollout

GOAL_TOLERANCE = 0.05  # [m] a robot is home when this close to its goal ...
REST_SPEED = 0.05  # [m/s] ... and slower than this
EARLY_SECONDS = 0.5  # [s] Fig. 2's robots must first move apart within this long
# the paper's shield: its QP1 (16) poses the raw nominal, unbounded (the library's default bounds QP1 by what
# the robots can realise, ShieldConfig.qp1_bounds; README "QP1's bound"); every other value is the default's
PAPER_CONFIG = ShieldConfig(qp1_bounds="none")


def formation_time(traj: Trajectory, goals: np.ndarray) -> float:
    """First time [s] after which every robot stays home (within GOAL_TOLERANCE, at rest); inf if never."""
    home = _home(traj, goals).all(axis=1)  # (T + 1,)
    if not home[-1]:
        return float("inf")
    last_away = np.flatnonzero(~home)
    return float((last_away[-1] + 1 if last_away.size else 0) * traj.dt)


def _home(traj: Trajectory, goals: np.ndarray, tolerance: float = GOAL_TOLERANCE) -> np.ndarray:
    err = np.linalg.norm(traj.states[:, :, :2] - goals, axis=2)
    return (err < tolerance) & (np.abs(traj.states[:, :, 2]) < REST_SPEED)


# --- Fig. 2: robustness of the ZCBF, starting inside the unsafe set ----------------------------


@dataclass(frozen=True)
class Fig2Metrics:
    initial_distance: float
    initial_barrier: float
    recovery_time: float  # [s] first time the distance is back to D_s - DISTANCE_TOLERANCE
    moved_apart_first: bool  # both robots first move away from their (crossing) goals
    min_barrier_after_recovery: float
    barrier_never_below_start: bool


def fig2(seed: int = 0, seconds: float = 8.0) -> tuple[Scenario, Trajectory]:
    scenario = make_scenario("two_robots", np.random.default_rng(seed))
    config = PAPER_CONFIG
    return scenario, rollout(scenario, scenario_policy(scenario), config, steps=round(seconds / config.dt))


def fig2_metrics(scenario: Scenario, traj: Trajectory) -> Fig2Metrics:
    ds = scenario.safe_distance
    recovered = np.flatnonzero(traj.min_distance >= ds - DISTANCE_TOLERANCE)
    k = int(recovered[0]) if recovered.size else len(traj.min_distance) - 1
    x = traj.states[:, :, 0]
    early = min(round(EARLY_SECONDS / traj.dt), len(x) - 1)
    return Fig2Metrics(
        initial_distance=float(traj.min_distance[0]),
        initial_barrier=float(traj.barriers[0].min()),
        recovery_time=float(k * traj.dt) if recovered.size else float("inf"),
        moved_apart_first=bool(x[early, 0] < x[0, 0] and x[early, 1] > x[0, 1]),
        min_barrier_after_recovery=float(traj.barriers[k:].min()),
        barrier_never_below_start=bool(traj.barriers.min() >= traj.barriers[0].min() - 1e-9),
    )


# --- Fig. 4: six robots into a billiard rack around obstacles ---------------------------------


@dataclass(frozen=True)
class Fig4Metrics:
    min_pair_barrier: float  # over every pair and step
    min_obstacle_barrier: float
    min_distance: float  # [m], D_s = 0.3
    min_obstacle_clearance: float  # [m] surface distance minus D_s / 2
    formation_time: float  # [s]
    final_formation_error: float  # [m] max over robots of |p - goal|
    fallback_steps: int
    median_filter_time_us: float


def fig4(
    seed: int = 0, seconds: float = 70.0, shield: str = "cascaded", config: ShieldConfig | None = None
) -> tuple[Scenario, Trajectory]:
    """The billiard scene of Fig. 4 under ``shield``; ``config`` defaults to the paper's shield (``PAPER_CONFIG``)."""
    config = PAPER_CONFIG if config is None else config
    scenario = make_scenario("billiard", np.random.default_rng(seed))
    return scenario, rollout(scenario, scenario_policy(scenario), config, shield, steps=round(seconds / config.dt))


def fig4_metrics(scenario: Scenario, traj: Trajectory) -> Fig4Metrics:
    robot_rows = traj.pairs[:, 1] >= 0
    return Fig4Metrics(
        min_pair_barrier=float(traj.barriers[:, robot_rows].min()),
        min_obstacle_barrier=float(traj.barriers[:, ~robot_rows].min()),
        min_distance=float(traj.min_distance.min()),
        min_obstacle_clearance=float(traj.min_clearance.min()),
        formation_time=formation_time(traj, scenario.goals),
        final_formation_error=float(np.linalg.norm(traj.states[-1, :, :2] - scenario.goals, axis=1).max()),
        fallback_steps=int(sum(s in ("relaxed", "failed") for s in traj.qp1_status + traj.qp2_status)),
        median_filter_time_us=float(np.median(traj.solve_time) * 1e6),
    )


# --- Sec. IV.C: antipodal swaps, cascaded vs FL + QP2 -----------------------------------------


@dataclass(frozen=True)
class SwapRow:
    n_agents: int
    shield: str
    episodes: int
    home_fraction: float  # robots home at the end / all robots
    mean_time_to_goal: float  # [s] over robots that got home
    min_distance: float  # [m] over all episodes
    median_filter_time_us: float


def antipodal_table(
    sizes=(4, 8, 12, 16), seeds=range(5), seconds: float = 40.0, shields=("cascaded", "fl_qp2"), config=None
):
    """One row per (size, shield): fraction home, time to goal, minimum distance (``config``: ``PAPER_CONFIG``)."""
    config = PAPER_CONFIG if config is None else config
    rows = []
    for n in sizes:
        for shield in shields:
            home, times, dmin, solve = [], [], [], []
            for seed in seeds:
                scenario = make_scenario("antipodal", np.random.default_rng(seed), n_agents=n)
                traj = rollout(scenario, scenario_policy(scenario), config, shield, round(seconds / config.dt))
                at_home = _home(traj, scenario.goals, 0.1)
                home.append(at_home[-1])
                reached = np.argmax(at_home, axis=0)  # first step each robot is home
                times.extend((reached[at_home[-1]] * traj.dt).tolist())
                dmin.append(traj.min_distance.min())
                solve.append(np.median(traj.solve_time))
            rows.append(
                SwapRow(
                    n_agents=n,
                    shield=shield,
                    episodes=len(list(seeds)),
                    home_fraction=float(np.mean(np.concatenate(home))),
                    mean_time_to_goal=float(np.mean(times)) if times else float("inf"),
                    min_distance=float(np.min(dmin)),
                    median_filter_time_us=float(np.median(solve) * 1e6),
                )
            )
    return rows


def swap_markdown(rows) -> str:
    lines = [
        "| robots | shield | episodes | robots home | mean time to goal [s] | min distance [m] | median filter [us] |",
        "|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        time_to_goal = f"{r.mean_time_to_goal:.1f}" if np.isfinite(r.mean_time_to_goal) else "- (none home)"
        lines.append(
            f"| {r.n_agents} | {r.shield} | {r.episodes} | {r.home_fraction:.0%} | {time_to_goal} | "
            f"{r.min_distance:.3f} | {r.median_filter_time_us:.0f} |"
        )
    return "\n".join(lines)


def write_json(path: Path, payload) -> None:
    def default(obj):
        if hasattr(obj, "__dataclass_fields__"):
            return asdict(obj)
        raise TypeError(type(obj))

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2, default=default) + "\n")


# --- plots -------------------------------------------------------------------------------------


def _robot_paths(ax, scenario: Scenario, traj: Trajectory, every: int = 50) -> None:
    from matplotlib import colormaps
    from matplotlib.patches import Circle

    colors = colormaps["tab10"](np.arange(scenario.n_agents) % 10)
    for x, y, r in scenario.obstacles:
        ax.add_patch(Circle((x, y), r, color="0.4", alpha=0.6))
    for k in range(scenario.n_agents):
        path = traj.states[:, k]
        ax.plot(path[:, 0], path[:, 1], color=colors[k], lw=1.2)
        for s in path[::every]:
            ax.add_patch(Circle(s[:2], traj_safe_radius(scenario), fill=False, color=colors[k], lw=0.4, alpha=0.5))
        end = path[-1]
        ax.arrow(end[0], end[1], 0.15 * np.cos(end[3]), 0.15 * np.sin(end[3]), color=colors[k], width=0.01)
        ax.plot(*scenario.goals[k], marker="*", color=colors[k], ms=10, mec="k", mew=0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def traj_safe_radius(scenario: Scenario) -> float:
    return (scenario.safe_distance or ShieldConfig().safe_distance) / 2


def plot_fig2(scenario: Scenario, traj: Trajectory, out: Path) -> None:
    from matplotlib.figure import Figure  # no pyplot: the caller's backend and figures stay as they were

    fig = Figure(figsize=(11, 4))
    a, b = fig.subplots(1, 2)
    _robot_paths(a, scenario, traj, every=25)
    a.set_title("(a) paths: start 0.2 m apart, D_s = 0.6 m")
    t = np.arange(len(traj.min_distance)) * traj.dt
    b.plot(t, traj.barriers[:, 0], label="barrier h (14)")
    b.plot(t, traj.min_distance, label="distance [m]")
    b.axhline(0, color="k", lw=0.6)
    b.axhline(scenario.safe_distance, color="C1", ls="--", lw=0.8, label="D_s")
    b.set_xlabel("t [s]")
    b.set_ylim(-0.6, 3.5)
    b.legend()
    b.set_title("(b) barrier and distance")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def plot_fig4(scenario: Scenario, traj: Trajectory, out: Path) -> None:
    from matplotlib.figure import Figure  # no pyplot: the caller's backend and figures stay as they were

    fig = Figure(figsize=(13, 7.5))
    grid = fig.add_gridspec(2, 3)
    ax = fig.add_subplot(grid[:, :2])
    _robot_paths(ax, scenario, traj)
    for tail, head in scenario.graph.edges:
        p, q = scenario.goals[tail], scenario.goals[head]
        ax.plot([p[0], q[0]], [p[1], q[1]], "k:", lw=0.8)
    ax.set_title("Fig. 4: six robots into a billiard rack (dotted: formation graph)")
    t = np.arange(traj.barriers.shape[0]) * traj.dt
    bx = fig.add_subplot(grid[0, 2])
    robot_rows = traj.pairs[:, 1] >= 0
    bx.plot(t, traj.barriers[:, robot_rows], lw=0.7)
    bx.plot(t, traj.barriers[:, ~robot_rows], lw=0.7, ls="--")
    bx.axhline(0, color="k", lw=0.8)
    bx.set_ylim(-0.1, 2.0)
    bx.set_title("every pairwise CBF (dashed: obstacles)")
    bx.set_xlabel("t [s]")
    ex = fig.add_subplot(grid[1, 2])
    err = np.linalg.norm(traj.states[:, :, :2] - scenario.goals, axis=2)
    ex.semilogy(t, np.maximum(err.max(axis=1), 1e-4), label="max robot error")
    if len(scenario.graph.edges):
        edge_err = [np.linalg.norm(scenario.graph.error(p), axis=1).max() for p in traj.states[:, :, :2]]
        ex.semilogy(t, np.maximum(edge_err, 1e-4), label="max edge error |z_ref - z|")
    ex.axhline(GOAL_TOLERANCE, color="k", ls="--", lw=0.6)
    ex.set_xlabel("t [s]")
    ex.set_ylabel("[m]")
    ex.legend()
    ex.set_title("formation error")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
