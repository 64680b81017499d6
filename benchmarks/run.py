"""One entry point: ``python -m benchmarks.run [--quick] [--only SUITE ...]`` writes every table.

Suites, each a Markdown file in benchmarks/results/: shield_speed (one filter call per layer),
solvers (every qpsolvers backend on QP1/QP2), profile (cProfile: N = 6, and N = 20 and 100 in the
control loop), robotarium (vs the Robotarium unicycle barrier certificate, N = 6, 20, 100), sampled
(the sampled-data rows against the paper's continuous-time rows, control loop, N = 6, 20, 100), scale
(N = 10 ... 1000 at 1 robot / m^2, and modes.md: decentralized against centralized cascaded at N = 100 and 1000),
command_scale (issue 14: the grid crossing under the unbounded PD, the command-magnitude sweep, slow single calls,
decentralized against ORCA),
env_throughput (vs MPE2 simple_spread), vmas (vector_env vs VMAS navigation, 256 x 6), vector_api
(gym.make_vec's vector entry point vs SyncVectorEnv and the SB3 vector_env, 16 and 256 x 6), allocator (the N = 1000
crossing in fresh processes, glibc's malloc as it comes against its trimming held off: ``benchmarks.allocator``). Then
summary.md: the issue's targets beside the measured ratios. Tables go to stdout, progress to stderr.
Reference tools are optional (``pip install robotarium-python-simulator mpe2`` and ``vmas``);
a missing one is skipped and said so in its table.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from . import (
    allocator,
    command_scale,
    env_throughput,
    profile_shield,
    robotarium,
    sampled_cost,
    scale,
    shield_speed,
    solvers,
    vector_api,
    vmas_compare,
)
from .common import SIZES, machine_summary, markdown_table, progress, sample_pool

RESULTS = Path(__file__).parent / "results"
POOL_SIZE = {6: 40, 20: 40, 100: 12}
QUICK_POOL_SIZE = {6: 10, 20: 10, 100: 3}
SUITES = (
    "shield_speed",
    "solvers",
    "profile",
    "robotarium",
    "sampled",
    "scale",
    "command_scale",
    "env_throughput",
    "vmas",
    "vector_api",
    "allocator",
)


def write(name: str, title: str, body: str, quick: bool) -> None:
    RESULTS.mkdir(exist_ok=True)
    text = "\n".join(
        [
            f"# {title}",
            "",
            machine_summary(),
            "",
            "Run: `python -m benchmarks.run"
            + (" --quick`" if quick else "`")
            + f", {time.strftime('%Y-%m-%d %H:%M')}.",
            "",
            body,
            "",
        ]
    )
    path = RESULTS / name
    path.write_text(text)
    print(text)
    progress(f"wrote {path}")


def summary(found: dict) -> str:
    """The issue's targets beside this run's ratios (only the suites that ran)."""
    rows = []
    for r in found.get("robotarium", []):
        target = robotarium.TARGETS[r.n]
        for label, theirs, ours in (
            ("control loop", r.loop_robotarium, r.loop),
            ("independent calls", r.robotarium, r.ours),
        ):
            if ours is None:
                continue
            up = theirs / ours["cascaded"]
            rows.append(
                [
                    f"shield call vs Robotarium, N = {r.n}, nominal `{r.nominal}`, {label}",
                    f">= {target:.0f}x",
                    f"{up:.1f}x ({theirs * 1e3:,.2f} ms vs {ours['cascaded'] * 1e3:,.3f} ms)",
                    "yes" if up >= target else "**no**",
                ]
            )
    by_n = {r.n: r for r in found.get("scale", [])}
    if 100 in by_n and 1000 in by_n:
        t100, t1000 = by_n[100].times["call"][0], by_n[1000].times["call"][0]
        growth = t1000 / t100
        rows.append(
            [
                "growth t(N = 1000) / t(N = 100)",
                f"<= {scale.GROWTH_TARGET:.0f}",
                f"{growth:.1f} ({t100 * 1e3:,.1f} ms -> {t1000 * 1e3:,.1f} ms)",
                "yes" if growth <= scale.GROWTH_TARGET else "**no**",
            ]
        )
    for r in found.get("modes", []):
        if r.n == 1000:
            ratio = r.median["decentralized"] / r.median["cascaded"]
            rows.append(
                [
                    "decentralized call vs centralized cascaded, N = 1000 (issue 7)",
                    "<= 1x",
                    f"{ratio:.2f}x ({r.median['decentralized'] * 1e3:,.1f} ms vs {r.median['cascaded'] * 1e3:,.1f} ms)",
                    "yes" if ratio <= 1.0 else "**no**",
                ]
            )
    env_rows = found.get("env_throughput", [])
    mpe = next((r["rate"] for r in env_rows if r["env"].startswith("MPE2")), None)
    ours = next((r for r in env_rows if r["env"].startswith("safe_swarm") and r["shield"] == "cascaded"), None)
    if mpe and ours:
        ratio = ours["rate"] / mpe
        rows.append(
            [
                "shielded env (cascaded, 6 robots) vs MPE2 simple_spread (6)",
                f">= {env_throughput.TARGET:.0f}x",
                f"{ratio:.2f}x ({ours['rate']:,.0f} vs {mpe:,.0f} steps/s)",
                "yes" if ratio >= env_throughput.TARGET else "**no**",
            ]
        )
    contenders = {c.name: c for c in found.get("vmas", [])}
    vmas = next((c for name, c in contenders.items() if name.startswith("VMAS")), None)
    mine = contenders.get("safe_swarm vector_env, cascaded")
    if vmas and mine:
        ratio = mine.rate / vmas.rate
        rows.append(
            [
                "vector_env cascaded 256 x 6 vs VMAS navigation 256 x 6",
                ">= 1x",
                f"{ratio:.2f}x ({mine.rate:,.0f} vs {vmas.rate:,.0f} swarm-steps/s)",
                "yes" if ratio >= 1.0 else "**no**",
            ]
        )
    if "command_scale" in found:
        rows += command_scale.summary_rows(found["command_scale"])
    if not rows:
        return "No comparison suite ran."
    return "\n".join(
        [
            markdown_table(["comparison", "target", "measured (medians, same run)", "met"], rows),
            "",
            f"os.cpu_count() = {os.cpu_count()}. Details in the other files of benchmarks/results/.",
        ]
    )


# the suites whose figures summary.md collects: it is rewritten only by a run that has them all
SUMMARY_SUITES = {"robotarium", "scale", "command_scale", "env_throughput", "vmas"}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer states and repeats (a smoke run, noisy numbers)")
    parser.add_argument("--only", nargs="+", choices=SUITES, default=list(SUITES), help="run only these suites")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    quick, only = args.quick, set(args.only)
    found: dict = {}
    progress(f"os.cpu_count() = {os.cpu_count()}; suites: {', '.join(s for s in SUITES if s in only)}")
    pools = {}
    if only & {"shield_speed", "solvers", "profile", "robotarium", "sampled"}:
        sizes = QUICK_POOL_SIZE if quick else POOL_SIZE
        pools = {n: sample_pool(n, sizes[n], quick) for n in SIZES}
    if "shield_speed" in only:
        speed = shield_speed.run(pools, quick)
        write("shield_speed.md", "Shield speed: one filter call", shield_speed.table(speed, pools), quick)
    if "solvers" in only:
        backends = solvers.run(pools, quick)
        write("solvers.md", "QP backends on the shield's QP1 and QP2", solvers.table(backends), quick)
    if "profile" in only:
        write("profile.md", "Profile: cascaded filter calls", profile_shield.run(pools, quick), quick)
    if "robotarium" in only:
        saturated = {n: sample_pool(n, sizes[n], quick, nominal="pd_saturated") for n in SIZES}
        found["robotarium"] = robotarium.run([pools, saturated], quick)
        title = "Shield call vs the Robotarium unicycle barrier certificate"
        write("robotarium.md", title, robotarium.table(found["robotarium"]), quick)
    if "sampled" in only:
        cost = sampled_cost.run(pools, rounds=1 if quick else 3)
        write("sampled_cost.md", "What the sampled-data rows cost per call", sampled_cost.table(cost), quick)
    if "scale" in only:
        found["modes"] = scale.compare_modes(quick)
        write(
            "modes.md", "Decentralized against centralized cascaded, one call", scale.modes_table(found["modes"]), quick
        )
        found["scale"] = scale.run(quick)
        title = "Scale: N = 10 ... 1000 robots at 1 robot / m^2, per layer"
        write("scale.md", title, scale.table(found["scale"]), quick)
    if "command_scale" in only:
        title = "Issue 14: cost against the command's size and the crowd; decentralized against ORCA"
        found["command_scale"] = command_scale.run(quick)
        write("command_scale.md", title, command_scale.tables(**found["command_scale"]), quick)
    if "env_throughput" in only:
        progress("env_throughput: shielded billiard vs MPE2 simple_spread")
        found["env_throughput"] = env_throughput.run(*((300, 2) if quick else (2000, 5)))
        title = "Env throughput: shielded billiard vs MPE2 simple_spread"
        write("env_throughput.md", title, env_throughput.table(found["env_throughput"]), quick)
    if "vmas" in only:
        found["vmas"] = vmas_compare.run(quick)
        title = "Batched swarms: vector_env vs VMAS navigation, 256 x 6"
        write("vmas.md", title, vmas_compare.table(found["vmas"]), quick)
    if "vector_api" in only:
        title = "Gymnasium's vector API: vector entry point vs SyncVectorEnv and the SB3 vector_env"
        write("vector_api.md", title, vector_api.table(vector_api.run(quick)), quick)
    if "allocator" in only:
        title = "Fresh-process control loops: glibc's malloc as it comes against its trimming held off"
        write("allocator.md", title, allocator.table(allocator.run(quick)), quick)
    if found and SUMMARY_SUITES <= only:
        write("summary.md", "Targets of issues 5, 7 and 14 and this run's figures", summary(found), quick)
    elif found:  # a partial run would overwrite the other suites' rows: print its rows, keep the file
        progress(f"summary.md kept (it needs every suite of {', '.join(sorted(SUMMARY_SUITES))}); this run's rows:")
        print(summary(found))
    progress(f"done in {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
