"""Fresh-process control loops: glibc's malloc as it comes, against the same loop with its trimming held off.

A shield call at N = 1000 allocates and frees several megabytes of arrays (the candidate rows, the layers' rows,
the shares). glibc gives freed memory at the top of its heap back to the kernel once more than its trim threshold
is free there. That threshold starts at 128 KB and rises to twice the largest ``mmap``-ed block the process has
freed (a block of up to 32 MB), so in a fresh process every call grew the heap again, and each new page cost a
page fault: 1,000-3,000 faults a call on the N = 1000 crossing from rest, until the layers kept their rows' arrays
(``shields.workspace``, session 18). What still faults is mostly the decentralized jam's (its joint rounds) and
piqp's own allocations in a centralized jam.

The shield does not change malloc's settings (they are the process's, not a library's). A deployment can:
``GLIBC_TUNABLES=glibc.malloc.trim_threshold=268435456:glibc.malloc.mmap_threshold=33554432`` in the control
process's environment (``TUNED``) holds the trimming off from the first call. Setting only one of the two is worse
than neither: glibc then stops adjusting the other (measured, N = 1000 cascaded from rest: 6,300 and 3,800 faults a
call against 2,500).

This suite runs the same seeded crossing (``command_scale.crossing_scene``) in child processes, alternated between
the environment as it is and ``TUNED``, and reports each call's time and page faults. Linux with glibc only.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np

from safe_swarm_env import dynamics
from shields import CascadedCBFShield, ShieldConfig

from .command_scale import _stats, crossing_scene, pd
from .common import markdown_table, progress

TUNED = "glibc.malloc.trim_threshold=268435456:glibc.malloc.mmap_threshold=33554432"
SKIP_CALLS = 10  # the first calls of a child (the kernels' first runs), left out of the statistics
# (mode, command, N, calls): the crossing from rest into the meeting phase (about 8 s of it at N = 1000)
SCENES = (("cascaded", "unbounded PD", 1000, 400), ("decentralized", "PD at a_max", 1000, 400))
QUICK_SCENES = (("cascaded", "unbounded PD", 100, 40), ("decentralized", "PD at a_max", 100, 40))


def available() -> bool:
    """Whether this is a glibc Linux, whose malloc the tunables reach."""
    return sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"


def child(mode: str, command: str, n: int, calls: int) -> dict:
    """``calls`` shield calls of the crossing from rest in this process: each call's time [s] and page faults."""
    import resource  # POSIX only: imported here so that ``benchmarks.run`` imports this module anywhere

    config = ShieldConfig()
    shield = CascadedCBFShield(replace(config, mode=mode))
    limit = None if command == "unbounded PD" else config.a_max
    states, goals = crossing_scene(n)
    times, faults = [], []
    for _ in range(calls):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        start = time.perf_counter()
        u, _ = shield.filter(states, pd(states, goals, limit))
        times.append(time.perf_counter() - start)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
        states = dynamics.step(states, u, config.dt)
    return {"times": times, "faults": faults}


def _spawn(scene, tuned: bool) -> dict:
    env = dict(os.environ)
    env.pop("GLIBC_TUNABLES", None)
    if tuned:
        env["GLIBC_TUNABLES"] = TUNED
    mode, command, n, calls = scene
    args = [sys.executable, "-m", "benchmarks.allocator", "--child", mode, command, str(n), str(calls)]
    done = subprocess.run(args, env=env, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def run(quick: bool = False, rounds: int | None = None) -> list[dict]:
    """Each scene's calls in fresh processes, as they come and ``TUNED``, alternated ``rounds`` times."""
    if not available():
        return []
    rounds = rounds or (1 if quick else 2)
    out = []
    for scene in QUICK_SCENES if quick else SCENES:
        progress(f"allocator: {scene[0]}, N = {scene[2]}, {scene[3]} calls in fresh processes, {rounds} rounds")
        found = {False: {"times": [], "faults": []}, True: {"times": [], "faults": []}}
        for _ in range(rounds):
            for tuned in (False, True):
                got = _spawn(scene, tuned)
                for key in ("times", "faults"):
                    found[tuned][key] += got[key][SKIP_CALLS:]
        out.append({"scene": scene, "rounds": rounds, "found": found})
    return out


def table(results: list[dict]) -> str:
    if not results:
        return "Skipped: not a glibc Linux (the tunables are glibc's)."
    rows = []
    for r in results:
        mode, command, n, _ = r["scene"]
        base = _stats(r["found"][False]["times"])
        for tuned in (False, True):
            s = _stats(r["found"][tuned]["times"])
            faults = float(np.median(r["found"][tuned]["faults"]))
            ratio = s["median"] / base["median"]
            rows.append([f"{mode}, {command}, N = {n}", "`TUNED`" if tuned else "as it comes",
                         f"{len(r['found'][tuned]['times'])}", f"{s['median'] * 1e3:.1f}", f"{s['p90'] * 1e3:.1f}",
                         f"{s['p99'] * 1e3:.1f}", f"{faults:,.0f}", f"{ratio:.2f}"])  # fmt: skip
    head = ["scene (crossing from rest)", "malloc", "calls", "median [ms]", "p90 [ms]", "p99 [ms]",
            "page faults per call (median)", "median / as it comes"]  # fmt: skip
    return "\n".join(
        [
            f"Each row: every call from the {SKIP_CALLS + 1}th of each fresh process, the processes alternated "
            f"between the two environments, {results[0]['rounds']} of each. `TUNED`: `GLIBC_TUNABLES={TUNED}`.",
            "",
            markdown_table(head, rows),
        ]
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--child", nargs=4, metavar=("MODE", "COMMAND", "N", "CALLS"), help=argparse.SUPPRESS)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    if args.child:
        mode, command, n, calls = args.child
        print(json.dumps(child(mode, command, int(n), int(calls))))
        return
    print(table(run(args.quick)))


if __name__ == "__main__":
    main()
