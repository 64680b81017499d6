"""Adversarial campaign between samples (issue 12): >= 10^6 robot-steps across the config grid.

Each episode draws a valid config from the grid (dt, alpha, p, headway from condition (13) up,
omega_max, v_max / a_max over a decade, mode, obstacles, a declared disturbance), a command kind
(bang-bang, random, sideways, nearest) of 1-100 a_max and a safe start, and integrates the closed
loop with the independent RK4 checker of ``evaluation.intersample`` (10 sub-steps per sample).
Writes outputs/intersample_campaign.md and .json (--out docs: the committed copies).

    python examples/intersample_campaign.py --out docs      # the full campaign (about 7 min)
    python examples/intersample_campaign.py --episodes 20   # a smoke run
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from evaluation.intersample import COMMANDS, run_episode, safe_start
from shields import ShieldConfig

GRID = {
    "dt": (0.005, 0.02, 0.05, 0.1),
    "alpha": (0.1, 1.0, 10.0),
    "alpha_exponent": (1, 3),
    "headway_factor": (1.0, 2.0),  # x the condition-(13) minimum v_max / (2 a_max)
    "omega_max": (0.5, 2 * np.pi),
    "limits": ((1.0, 1.0), (0.3, 3.0), (3.0, 0.3), (1.0, 3.0)),  # (v_max, a_max)
    "mode": ("cascaded", "fl_qp2", "decentralized"),
    "disturbance": (0.0, 0.0, 0.05),  # declared and applied (adversarially signed)
    "obstacles": (0, 0, 2),
    "gain": (1.0, 10.0, 100.0),
}


def draw(rng: np.random.Generator) -> tuple[ShieldConfig, dict]:
    """One grid point: a valid config and the episode's other settings."""
    pick = {key: values[rng.integers(len(values))] for key, values in GRID.items()}
    v_max, a_max = pick["limits"]
    kwargs = dict(
        dt=pick["dt"],
        alpha=pick["alpha"],
        alpha_exponent=pick["alpha_exponent"],
        headway=pick["headway_factor"] * v_max / (2 * a_max),
        omega_max=pick["omega_max"],
        v_max=v_max,
        a_max=a_max,
        disturbance_bound=pick["disturbance"],
        mode=pick["mode"],
    )
    radius = ShieldConfig(**{**kwargs, "mode": "cascaded"}).min_communication_radius
    config = ShieldConfig(**kwargs, communication_radius=max(5.0, radius))
    pick["command"] = COMMANDS[rng.integers(len(COMMANDS))]
    return config, pick


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=1400)
    parser.add_argument("--robots", type=int, default=8)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--seed", type=int, default=12)
    parser.add_argument(
        "--out", type=Path, default=Path("outputs"), help="output folder (untracked; docs: the committed copies)"
    )
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    rows, t0 = [], time.perf_counter()
    for e in range(args.episodes):
        config, pick = draw(rng)
        m = pick["obstacles"]
        side = 0.5 * args.robots**0.5 * (1 + config.safe_distance)
        obstacles = np.column_stack((rng.uniform(-side / 2, side / 2, (m, 2)), rng.uniform(0, 0.2, m))) if m else None
        states = safe_start(rng, args.robots, config, side=side + 0.3 * m, obstacles=obstacles)
        ep = run_episode(
            config,
            pick["command"],
            pick["gain"],
            states,
            args.steps,
            rng,
            obstacles=obstacles,
            disturbance=pick["disturbance"],
        )
        row = {k: (list(v) if isinstance(v, tuple) else v) for k, v in pick.items()} | asdict(ep)
        rows.append(row)
        if (e + 1) % 50 == 0 or e + 1 == args.episodes:
            robot_steps = sum(r["robot_steps"] for r in rows)
            eta = (time.perf_counter() - t0) / (e + 1) * (args.episodes - e - 1)
            worst = min(r["min_gap_when_guaranteed"] for r in rows)
            print(
                f"  {e + 1}/{args.episodes} episodes, {robot_steps:,} robot-steps, worst guaranteed gap "
                f"{worst:+.2e} m, ETA {eta / 60:.1f} min",
                flush=True,
            )
    summary = summarize(rows, time.perf_counter() - t0, args)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "intersample_campaign.md").write_text(summary)
    (args.out / "intersample_campaign.json").write_text(json.dumps(rows, indent=1, default=float))
    print(summary)


def summarize(rows: list[dict], seconds: float, args) -> str:
    def worst(key, subset):
        return min((r[key] for r in subset), default=float("inf"))

    steps = sum(r["steps"] for r in rows)
    exact = sum(r["exact_steps"] for r in rows)
    statuses: dict[str, int] = {}
    for r in rows:
        for k, v in r["statuses"].items():
            statuses[k] = statuses.get(k, 0) + v
    lines = [
        "# Adversarial campaign between samples",
        "",
        f"`python examples/intersample_campaign.py --episodes {args.episodes} --robots {args.robots} "
        f"--steps {args.steps} --seed {args.seed}`: {len(rows)} episodes, "
        f"{sum(r['robot_steps'] for r in rows):,} robot-steps, {seconds / 60:.1f} min. Distances from an "
        "independent RK4 integration, 10 sub-steps per sample. A period *starts guaranteed* when QP2 solved "
        "exactly and every row started inside the safe set (docs/sampled_data.md).",
        "",
        f"- periods that started guaranteed: {exact:,} of {steps:,} ({exact / max(steps, 1):.2%})",
        f"- closest pair or obstacle over those periods: {worst('min_gap_when_guaranteed', rows):+.3e} m from D_s",
        f"- lowest h - tau w_p over those periods: {worst('min_barrier_when_guaranteed', rows):+.3e}",
        f"- closest pair over every period (relaxed steps included): {worst('min_pair_gap', rows):+.4f} m",
        f"- closest obstacle over every period: {worst('min_clearance', rows):+.4f} m",
        f"- QP2 statuses: {statuses}",
        "",
        "| axis | value | episodes | guaranteed periods | closest (guaranteed) [m] | closest (all) [m] |",
        "|---|---|---:|---:|---:|---:|",
    ]
    table: list[str] = []
    for axis in GRID:
        for value in GRID[axis]:
            subset = [r for r in rows if r[axis] == (list(value) if isinstance(value, tuple) else value)]
            value = f"{value:.4g}" if isinstance(value, float) else value
            if not subset:
                continue
            share = sum(r["exact_steps"] for r in subset) / max(sum(r["steps"] for r in subset), 1)
            all_gap = min(worst("min_pair_gap", subset), worst("min_clearance", subset))
            table.append(
                f"| {axis} | {value} | {len(subset)} | {share:.1%} | {worst('min_gap_when_guaranteed', subset):+.2e} "
                f"| {all_gap:+.4f} |"
            )
    return "\n".join(lines + list(dict.fromkeys(table))) + "\n"  # a repeated grid value (0.0, 0.0) is one row


if __name__ == "__main__":
    main()
