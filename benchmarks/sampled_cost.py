"""What the sampled-data guarantee costs in time: the same control-loop windows through two shields.

``sampled_data=True`` (the default: rows that hold between samples, ``shields.sampled``) against
``sampled_data=False`` (the paper's continuous-time rows), alternated call by call on the same
consecutive rollout states, each shield reset and primed before its window.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from shields import CascadedCBFShield, ShieldConfig

from .common import Pool, markdown_table, progress

VARIANTS = (("continuous-time rows", False), ("sampled-data rows", True))


@dataclass(frozen=True)
class CostResult:
    n: int
    variant: str
    median: float  # [s] per call
    p90: float
    p99: float
    calls: int


def run(pools: dict[int, Pool], rounds: int = 3) -> list[CostResult]:
    """Median / p90 / p99 call time per swarm size and variant over ``rounds`` passes of every window."""
    results = []
    for n, pool in pools.items():
        progress(f"sampled-data cost: N={n}, {len(pool.windows)} windows x {rounds} rounds")
        shields = [CascadedCBFShield(ShieldConfig(sampled_data=flag)) for _, flag in VARIANTS]
        times: list[list[float]] = [[] for _ in VARIANTS]
        for _ in range(rounds):
            for window in pool.windows:
                for shield in shields:
                    shield.reset()
                    shield.filter(window.states[0], window.u_nominal[0], window.obstacles)
                for t in range(1, window.states.shape[0]):
                    for k, shield in enumerate(shields):  # alternate: both see the same machine state
                        start = time.perf_counter()
                        shield.filter(window.states[t], window.u_nominal[t], window.obstacles)
                        times[k].append(time.perf_counter() - start)
        for (label, _), samples in zip(VARIANTS, times, strict=True):
            q = np.percentile(samples, [50, 90, 99])
            results.append(CostResult(n, label, float(q[0]), float(q[1]), float(q[2]), len(samples)))
    return results


def table(results: list[CostResult]) -> str:
    rows = []
    for r in results:
        base = next(b for b in results if b.n == r.n and b.variant == VARIANTS[0][0])
        rows.append(
            [
                r.n,
                r.variant,
                f"{r.median * 1e6:,.0f}",
                f"{r.p90 * 1e6:,.0f}",
                f"{r.p99 * 1e6:,.0f}",
                f"{r.median / base.median:.2f}x",
                r.calls,
            ]
        )
    header = ["N", "rows", "median [us]", "p90 [us]", "p99 [us]", "median vs continuous", "calls"]
    return (
        "Control-loop windows of the `pd` rollouts (`common.Window`), both shields alternated call by call.\n\n"
        + markdown_table(header, rows)
    )
