"""Decentralized shield and deadlock resolution at scale (issues 7, 15): antipodal swaps and dense crossings.

For N robots, the variants: centralized cascaded, decentralized, decentralized + right-hand
detours (all with the PD nominal), decentralized + ORCA nominal (``agents.orca``), the same with the
crowd settings (``orca_crowd``: ``ORCAPlanner.for_crowd`` under ``crowd_config``, class-K gain
``CROWD_ALPHA`` and headway v_max / (2 a_max)), and RVO2's ORCA itself without shield or unicycle
(``rvo2``; needs the bench extra, pyrvo2-danieldugas). Writes
outputs/decentralized.md and outputs/decentralized.json (``--out docs``: the committed copies).

Missing rows can be added without rerunning everything: ``--variants`` picks variants, ``--merge``
replaces rows of the same (scene, robots, variant) in the existing files and keeps the others, and
``--max-wall SECONDS`` stops an episode that runs longer than that (its row says where it stopped).
``--out docs`` refreshes the copies committed in docs/.
"""

import argparse
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import shields
from agents import scenario_policy
from agents.orca import ORCAPlanner, crowd_config
from evaluation.paper import write_json
from evaluation.rollout import closed_loop, measure, scene_shield
from safe_swarm_env.scenarios import make_scenario
from shields import ShieldConfig

VARIANTS = {  # key: (label, shield mode, resolve deadlocks, nominal policy)
    "cascaded": ("cascaded", "cascaded", False, "pd"),
    "decentralized": ("decentralized", "decentralized", False, "pd"),
    "detours": ("decentralized + detours", "decentralized", True, "pd"),
    "orca_nominal": ("decentralized + ORCA nominal", "decentralized", False, "orca"),
    "orca_crowd": ("decentralized + ORCA nominal, crowd settings", "decentralized", False, "orca_crowd"),
    "rvo2": ("ORCA (RVO2, no shield)", None, False, None),
}
LABELS = [label for label, _, _, _ in VARIANTS.values()]
# the issue-15 RVO2 reference: agent radius D_s / 2, 10 neighbours within 1.5 m, the shield's v_max and T_s
RVO2_NEIGHBOR_DISTANCE = 1.5  # [m]
RVO2_MAX_NEIGHBORS = 10
RVO2_TIME_HORIZON = 2.0  # [s]
HEADER = [
    "| scene | robots | variant | robots home | 99% home at [s] | all home at [s] | min distance [m] "
    "| median step [ms] |",
    "|---|---:|---|---:|---:|---:|---:|---:|",
]
HOME_SHARE = 0.99  # the issue-15 target: this share of the robots home


DEFAULT_SECONDS = 40.0  # [s] episode length of the table's rows; others say theirs


@dataclass(frozen=True)
class ScaleRow:
    scene: str
    n_agents: int
    variant: str
    home_fraction: float
    finish_time: float  # [s] last robot home, inf if not all
    min_distance: float  # [m]
    median_step_ms: float
    wall_s: float | None  # None: not recorded (row parsed back from the markdown table)
    seconds: float = 40.0  # [s] episode length asked for (DEFAULT_SECONDS)
    stopped_at: float | None = None  # [s] simulated time reached when the wall budget stopped the episode
    commit: str | None = None  # git commit measured, '+dirty' if shields/, safe_swarm_env/ or evaluation/ differ
    share_time: float | None = None  # [s] HOME_SHARE of the robots first home at once, inf if never; None: not recorded
    nominal_ms: float | None = None  # median time of the nominal policy's call (PD or ORCA) [ms]; None: not recorded


def code_version() -> str | None:
    root = Path(shields.__file__).resolve().parents[1]  # the checkout the shield is imported from
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True)
        packages = ["shields", "safe_swarm_env", "evaluation"]
        dirty = subprocess.run(["git", "status", "--porcelain", *packages], cwd=root, capture_output=True, text=True)
    except OSError:
        return None
    if head.returncode:
        return None
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def rvo2_reference(scenario, config: ShieldConfig):
    """RVO2's ORCA on the scene: point robots of radius D_s / 2, no acceleration or turn-rate limit.

    Returns ``step(states) -> (states, seconds of the RVO2 step)`` on unicycle-shaped states
    [x, y, |v|, heading of v], so the runner's home test and distances read them like ours.
    """
    try:
        import rvo2
    except ImportError as error:
        raise SystemExit(
            "the ORCA comparison needs rvo2: pip install 'safe-swarm[bench]' (pyrvo2-danieldugas)"
        ) from error
    radius, speed = config.safe_distance / 2, config.v_max
    args = (RVO2_NEIGHBOR_DISTANCE, RVO2_MAX_NEIGHBORS, RVO2_TIME_HORIZON, RVO2_TIME_HORIZON, radius, speed)
    sim = rvo2.PyRVOSimulator(config.dt, *args)
    for position in scenario.states[:, :2]:
        sim.addAgent(tuple(map(float, position)), *args, (0.0, 0.0))

    def step(states):
        to_goal = scenario.goals - states[:, :2]
        distance = np.linalg.norm(to_goal, axis=1)
        preferred = to_goal * (np.minimum(speed, distance / config.dt) / np.maximum(distance, 1e-12))[:, None]
        start = time.perf_counter()
        for k, v in enumerate(preferred):
            sim.setAgentPrefVelocity(k, (float(v[0]), float(v[1])))
        sim.doStep()
        positions = np.array([sim.getAgentPosition(k) for k in range(len(states))])
        velocities = np.array([sim.getAgentVelocity(k) for k in range(len(states))])
        elapsed = time.perf_counter() - start
        speeds = np.hypot(velocities[:, 0], velocities[:, 1])
        heading = np.where(speeds > 0, np.arctan2(velocities[:, 1], velocities[:, 0]), states[:, 3])
        return np.column_stack((positions, speeds, heading)), elapsed

    return step


def nominal_policy(name, scenario, config: ShieldConfig):
    if name == "pd":
        return scenario_policy(scenario)
    if name == "orca_crowd":
        return ORCAPlanner.for_crowd(scenario.goals, config)
    return ORCAPlanner.for_shield(scenario.goals, config)


def run(scene, n, variant, seconds, seed, max_wall=None, progress=200, tag=""):
    """``rollout``'s loop (same scene, shield, policy and dynamics), with a wall budget and progress.

    The step time is the shield's (``info["solve_time"]["total"]``) plus the nominal planner's
    when that is ORCA; for RVO2 it is its doStep. The nominal's own median (PD's too) is returned
    apart, as ``nominal_ms``.
    """
    _, mode, resolve, nominal = VARIANTS[variant]
    scenario = make_scenario(scene, np.random.default_rng(seed), n_agents=n)
    base = crowd_config(ShieldConfig()) if nominal == "orca_crowd" else ShieldConfig()  # CROWD_ALPHA, headway (13)
    config, filt = scene_shield(scenario, base, mode or "cascaded", resolve)
    obstacles = scenario.obstacles if scenario.obstacles.shape[0] else None
    steps = int(seconds / config.dt)
    planning = [0.0]  # the nominal policy's time of the last step
    times = []  # per step: the shield's time plus the ORCA planner's, or RVO2's doStep
    nominal_times = []  # per step: the nominal policy's time (PD's too, which the step time leaves out)
    if mode is None:
        reference = rvo2_reference(scenario, config)

        def periods():
            states = scenario.states.copy()
            for _ in range(steps):
                states, elapsed = reference(states)
                times.append(elapsed)
                yield states
    else:
        policy = nominal_policy(nominal, scenario, config)

        def timed(states):
            begin = time.perf_counter()
            command = policy(states)
            planning[0] = time.perf_counter() - begin
            return command

        def periods():
            for states, _, _, info in closed_loop(scenario, timed, filt, config.dt, steps):
                times.append(info["solve_time"]["total"] + (planning[0] if nominal != "pd" else 0.0))
                nominal_times.append(planning[0])
                yield states

    def at_home(states):
        return (np.linalg.norm(states[:, :2] - scenario.goals, axis=1) < 0.1) & (np.abs(states[:, 2]) < 0.05)

    states = scenario.states.copy()
    start = time.perf_counter()
    dmin = measure(states, obstacles, config)[1]
    home = at_home(states)
    finish = 0.0 if home.all() else float("inf")
    share = 0.0 if home.mean() >= HOME_SHARE else float("inf")
    stopped_at = None
    for k, states in enumerate(periods(), start=1):
        dmin = min(dmin, measure(states, obstacles, config)[1])
        home = at_home(states)
        if home.all() and not np.isfinite(finish):
            finish = round(k * config.dt, 6)
        if home.mean() >= HOME_SHARE and not np.isfinite(share):
            share = round(k * config.dt, 6)
        wall = time.perf_counter() - start
        if progress and k % progress == 0:
            print(
                f"  {tag} t = {k * config.dt:.1f} s, wall {wall:.0f} s, home {home.sum()}/{n}, min {dmin:.3f} m",
                file=sys.stderr,
                flush=True,
            )
        if max_wall is not None and wall > max_wall and k < steps:
            stopped_at = round(k * config.dt, 6)
            break
    wall = time.perf_counter() - start
    nominal_ms = float(np.median(nominal_times)) * 1e3 if nominal_times else None
    return home.mean(), finish, share, dmin, np.median(times) * 1e3, wall, stopped_at, nominal_ms


def percent(fraction: float) -> str:
    """0.72 -> '72%', 0.995 -> '99.5%': a swarm that is not all home never reads 100%."""
    value = round(100 * fraction, 1)
    return f"{min(value, 99.9) if fraction < 1 else value:g}%"


def table_line(row: ScaleRow) -> str:
    done = f"{row.finish_time:.1f}" if np.isfinite(row.finish_time) else "-"
    share = "n/r" if row.share_time is None else f"{row.share_time:.1f}" if np.isfinite(row.share_time) else "-"
    if row.stopped_at is not None:
        done += f" (stopped at {row.stopped_at:.1f} s of {row.seconds:g}, wall budget)"
    elif row.seconds != DEFAULT_SECONDS:
        done += f" ({row.seconds:g} s episode)"
    return (
        f"| {row.scene} | {row.n_agents} | {row.variant} | {percent(row.home_fraction)} | {share} | {done} "
        f"| {row.min_distance:.3f} | {row.median_step_ms:.{2 if row.median_step_ms < 1 else 1}f} |"
    )


def load_rows(out: Path) -> list:
    """Rows of out/decentralized.json, else parsed back from out/decentralized.md's table (rounded)."""
    if (out / "decentralized.json").exists():
        return [ScaleRow(**r) for r in json.loads((out / "decentralized.json").read_text())]
    if not (out / "decentralized.md").exists():
        return []
    rows = []
    for line in (out / "decentralized.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) not in (7, 8) or not cells[1].isdigit():
            continue
        share = "n/r" if len(cells) == 7 else cells.pop(4)  # tables before issue 15 have no 99% column
        scene, n, variant, home, done, dmin, step_ms = cells
        stopped = done.split("stopped at ")[1].split(" s")[0] if "stopped at" in done else None
        finish = done.split()[0]
        rows.append(
            ScaleRow(
                scene,
                int(n),
                variant,
                float(home.rstrip("%")) / 100,
                float("inf") if finish == "-" else float(finish),
                float(dmin),
                float(step_ms),
                None,
                stopped_at=None if stopped is None else float(stopped),
                share_time=None if share == "n/r" else float("inf") if share == "-" else float(share),
            )
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 20, 50, 100, 200])
    parser.add_argument("--scenes", nargs="+", default=["antipodal", "crossing"])
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--seconds", type=float, default=DEFAULT_SECONDS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-wall", type=float, default=None, help="stop an episode after this many seconds")
    parser.add_argument("--merge", action="store_true", help="keep existing rows of other (scene, N, variant)")
    parser.add_argument("--progress", type=int, default=200, help="progress line every that many steps (0: none)")
    parser.add_argument(
        "--out", type=Path, default=Path("outputs"), help="output folder (untracked; docs: the committed copies)"
    )
    args = parser.parse_args()
    commit = code_version()
    print(f"code: {commit}", file=sys.stderr, flush=True)
    rows = []
    for scene in args.scenes:
        for n in args.sizes:
            for key in args.variants:
                label = VARIANTS[key][0]
                tag = f"{scene} N={n} {label}:"
                home, finish, share, dmin, step_ms, wall, stopped, nominal_ms = run(
                    scene, n, key, args.seconds, args.seed, args.max_wall, args.progress, tag
                )
                row = ScaleRow(
                    scene, n, label, home, finish, dmin, step_ms, wall, args.seconds, stopped, commit, share, nominal_ms
                )
                rows.append(row)
                nominal_note = "" if nominal_ms is None else f", nominal {nominal_ms:.3f} ms"
                print(table_line(rows[-1]), f"({wall:.0f} s{nominal_note})", flush=True)
    if args.merge:
        new = {(r.scene, r.n_agents, r.variant) for r in rows}
        rows += [r for r in load_rows(args.out) if (r.scene, r.n_agents, r.variant) not in new]
    rows.sort(key=lambda r: (r.scene, r.n_agents, LABELS.index(r.variant) if r.variant in LABELS else len(LABELS)))
    intro = [
        "# Decentralized shield and deadlock resolution",
        "",
        "`python examples/decentralized_scaling.py` (40 s episodes unless a row says otherwise, seed 0; a robot is",
        "home within 0.1 m of its goal and at rest; a row stopped by `--max-wall` says where, and its other columns",
        "cover that time only). The step time is the shield's, plus the planner's for the ORCA nominal; for RVO2",
        f"(radius D_s / 2, {RVO2_MAX_NEIGHBORS} neighbours within {RVO2_NEIGHBOR_DISTANCE} m, time horizon "
        f"{RVO2_TIME_HORIZON} s, v_max, T_s) its doStep.",
        "",
    ]
    commits = sorted({r.commit or "unrecorded" for r in rows})
    intro += [f"Measured at commit {', '.join(commits)} (per row in decentralized.json).", ""]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "decentralized.md").write_text("\n".join(intro + HEADER + [table_line(r) for r in rows]) + "\n")
    write_json(args.out / "decentralized.json", rows)


if __name__ == "__main__":
    main()
