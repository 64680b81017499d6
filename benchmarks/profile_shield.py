"""cProfile of cascaded ``filter`` calls: where the time of one call goes.

N = 6: independent calls on active states (``warm_start=False``); N = 20 and 100: the control loop
of the Robotarium comparison (consecutive states of the pool's windows, warm-started).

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


def profile_loop(pool: Pool, passes: int) -> tuple[pstats.Stats, int]:
    """``passes`` runs over the pool's windows by a warm-starting shield, profiled: the stats and the call count."""
    shield = CascadedCBFShield(ShieldConfig(mode="cascaded"))
    profiler = cProfile.Profile()
    calls = 0
    for _ in range(passes):
        for window in pool.windows:
            shield.reset()
            shield.filter(window.states[0], window.u_nominal[0], window.obstacles)  # primes, not profiled
            profiler.enable()
            for t in range(1, window.states.shape[0]):
                shield.filter(window.states[t], window.u_nominal[t], window.obstacles)
            profiler.disable()
            calls += window.states.shape[0] - 1
    return pstats.Stats(profiler), calls


def _name(func: tuple) -> str:
    filename, line, name = func
    if filename == "~":
        return f"`{name}`"
    parts = filename.replace("\\", "/").split("/")
    short = "/".join(parts[-2:]) if "site-packages" not in filename else parts[parts.index("site-packages") + 1]
    return f"`{name}` ({short}:{line})"


def table(stats: pstats.Stats, calls: int, top: int = 25, what: str = "cascaded `filter` calls at N = 6") -> str:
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
            f"{calls} {what} under cProfile: {total / calls * 1e6:.0f} us per call (profiled; cProfile inflates it).",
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


def run(pools: dict[int, Pool], quick: bool = False) -> str:
    calls = 500 if quick else 5000
    progress(f"profile cascaded N=6: {calls} independent calls")
    sections = ["## N = 6, independent calls", "", table(profile(pools[6], calls), calls)]
    for n, passes in ((20, 2 if quick else 8), (100, 1)):
        if n not in pools or not pools[n].windows:
            continue
        progress(f"profile cascaded N={n}: control loop, {passes} passes over {len(pools[n].windows)} windows")
        stats, count = profile_loop(pools[n], passes)
        what = f"cascaded `filter` calls at N = {n} in the control loop (`warm_start=True`, consecutive states)"
        sections += ["", f"## N = {n}, control loop", "", table(stats, count, top=15, what=what)]
    return "\n".join(sections)
