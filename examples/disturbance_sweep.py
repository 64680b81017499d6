"""Disturbance sweep (Remark 5, Theorem 2): bounded w on x_dot, actuator lag, position noise.

    python examples/disturbance_sweep.py [--episodes 6] [--quick]

Headway ZCBF (14) against the braking-distance CBF h^I (12), plus the headway ZCBF with alpha = 5
under the adversarial disturbance. Writes outputs/disturbance.md, outputs/disturbance.json and the plot
outputs/disturbance.png (with --quick: *_quick.*).
``--out docs`` refreshes the copies committed in docs/.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

from evaluation.campaigns import as_dicts, perturbation_row
from shields import DISTANCE_TOLERANCE

LEVELS = {
    "w uniform": (0.0, 0.02, 0.05, 0.1, 0.2, 0.5),
    "w adversarial": (0.01, 0.02, 0.05, 0.1, 0.2),
    "lag": (0.05, 0.1, 0.2, 0.5),
    "noise": (0.005, 0.01, 0.02, 0.05),
}
SHIELDS = (("headway", 1.0), ("braking", 1.0))
UNITS = {"w uniform": "w_bar", "w adversarial": "w_bar", "lag": "lag [s]", "noise": "sigma [m]"}


def table(rows) -> str:
    lines = [
        "| perturbation | level | barrier | alpha | episodes | min h^II [m] | min dist - D_s [m] | min clearance [m] "
        "| samples in violation | longest excursion [s] | recovery after off [s] | QP1 relaxed | QP2 relaxed "
        "| QP2 braked | solves | max v - v_max [m/s] | NaN |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        rec = "-" if math.isnan(r.recovery_time) else f"{r.recovery_time:.2f}"
        lines.append(
            f"| {r.perturbation} | {r.level:g} | {r.barrier} | {r.alpha:g} | {r.episodes} | {r.min_barrier:+.3f} "
            f"| {r.min_distance_margin:+.3f} | {r.min_clearance:+.3f} | {r.violation_fraction:.1%} "
            f"| {r.longest_excursion:.2f} | {rec} | {r.qp1_relaxed} | {r.qp2_relaxed} | {r.qp2_failed} "
            f"| {r.solves} | {r.max_speed_excess:+.3f} | {r.nonfinite} |"
        )
    return "\n".join(lines)


def plot(rows, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    from matplotlib.ticker import NullFormatter

    styles = {("headway", 1.0): "C0-o", ("braking", 1.0): "C3-s", ("headway", 5.0): "C2-^"}
    for kind, ax in zip(("w uniform", "w adversarial"), axes[:2], strict=True):
        for key, style in styles.items():
            rs = [r for r in rows if r.perturbation == kind and (r.barrier, r.alpha) == key and r.level > 0]
            if not rs:
                continue
            x = [r.level for r in rs]
            label = f"{key[0]} alpha={key[1]:g}"
            ax.semilogx(x, [r.min_distance_margin for r in rs], style, label=f"{label}: min dist - D_s")
            if key[0] == "headway":  # h^II is not the braking shield's barrier
                ax.semilogx(x, [r.min_barrier for r in rs], style, alpha=0.45, ls="--", label=f"{label}: min h^II")
        ax.axhline(-DISTANCE_TOLERANCE, color="k", lw=0.6, ls=":")
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("w_bar: |w|_inf bound on x_dot")
        ax.set_ylabel("[m]")
        ax.set_title(f"{kind}: worst violation")
        ax.legend(fontsize=7)
    ax = axes[2]
    for key, style in styles.items():
        rs = [r for r in rows if r.perturbation.startswith("w") and (r.barrier, r.alpha) == key and r.level > 0]
        for kind, ls in (("w uniform", "-"), ("w adversarial", "--")):
            sub = [r for r in rs if r.perturbation == kind]
            if sub:
                ax.semilogx(
                    [r.level for r in sub],
                    [100 * r.qp2_relaxed / max(1, r.solves / 2) for r in sub],
                    style,
                    ls=ls,
                    label=f"{key[0]} alpha={key[1]:g}, {kind}",
                )
    ax.set_xlabel("w_bar")
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_ylabel("QP2 relaxed (infeasible) [% of steps]")
    ax.set_title("infeasible QP2 under disturbance")
    ax.legend(fontsize=7)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=6, help="episodes per row (alternating crowd / swap)")
    parser.add_argument("--quick", action="store_true", help="2 episodes per row, 6 s")
    parser.add_argument(
        "--out", type=Path, default=Path("outputs"), help="output folder (untracked; docs: the committed copies)"
    )
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    episodes, seconds, on = (2, 6.0, 4.0) if args.quick else (args.episodes, 16.0, 8.0)
    suffix = "_quick" if args.quick else ""
    jobs = [(k, lvl, b, a) for k, levels in LEVELS.items() for lvl in levels for b, a in SHIELDS]
    jobs += [("w adversarial", lvl, "headway", 5.0) for lvl in LEVELS["w adversarial"]]
    t0 = time.perf_counter()
    rows = []
    for n, (kind, level, barrier, alpha) in enumerate(jobs, 1):
        rows.append(
            perturbation_row(kind, level, barrier, episodes, alpha=alpha, seconds=seconds, perturbed_seconds=on)
        )
        print(f"[{n}/{len(jobs)}] {kind} {level:g} {barrier} alpha={alpha:g}", flush=True)
    elapsed = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    plot(rows, args.out / f"disturbance{suffix}.png")
    md = [
        "# Disturbances: headway ZCBF (14) vs braking-distance CBF h^I (12)",
        "",
        f"`python examples/disturbance_sweep.py --episodes {episodes}{' --quick' if args.quick else ''}`, "
        f"{elapsed / 60:.1f} min, {time.strftime('%Y-%m-%d')}. Each row: {episodes} episodes of {seconds:g} s "
        "alternating *crowd* (8 robots from a random safe start, 2 obstacles, everyone commanded at the centre at "
        "3 a_max) and *swap* (8 robots swapping antipodal points under the paper's PD (15)). The perturbation "
        f"acts for the first {on:g} s, then stops (lag stays on: it is the robot's). Paper parameters otherwise.",
        "",
        "- *w uniform*: w ~ U(-w_bar, w_bar)^4 added to x_dot = [x_dot, y_dot, v_dot, phi_dot] each step "
        '(the env\'s `disturbance="bounded"`).',
        "- *w adversarial*: the corner of the same box that pushes each robot's position at its nearest "
        "robot (or obstacle surface), accelerates it along that direction and turns it towards it.",
        '- *lag*: first-order actuator lag, the env\'s `disturbance="lag"` law; the shield does not know.',
        "- *noise*: Gaussian noise of std sigma on x, y of the states the nominal policy and the shield see.",
        "",
        "*min h^II*: the headway barrier (14) of the true state during the perturbation, whatever barrier the "
        "shield uses (so for the braking rows it only shows that h^I admits states h^II excludes). Distance "
        f"columns compare the two: *samples in violation*: a pair closer than D_s - {DISTANCE_TOLERANCE} m or a "
        f"robot deeper than {DISTANCE_TOLERANCE} m in an obstacle's margin, while perturbed; *longest "
        "excursion*: the longest run of such samples; *recovery after off*: time after the perturbation stops "
        "until no such sample follows (inf: not within the episode). *QP2 relaxed* = infeasible QP2 steps "
        "(the slack rung); *QP2 braked* = both rungs failed. A QP1 or QP2 call counts once per step each.",
        "",
        table(rows),
        "",
        "![worst violation and infeasible QPs against w_bar](disturbance.png)",
        "",
    ]
    (args.out / f"disturbance{suffix}.md").write_text("\n".join(md))
    (args.out / f"disturbance{suffix}.json").write_text(
        json.dumps({"episodes": episodes, "seconds": seconds, "rows": as_dicts(rows)}, indent=1) + "\n"
    )
    print(table(rows))
    print(f"wrote {args.out / f'disturbance{suffix}.md'} in {elapsed:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
