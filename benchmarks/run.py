"""One entry point: ``python -m benchmarks.run [--quick]`` times the shield, the QP backends and profiles N = 6.

Writes Markdown tables to benchmarks/results/ (shield_speed.md, solvers.md, profile.md) and prints
them; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from . import profile_shield, shield_speed, solvers
from .common import SIZES, machine_summary, progress, sample_pool

RESULTS = Path(__file__).parent / "results"
POOL_SIZE = {6: 40, 20: 40, 100: 12}
QUICK_POOL_SIZE = {6: 10, 20: 10, 100: 3}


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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer states and repeats (a smoke run, noisy numbers)")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    sizes = QUICK_POOL_SIZE if args.quick else POOL_SIZE
    pools = {n: sample_pool(n, sizes[n], args.quick) for n in SIZES}
    speed = shield_speed.run(pools, args.quick)
    write("shield_speed.md", "Shield speed: one filter call", shield_speed.table(speed, pools), args.quick)
    backends = solvers.run(pools, args.quick)
    write("solvers.md", "QP backends on the shield's QP1 and QP2", solvers.table(backends), args.quick)
    write("profile.md", "Profile: cascaded filter at N = 6", profile_shield.run(pools[6], args.quick), args.quick)
    progress(f"done in {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
