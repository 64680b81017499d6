"""Shield cost per layer from N = 10 to 1000 robots at about one robot per m^2.

Scenes are jittered square grids with 1 m spacing (density 1 / m^2): headings uniform, speeds up to
0.25 m/s, so every pair starts with h >= 0, and nominal commands of magnitude a_max in uniform
directions, so neighbours accelerate into each other and a share of the rows binds at every size.
Sizes are timed round-robin (one call per size and state per round) so noise hits them alike.
"""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass

import numpy as np

from shields import CascadedCBFShield, ShieldConfig

from .common import markdown_table, percentiles, progress

SIZES = (10, 30, 100, 300, 1000)
QUICK_SIZES = (10, 100, 1000)
COLUMNS = ("call", "total", "rows", "qp1", "fl", "qp2")
GROWTH_TARGET = 15.0  # issue 5: t(N = 1000) / t(N = 100) <= 15
SPACING = 1.0  # [m] grid pitch: one robot per m^2
JITTER = 0.1  # [m] uniform per coordinate; keeps every pair >= 0.8 m apart
MAX_SPEED = 0.25  # [m/s] with D_s = 0.3 and tau = 0.8: h >= 0.8 - 0.3 - 0.8 * 0.5 > 0 for every pair


def scene(n: int, seed: int, config: ShieldConfig) -> tuple[np.ndarray, np.ndarray]:
    """States (N, 4) and nominal accelerations (N, 2) of one dense scene."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    cells = np.stack(np.meshgrid(np.arange(side), np.arange(side)), axis=-1).reshape(-1, 2)[:n] * SPACING
    positions = cells + rng.uniform(-JITTER, JITTER, (n, 2))
    states = np.column_stack(
        [positions, rng.uniform(0.0, MAX_SPEED, n), rng.uniform(-np.pi, np.pi, n)]
    )  # (N, 4) [x, y, v, phi]
    angle = rng.uniform(-np.pi, np.pi, n)
    u_nominal = config.a_max * np.column_stack([np.cos(angle), np.sin(angle)])  # (N, 2)
    return states, u_nominal


@dataclass(frozen=True)
class ScaleResult:
    n: int
    calls: int
    times: dict[str, tuple[float, float]]  # column -> (median, p90) [s]
    rows: float  # median CBF rows built
    statuses: str  # QP1 / QP2 statuses seen, with counts


def run(quick: bool = False, mode: str = "cascaded") -> list[ScaleResult]:
    sizes = QUICK_SIZES if quick else SIZES
    seeds = (0,) if quick else (0, 1, 2)
    rounds = 2 if quick else 5
    shield = CascadedCBFShield(ShieldConfig(mode=mode, warm_start=False))  # independent calls: a repeat is not warm
    scenes = {n: [scene(n, s, shield.config) for s in seeds] for n in sizes}
    samples = {n: {c: [] for c in COLUMNS} for n in sizes}
    rows = {n: [] for n in sizes}
    statuses: dict[int, dict[str, int]] = {n: {} for n in sizes}
    for n in sizes:  # warm-up, and the statuses (identical on every repeat)
        for states, u in scenes[n]:
            _, info = shield.filter(states, u)
            rows[n].append(len(info["barrier_values"]))
            key = f"{info['qp1_status']}/{info['qp2_status']}"
            statuses[n][key] = statuses[n].get(key, 0) + 1
    for r in range(rounds):
        progress(f"scale round {r + 1}/{rounds}: N = {', '.join(map(str, sizes))}")
        for n in sizes:
            for states, u in scenes[n]:
                gc.disable()
                try:
                    t0 = time.perf_counter()
                    _, info = shield.filter(states, u)
                    elapsed = time.perf_counter() - t0
                finally:
                    gc.enable()
                samples[n]["call"].append(elapsed)
                for key in COLUMNS[1:]:
                    samples[n][key].append(info["solve_time"][key])
    return [
        ScaleResult(
            n,
            len(samples[n]["call"]),
            {c: percentiles(v) for c, v in samples[n].items()},
            float(np.median(rows[n])),
            ", ".join(f"{k} x{v}" for k, v in sorted(statuses[n].items())),
        )
        for n in sizes
    ]


@dataclass(frozen=True)
class ModeComparison:
    n: int
    calls: int  # per mode
    median: dict[str, float]  # mode -> median call [s]


def compare_modes(quick: bool = False, sizes=(100, 1000), modes=("cascaded", "decentralized")):
    """Issue 7's check: one decentralized call against one centralized cascaded call on the same states,
    alternating per state (same scenes as ``run``)."""
    seeds = (0,) if quick else (0, 1, 2)
    rounds = 2 if quick else 5
    shields = {m: CascadedCBFShield(ShieldConfig(mode=m, warm_start=False)) for m in modes}
    results = []
    for n in sizes:
        scenes = [scene(n, s, ShieldConfig()) for s in seeds]
        times = {m: [] for m in modes}
        for states, u in scenes:  # warm-up
            for shield in shields.values():
                shield.filter(states, u)
        progress(f"modes N={n}: {len(scenes)} scenes x {rounds} rounds, {', '.join(modes)} alternating")
        for _ in range(rounds):
            for states, u in scenes:
                for m, shield in shields.items():
                    gc.disable()
                    try:
                        t0 = time.perf_counter()
                        shield.filter(states, u)
                        times[m].append(time.perf_counter() - t0)
                    finally:
                        gc.enable()
        results.append(ModeComparison(n, len(times[modes[0]]), {m: float(np.median(t)) for m, t in times.items()}))
    return results


def modes_table(results: list[ModeComparison]) -> str:
    header = ["N", "calls each", "cascaded (centralized) [ms]", "decentralized [ms]", "decentralized / cascaded"]
    body = [
        [r.n, r.calls, _ms(r.median["cascaded"]), _ms(r.median["decentralized"]),
         f"{r.median['decentralized'] / r.median['cascaded']:.2f}"]
        for r in results
    ]  # fmt: skip
    return "\n".join(
        [
            markdown_table(header, body),
            "",
            "Target (issue 7): one decentralized step at N = 1000 no slower than the centralized cascaded "
            "step, same states, same run. Scenes of `scale.run`; `communication_radius` 5 m (default).",
        ]
    )


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:,.2f}"


def table(results: list[ScaleResult]) -> str:
    header = ["N", "calls", *[f"{c} med / p90 [ms]" for c in COLUMNS], "rows", "QP1/QP2 status"]
    body = [
        [
            r.n,
            r.calls,
            *[f"{_ms(r.times[c][0])} / {_ms(r.times[c][1])}" for c in COLUMNS],
            f"{r.rows:.0f}",
            r.statuses,
        ]
        for r in results
    ]
    by_n = {r.n: r for r in results}
    lines = [markdown_table(header, body), ""]
    if 100 in by_n and 1000 in by_n:
        growth = {c: by_n[1000].times[c][0] / max(by_n[100].times[c][0], 1e-12) for c in COLUMNS}
        met = "met" if growth["call"] <= GROWTH_TARGET else "**not met**"
        lines.append(
            f"Growth t(N = 1000) / t(N = 100) of the median: call {growth['call']:.1f} (target <= "
            f"{GROWTH_TARGET:.0f}: {met}); " + ", ".join(f"{c} {growth[c]:.1f}" for c in COLUMNS[1:]) + "."
        )
        lines.append("")
    lines.append(
        "Cascaded shield, default `solver='auto'`; scenes: jittered 1 m grid (1 robot / m^2), speeds <= "
        "0.25 m/s, nominal a_max in uniform directions (`benchmarks/scale.py`). `call`: wall time around "
        '`filter`; the other columns: `info["solve_time"]`.'
    )
    return "\n".join(lines)
