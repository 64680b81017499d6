"""cProfile of cascaded ``filter`` calls at N = 6 on active states: where the time of one call goes.

cProfile adds a fixed cost per Python call, so it over-weights many small calls; the shares are
for ranking, the absolute times come from ``shield_speed``.
"""

from __future__ import annotations

import cProfile
import pstats

from shields import CascadedCBFShield, ShieldConfig

from .common import Pool, markdown_table, progress


def profile(pool: Pool, calls: int) -> pstats.Stats:
    """Profile ``calls`` filter calls cycling over the pool's states."""
    shield = CascadedCBFShield(ShieldConfig(mode="cascaded", warm_start=False))
    samples = pool.samples
    for s in samples:  # warm-up outside the profile
        shield.filter(s.states, s.u_nominal, s.obstacles)
    profiler = cProfile.Profile()
    profiler.enable()
    for k in range(calls):
        s = samples[k % len(samples)]
        shield.filter(s.states, s.u_nominal, s.obstacles)
    profiler.disable()
    return pstats.Stats(profiler)


def _name(func: tuple) -> str:
    filename, line, name = func
    if filename == "~":
        return f"`{name}`"
    parts = filename.replace("\\", "/").split("/")
    short = "/".join(parts[-2:]) if "site-packages" not in filename else parts[parts.index("site-packages") + 1]
    return f"`{name}` ({short}:{line})"


def table(stats: pstats.Stats, calls: int, top: int = 25) -> str:
    entries = stats.stats  # func -> (primitive calls, calls, tottime, cumtime, callers)
    total = sum(v[2] for v in entries.values())
    by_cum = sorted(entries.items(), key=lambda kv: kv[1][3], reverse=True)[:top]
    by_own = sorted(entries.items(), key=lambda kv: kv[1][2], reverse=True)[:top]

    def rows(items):
        return [
            [
                _name(f),
                f"{v[1] / calls:.1f}",
                f"{v[2] / calls * 1e6:.1f}",
                f"{v[3] / calls * 1e6:.1f}",
                f"{v[3] / total:.0%}",
            ]
            for f, v in items
        ]

    header = ["function", "calls / filter", "own [us / filter]", "cumulative [us / filter]", "cumulative share"]
    return "\n".join(
        [
            f"{calls} cascaded `filter` calls at N = 6 under cProfile: {total / calls * 1e6:.0f} us per call "
            "(profiled; cProfile inflates it).",
            "",
            "By cumulative time:",
            "",
            markdown_table(header, rows(by_cum)),
            "",
            "By own time:",
            "",
            markdown_table(header, rows(by_own)),
        ]
    )


def run(pool: Pool, quick: bool = False) -> str:
    calls = 500 if quick else 5000
    progress(f"profile cascaded N={pool.n}: {calls} calls")
    return table(profile(pool, calls), calls)
