"""Stress campaign of the cascaded shield: seeded random swarms under adversarial commands, unsafe starts.

    python examples/stress_campaign.py [--episodes 1000] [--quick] [--soak STEPS]

Writes outputs/safety_campaign.md and outputs/safety_campaign.json (with --quick: *_quick.*, so a smoke
run never overwrites the real tables). Episodes are seeded from one SeedSequence (--root); episode
k is the same scene whatever --episodes is.
``--out docs`` refreshes the copies committed in docs/.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from dataclasses import asdict
from pathlib import Path

from evaluation.campaigns import (
    NEAR_BOUNDARY,
    as_dicts,
    dt_scaling,
    soak,
    stress_campaign,
    stress_groups,
    unsafe_start,
)
from shields import BARRIER_TOLERANCE, DISTANCE_TOLERANCE, ShieldConfig


def _progress(total: int, label: str):
    """A callback per finished item: tqdm when installed, else a line every 10%."""
    try:
        from tqdm import tqdm
    except ImportError:
        tqdm = None
    if tqdm is not None:
        bar = tqdm(total=total, desc=label, unit="ep")
        return lambda *_: bar.update(1), bar.close
    done = [0]

    def tick(*_):
        done[0] += 1
        if done[0] % max(1, total // 10) == 0 or done[0] == total:
            print(f"{label}: {done[0]}/{total}", flush=True)

    return tick, lambda: None


def _f(x: float, digits: int = 4) -> str:
    if isinstance(x, float) and math.isinf(x):
        return "-" if x > 0 else "-inf"
    return f"{x:+.{digits}f}" if isinstance(x, float) else str(x)


def stress_table(groups) -> str:
    lines = [
        "| group | episodes | robot-steps | min dist - D_s [m] | min clearance [m] | min h (samples) [m] "
        "| min h (between samples) [m] | collisions | fallback steps | QP2 relaxed | QP2 braked "
        "| limit violations | NaN | exceptions | sup abs(h_ddot) near [m/s^2] | bound -M T_s/(2 alpha) [m] |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for g in groups:
        lines.append(
            f"| {g.group} | {g.episodes} | {g.robot_steps:,} | {_f(g.min_distance_margin)} | {_f(g.min_clearance)} "
            f"| {_f(g.min_barrier)} | {_f(g.intersample_min_barrier)} | {g.collisions} | {g.fallback_steps} "
            f"| {g.qp2_relaxed} | {g.qp2_failed} | {g.limit_violations} | {g.nonfinite} | {g.exceptions} "
            f"| {g.sup_hddot_near:.1f} | {_f(g.slack_bound, 3)} |"
        )
    return "\n".join(lines)


def unsafe_table(rows) -> str:
    groups: dict[tuple[str, str], list] = {}
    for r in rows:
        groups.setdefault((r.case, r.barrier), []).append(r)
    lines = [
        "| start | barrier | episodes | N | worst initial h [m] | worst initial distance [m] "
        "| recovered | median / worst recovery [s] | worst ln(h0/tol)/alpha [s] | QP2 relaxed | QP2 braked | NaN |",
        "|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for (case, barrier), rs in groups.items():
        times = sorted(r.recovery_time for r in rs)
        finite = [t for t in times if math.isfinite(t)]
        median = times[len(times) // 2]
        n = sorted({r.n_agents for r in rs})
        lines.append(
            f"| {case} | {barrier} | {len(rs)} | {n[0]}-{n[-1]} | {min(r.initial_min_barrier for r in rs):+.3f} "
            f"| {min(r.initial_min_distance for r in rs):.3f} | {len(finite)}/{len(rs)} "
            f"| {median:.2f} / {max(times):.2f} | {max(r.exponential_reference for r in rs):.2f} "
            f"| {sum(r.qp2_relaxed for r in rs)} | {sum(r.qp2_failed for r in rs)} | {sum(not r.finite for r in rs)} |"
        )
    return "\n".join(lines)


def scaling_table(rows) -> str:
    lines = ["| episode | T_s [s] | min h [m] | min dist - D_s [m] | fallback steps |", "|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(
            f"| {r.index} | {r.dt} | {r.min_barrier:+.5f} | {r.min_distance_margin:+.5f} | {r.fallback_steps} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--quick", action="store_true", help="60 short episodes and a small unsafe-start set")
    parser.add_argument("--seconds", type=float, default=12.0, help="simulated time per episode [s]")
    parser.add_argument("--root", type=int, default=2024, help="root seed of the SeedSequence")
    parser.add_argument("--soak", type=int, default=0, help="also run a cascaded-env soak of this many steps")
    parser.add_argument(
        "--out", type=Path, default=Path("outputs"), help="output folder (untracked; docs: the committed copies)"
    )
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.seconds <= 0:
        parser.error("--episodes must be >= 1 and --seconds > 0")
    episodes, seconds = (60, 6.0) if args.quick else (args.episodes, args.seconds)
    unsafe_seeds = 4 if args.quick else 30
    suffix = "_quick" if args.quick else ""
    t0 = time.perf_counter()

    tick, close = _progress(episodes, "stress")
    rows = stress_campaign(episodes, root=args.root, seconds=seconds, progress=tick)
    close()
    groups = stress_groups(rows)
    worst = sorted((r for r in rows if not r.exception), key=lambda r: r.min_barrier)[:3]
    scaling = dt_scaling([r.index for r in worst], root=args.root, seconds=seconds)

    cases = [("fig2", "headway", 10), ("fig2", "braking", 10)] + [
        (c, b, unsafe_seeds) for c in ("overlap", "overlap_pushed", "coincident") for b in ("headway", "braking")
    ]
    tick, close = _progress(sum(n for *_, n in cases), "unsafe starts")
    unsafe = []
    for case, barrier, n in cases:
        for seed in range(n if not args.quick else min(n, unsafe_seeds)):
            unsafe.append(unsafe_start(case, seed, barrier))
            tick()
    close()
    soak_result = soak(args.soak, scenario="random", n_agents=6) if args.soak else None
    elapsed = time.perf_counter() - t0

    cfg = ShieldConfig()
    total = groups[-1]
    md = [
        "# Safety campaign: cascaded CBF shield (QP1 -> FL -> QP2), headway ZCBF (14)",
        "",
        f"`python examples/stress_campaign.py --episodes {episodes}{' --quick' if args.quick else ''}` "
        f"(root seed {args.root}), {elapsed / 60:.1f} min on {platform.machine()} "
        f"(a shared 2-core machine), {time.strftime('%Y-%m-%d')}.",
        "",
        f"Paper parameters: D_s = {cfg.safe_distance} m, tau = {cfg.headway} s, v_max = {cfg.v_max} m/s, "
        f"a_max = {cfg.a_max} m/s^2, omega_max = 2 pi rad/s, T_s = {cfg.dt} s, alpha(h) = {cfg.alpha} h, daqp.",
        "",
        "## Stress episodes",
        "",
        f"{episodes} episodes of {seconds:g} s: N ~ U{{2..30}} robots, 0-6 obstacles (r 0.1-0.4 m), starts drawn "
        "with random speeds in [-v_max, v_max] and headings (half of them aimed at the crowd's centre) and kept "
        "only inside the safe set (every h > 0, every pair >= D_s, every robot clear of every obstacle), about "
        "1.1 m^2 per robot. Nominal commands of norm 2-5 a_max: *centroid* (all at the centre), *pairs* (at a "
        "random partner), *nearest* (at the nearest robot), *obstacles* (at the nearest obstacle), *swap* "
        "(saturated PD through the centre to the mirrored start), *random* (random directions held 0.5-2 s).",
        "",
        f"Tolerances: a collision is a pair closer than D_s - {DISTANCE_TOLERANCE} m or a robot deeper than "
        f"{DISTANCE_TOLERANCE} m in an obstacle's D_s/2 margin; the barrier tolerance is {BARRIER_TOLERANCE} m; "
        "limits: abs(a) <= a_max, abs(omega) <= omega_max, abs(v) <= v_max, each to 1e-9.",
        "",
        stress_table(groups),
        "",
        "*min h (between samples)*: the barrier on 10 exact sub-steps of every held sample whose h was below "
        f"{NEAR_BOUNDARY} m (where it matters). *sup abs(h_ddot) near*: 2 max abs(e_k) / T_s^2 over rows with "
        f"h < {NEAR_BOUNDARY} m, with e_k = h_(k+1) - h_k - T_s h_dot(t_k+) measured on the trajectory (h_dot "
        "from the applied input). *bound*: -M T_s / (2 alpha) with M from the worst negative e_k near the "
        "boundary, per episode, worst over the group.",
        "",
        f"Worst figures over all {total.episodes} episodes: closest pair D_s {total.min_distance_margin:+.4f} m, "
        f"obstacle clearance {total.min_clearance:+.4f} m, barrier {total.min_barrier:+.4f} m "
        f"({total.intersample_min_barrier:+.4f} m between samples); {total.collisions} collisions, "
        f"{total.limit_violations} limit violations, {total.nonfinite} NaN, {total.exceptions} exceptions, "
        f"{total.fallback_steps} fallback steps.",
        "",
        "## Discrete-time slack: it scales with T_s",
        "",
        "The three episodes with the lowest barrier, re-run with the same scene and command at other sample "
        "periods (the sampled loop keeps h >= -M T_s / (2 alpha); a modelling error would not shrink with T_s):",
        "",
        scaling_table(scaling),
        "",
        "## Starting unsafe",
        "",
        "*fig2*: the paper's Fig. 2 (two robots 0.2 m apart, D_s = 0.6 m, PD pulling them through each other). "
        "*overlap*: 2-12 robots at rest packed in a square of side ~D_s sqrt(N)/2, zero command. "
        "*overlap_pushed*: the same, everyone commanded at the centre at 2 a_max. *coincident*: as overlap, "
        "with two robots on one centre and one robot's centre inside an obstacle. 10 s each. Recovery: the "
        "first time after which every sample keeps h >= -0.02 m, every pair >= D_s - 0.01 m and every "
        "obstacle margin >= -0.01 m; inf if the episode ends outside. The reference ln(h0/0.02)/alpha is the "
        "time the ZCBF's exponential rate h_dot >= -alpha h needs when QP2 is feasible.",
        "",
        unsafe_table(unsafe),
        "",
    ]
    if soak_result is not None:
        md += [
            "## Soak",
            "",
            f"{soak_result.steps:,} steps of the cascaded env (random scene, 6 robots, random actions), "
            f"{soak_result.episodes} episodes, {soak_result.seconds:.0f} s, tracemalloc on throughout: traced "
            f"memory growth {soak_result.traced_growth_bytes:,} B (slope "
            f"{soak_result.traced_slope_bytes_per_kstep:.1f} B per 1000 steps), resident memory growth "
            f"{soak_result.rss_growth_bytes:,} B.",
            "",
        ]
    out_md = args.out / f"safety_campaign{suffix}.md"
    out_json = args.out / f"safety_campaign{suffix}.json"
    args.out.mkdir(parents=True, exist_ok=True)
    out_md.write_text("\n".join(md))
    payload = {
        "episodes": episodes,
        "seconds": seconds,
        "root": args.root,
        "elapsed_s": elapsed,
        "groups": as_dicts(groups),
        "dt_scaling": as_dicts(scaling),
        "unsafe_starts": as_dicts(unsafe),
        "soak": asdict(soak_result) if soak_result is not None else None,
        "episodes_detail": as_dicts(rows),
    }
    out_json.write_text(json.dumps(payload, indent=1) + "\n")
    print(stress_table(groups))
    print(unsafe_table(unsafe))
    print(f"wrote {out_md} and {out_json} in {elapsed:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
