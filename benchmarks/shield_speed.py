"""Time of one ``CascadedCBFShield.filter`` call and of each layer, on states where the QPs are active.

``call`` is the wall time around ``filter`` (input checks and the info dict included: what a
control loop pays); the layer columns and ``total`` are the shield's own ``info["solve_time"]``.
"""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass

import numpy as np

from shields import CascadedCBFShield, ShieldConfig

from .common import LAYERS, SIZES, Pool, layer_problems, markdown_table, percentiles, progress

MODES = ("cascaded", "fl_qp2")
COLUMNS = ("call", "total", "rows", "qp1", "fl", "qp2")


@dataclass(frozen=True)
class SpeedResult:
    mode: str
    n: int
    calls: int
    times: dict[str, tuple[float, float]]  # column -> (median, p90) [s]
    solver_fraction: dict[str, float]  # layer -> fraction of timed calls that reached the backend
    rows: float  # median number of CBF rows


def time_filter(pool: Pool, mode: str, repeats: int, solver: str = "auto") -> SpeedResult:
    """``repeats`` timed calls per sample after one warm-up call; garbage collection off while timing."""
    shield = CascadedCBFShield(ShieldConfig(mode=mode, solver=solver, warm_start=False))  # independent calls
    samples = {c: [] for c in COLUMNS}
    hits = {"qp1": 0, "qp2": 0}
    n_rows = []
    for sample in pool.samples:
        for layer, problem in layer_problems(shield, sample).items():
            hits[layer] += problem.uses_solver
        shield.filter(sample.states, sample.u_nominal, sample.obstacles)  # warm-up
        gc.disable()
        try:
            for _ in range(repeats):
                t0 = time.perf_counter()
                _, info = shield.filter(sample.states, sample.u_nominal, sample.obstacles)
                samples["call"].append(time.perf_counter() - t0)
                for key in COLUMNS[1:]:
                    samples[key].append(info["solve_time"][key])
        finally:
            gc.enable()
        n_rows.append(len(info["barrier_values"]))
    k = len(pool.samples)
    fraction = {"qp1": hits["qp1"] / k if mode == "cascaded" else float("nan"), "qp2": hits["qp2"] / k}
    return SpeedResult(
        mode, pool.n, k * repeats, {c: percentiles(v) for c, v in samples.items()}, fraction, float(np.median(n_rows))
    )


def repeats_for(n: int, quick: bool) -> int:
    """Calls per sample: enough for stable medians at small N, bounded run time at N = 100."""
    full = {6: 200, 20: 60, 100: 3}
    return max(1, full[n] // (10 if quick else 1))


def run(pools: dict[int, Pool], quick: bool = False) -> list[SpeedResult]:
    results = []
    for n in SIZES:
        for mode in MODES:
            repeats = repeats_for(n, quick)
            progress(f"shield_speed {mode} N={n}: {len(pools[n].samples)} states x {repeats} calls")
            results.append(time_filter(pools[n], mode, repeats))
    return results


def _us(seconds: float) -> str:
    return f"{seconds * 1e6:,.0f}"


def table(results: list[SpeedResult], pools: dict[int, Pool]) -> str:
    """Markdown: median / p90 in microseconds per column, solver-hit fractions, row counts."""
    header = ["mode", "N", "calls", *[f"{c} med / p90 [us]" for c in COLUMNS], "QP1 solver", "QP2 solver", "rows"]
    body = []
    for r in results:
        fractions = [f"{r.solver_fraction[k]:.0%}" if np.isfinite(r.solver_fraction[k]) else "-" for k in LAYERS]
        body.append(
            [
                f"`{r.mode}`",
                r.n,
                r.calls,
                *[f"{_us(r.times[c][0])} / {_us(r.times[c][1])}" for c in COLUMNS],
                *fractions,
                f"{r.rows:.0f}",
            ]
        )
    notes = [
        f"- N = {n}: {len(p.samples)} timed states, chosen from {p.active} of {p.checked} rollout states "
        f"({p.active / p.checked:.0%}) where the cascaded shield's QP1 or QP2 reached the solver."
        for n, p in pools.items()
    ]
    return "\n".join(
        [
            markdown_table(header, body),
            "",
            "`call`: wall time around `filter` (what a control loop pays); `total` and the layers: "
            '`info["solve_time"]`. "QP1/QP2 solver": fraction of the timed states where that QP reached '
            "the backend (the rest took the feasible-reference shortcut). Solver: the default 'auto' "
            "(daqp dense for small QPs, clarabel with CSC for large ones).",
            "",
            *notes,
        ]
    )
