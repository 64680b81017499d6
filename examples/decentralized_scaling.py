"""Decentralized shield and deadlock resolution at scale (issue 7): antipodal swaps and dense crossings.

For N robots, three variants: centralized cascaded, decentralized, decentralized + right-hand
detours. Writes docs/decentralized.md and docs/decentralized.json.
"""

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from safe_swarm_env.paper import write_json
from safe_swarm_env.rollout import rollout, scenario_policy
from safe_swarm_env.scenarios import make_scenario
from shields import ShieldConfig

VARIANTS = (
    ("cascaded", "cascaded", False),
    ("decentralized", "decentralized", False),
    ("decentralized + detours", "decentralized", True),
)


@dataclass(frozen=True)
class ScaleRow:
    scene: str
    n_agents: int
    variant: str
    home_fraction: float
    finish_time: float  # [s] last robot home, inf if not all
    min_distance: float  # [m]
    median_step_ms: float
    wall_s: float


def run(scene: str, n: int, shield: str, resolve: bool, seconds: float, seed: int):
    scenario = make_scenario(scene, np.random.default_rng(seed), n_agents=n)
    start = time.perf_counter()
    traj = rollout(
        scenario, scenario_policy(scenario), ShieldConfig(), shield, int(seconds / 0.02), resolve_deadlocks=resolve
    )
    wall = time.perf_counter() - start
    err = np.linalg.norm(traj.states[:, :, :2] - scenario.goals, axis=2)
    home = (err < 0.1) & (np.abs(traj.states[:, :, 2]) < 0.05)
    all_home = home.all(axis=1)
    finish = float(np.argmax(all_home) * traj.dt) if all_home.any() else float("inf")
    return home[-1].mean(), finish, traj.min_distance.min(), np.median(traj.solve_time) * 1e3, wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 20, 50, 100, 200])
    parser.add_argument("--scenes", nargs="+", default=["antipodal", "crossing"])
    parser.add_argument("--seconds", type=float, default=40.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("docs"))
    args = parser.parse_args()
    rows = []
    lines = [
        "| scene | robots | variant | robots home | all home at [s] | min distance [m] | median step [ms] |",
        "|---|---:|---|---:|---:|---:|---:|",
    ]
    for scene in args.scenes:
        for n in args.sizes:
            for label, shield, resolve in VARIANTS:
                home, finish, dmin, step_ms, wall = run(scene, n, shield, resolve, args.seconds, args.seed)
                rows.append(ScaleRow(scene, n, label, home, finish, dmin, step_ms, wall))
                done = f"{finish:.1f}" if np.isfinite(finish) else "-"
                lines.append(f"| {scene} | {n} | {label} | {home:.0%} | {done} | {dmin:.3f} | {step_ms:.1f} |")
                print(lines[-1], f"({wall:.0f} s)", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "decentralized.md").write_text("\n".join(lines) + "\n")
    write_json(args.out / "decentralized.json", rows)


if __name__ == "__main__":
    main()
