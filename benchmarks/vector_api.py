"""Swarm-steps/s of the three ways to step B swarms: ``gym.make_vec`` through the vector entry point
(``SafeSwarmVectorEnv``, one batched shield call), ``gym.make_vec(..., vectorization_mode="sync")``
(``SyncVectorEnv``: B gym envs, B shield calls) and the SB3 ``vector_env`` (one batched call, B N entries).

``python -m benchmarks.vector_api [--quick]`` prints a Markdown table (and ``benchmarks.run`` writes it
to benchmarks/results/vector_api.md). Every contender gets the same uniform random commands, drawn
beforehand; the contenders alternate round-robin over the repeats, and the table gives medians.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import time

import numpy as np

from .common import markdown_table, progress

SCENARIO, N_AGENTS = "random", 6
SIZES = (16, 256)


def _gym_vector(mode: str, b: int, seed: int):
    import gymnasium as gym

    import safe_swarm_env

    venv = gym.make_vec(
        safe_swarm_env.GYM_ID, num_envs=b, vectorization_mode=mode, scenario=SCENARIO, n_agents=N_AGENTS
    )
    venv.reset(seed=seed)
    return lambda actions: venv.step(actions.reshape(b, -1))


def _sb3(b: int, seed: int):
    import safe_swarm_env

    venv = safe_swarm_env.vector_env(b, scenario=SCENARIO, n_agents=N_AGENTS)
    venv.seed(seed)
    venv.reset()
    return lambda actions: venv.step(actions.reshape(-1, 2))


CONTENDERS = {  # the two batched ones side by side, then the B separate envs
    "gym.make_vec, vector_entry_point (SafeSwarmVectorEnv)": lambda b, seed: _gym_vector("vector_entry_point", b, seed),
    "SB3 vector_env (SwarmVecEnv)": _sb3,
    "gym.make_vec, sync (SyncVectorEnv of B gym envs)": lambda b, seed: _gym_vector("sync", b, seed),
}


def run(quick: bool = False) -> list[dict]:
    steps, repeats = (30, 2) if quick else (200, 3)
    rows = []
    for b in SIZES:
        rng = np.random.default_rng(0)
        pool = [rng.uniform(-1.0, 1.0, (b, N_AGENTS, 2)).astype(np.float32) for _ in range(32)]
        steppers = {name: make(b, 0) for name, make in CONTENDERS.items()}
        rates: dict[str, list[float]] = {name: [] for name in steppers}
        for _ in range(repeats):
            for name, step in steppers.items():
                progress(f"vector_api: B = {b}, {name}")
                step(pool[0])  # outside the timer
                gc.disable()
                try:
                    start = time.perf_counter()
                    for k in range(steps):
                        step(pool[k % len(pool)])
                    elapsed = time.perf_counter() - start
                finally:
                    gc.enable()
                rates[name].append(b * steps / elapsed)
        for name, values in rates.items():
            rows.append({"contender": name, "b": b, "rate": statistics.median(values)})
    return rows


def table(rows: list[dict]) -> str:
    body = []
    for r in rows:
        sync = next(s["rate"] for s in rows if s["b"] == r["b"] and "sync" in s["contender"])
        body.append(
            [
                r["contender"],
                r["b"],
                f"{r['rate']:,.0f}",
                f"{1e6 * r['b'] / r['rate']:,.0f}",
                f"{r['rate'] / sync:.2f}x",
            ]
        )
    header = ["contender", "B swarms", "swarm-steps/s (median)", "us per batched step", "vs SyncVectorEnv"]
    return "\n".join(
        [
            markdown_table(header, body),
            "",
            f"Scenario `{SCENARIO}`, {N_AGENTS} robots per swarm, cascaded shield, uniform random commands; "
            "a swarm-step is one step of one swarm of 6 robots.",
        ]
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer steps (a smoke run, noisy numbers)")
    args = parser.parse_args(argv)
    print(table(run(args.quick)))


if __name__ == "__main__":
    main()
