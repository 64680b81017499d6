"""Env steps per second: the shielded billiard env (6 robots) beside PettingZoo MPE2 simple_spread (6 agents).

``python -m benchmarks.env_throughput [--steps 2000] [--repeats 5]`` prints a Markdown table of
median steps/s over the repeats and writes it to benchmarks/results/env_throughput.md. Both envs
take uniform random actions drawn beforehand from one seeded generator (so sampling is not timed)
and run through their parallel APIs; an episode that ends is reset outside the timer. MPE2 runs
with continuous actions and no shield; it is optional (``pip install mpe2``).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results"


def _time_env(make, steps: int, repeats: int, seed: int = 0) -> float:
    """Median steps/s over ``repeats`` runs of ``steps`` steps."""
    env = make()
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    agents = env.possible_agents
    spaces = [env.action_space(a) for a in agents]
    pool = [
        {a: rng.uniform(s.low, s.high).astype(s.dtype) for a, s in zip(agents, spaces, strict=True)} for _ in range(256)
    ]
    rates = []
    for r in range(repeats):
        env.reset(seed=seed + r)
        elapsed = 0.0
        for k in range(steps):
            start = time.perf_counter()
            env.step(pool[k % len(pool)])
            elapsed += time.perf_counter() - start
            if not env.agents:
                env.reset(seed=seed + r + 1000 + k)
        rates.append(steps / elapsed)
    env.close()
    return statistics.median(rates)


def _shield_time(make, steps: int, repeats: int, seed: int = 0) -> float:
    """Median seconds per step spent inside the env's command filter (the shield call)."""
    env = make()
    inner = env.command_filter
    spent = [0.0]

    def timed(states, commands, obstacles):
        start = time.perf_counter()
        out = inner(states, commands, obstacles)
        spent[0] += time.perf_counter() - start
        return out

    env.command_filter = timed
    rng = np.random.default_rng(seed)
    runs = []
    for r in range(repeats):
        env.reset(seed=seed + r)
        spent[0] = 0.0
        for _ in range(steps):
            env.step({a: rng.uniform(env.action_space(a).low, env.action_space(a).high) for a in env.agents})
            if not env.agents:
                env.reset()
        runs.append(spent[0] / steps)
    return statistics.median(runs)


def run(steps: int = 2000, repeats: int = 5) -> list[dict]:
    import safe_swarm_env

    rows = []
    for shield in ("cascaded", "fl_qp2", "none"):

        def make(shield=shield):
            return safe_swarm_env.parallel_env(scenario="billiard", shield=shield)

        rate = _time_env(make, steps, repeats)
        shield_s = _shield_time(make, steps, repeats) if shield != "none" else 0.0
        rows.append({"env": "safe_swarm billiard", "agents": 6, "shield": shield, "rate": rate, "shield_s": shield_s})
    try:
        from mpe2 import simple_spread_v3
    except ImportError:
        simple_spread_v3 = None
    if simple_spread_v3 is not None:

        def make_mpe():
            return simple_spread_v3.parallel_env(N=6, continuous_actions=True, max_cycles=10**9)

        rate = _time_env(make_mpe, steps, repeats)
        rows.append({"env": "MPE2 simple_spread_v3", "agents": 6, "shield": "-", "rate": rate, "shield_s": None})
    return rows


def table(rows: list[dict]) -> str:
    mpe = next((r["rate"] for r in rows if r["env"].startswith("MPE2")), None)
    lines = [
        "| env | agents | shield | steps/s (median) | us/step | of which shield call [us] | vs MPE2 |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        shield = "-" if r["shield_s"] is None else f"{1e6 * r['shield_s']:.0f}"
        ratio = f"{r['rate'] / mpe:.2f}x" if mpe else "n/a"
        rate = f"{r['rate']:.0f} | {1e6 / r['rate']:.0f}"
        lines.append(f"| {r['env']} | {r['agents']} | {r['shield']} | {rate} | {shield} | {ratio} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=2000, help="steps per repeat")
    parser.add_argument("--repeats", type=int, default=5, help="repeats; the table shows medians")
    args = parser.parse_args(argv)
    rows = run(args.steps, args.repeats)
    import platform

    text = "\n".join(
        [
            "# Env throughput: shielded billiard vs MPE2 simple_spread",
            "",
            f"{platform.processor() or platform.machine()}, Python {platform.python_version()}, "
            f"{args.steps} random-action steps x {args.repeats} repeats, medians.",
            "",
            table(rows),
            "",
        ]
    )
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "env_throughput.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
