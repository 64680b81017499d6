"""Batched swarm-steps/s: ``vector_env`` (256 shielded swarms of 6) beside VMAS ``navigation`` (256 envs of 6).

VMAS runs on the CPU with ``torch.set_num_threads(1)`` and continuous actions; ours steps 256 swarms of
the ``random`` scene (6 robots, 2 obstacles, a random formation tree) with one batched shield call.
A swarm-step is one env of the batch advanced by one step, so both columns count B x steps / s.
Both take uniform random actions drawn beforehand; repeats alternate the contenders.
"""

from __future__ import annotations

import gc
import statistics
import time
from dataclasses import dataclass

import numpy as np

from .common import markdown_table, progress

N_ENVS = 256
N_AGENTS = 6


def vmas_available() -> bool:
    try:
        import vmas  # noqa: F401
    except ImportError:
        return False
    return True


class _Timed:
    """Adds up the time spent in the wrapped callable (the vector env's batched shield call)."""

    def __init__(self, inner) -> None:
        self.inner, self.spent = inner, 0.0

    def __call__(self, *args):
        start = time.perf_counter()
        out = self.inner(*args)
        self.spent += time.perf_counter() - start
        return out


@dataclass(frozen=True)
class Contender:
    name: str
    rate: float  # median swarm-steps/s
    shield_s: float | None  # median seconds per batched step spent in the shield


def _ours(shield: str, seed: int):
    import safe_swarm_env

    venv = safe_swarm_env.vector_env(N_ENVS, scenario="random", n_agents=N_AGENTS, shield=shield)
    venv.seed(seed)
    venv.reset()
    timer = venv._batch.command_filter = _Timed(venv._batch.command_filter)
    rng = np.random.default_rng(seed)
    pool = [rng.uniform(-1.0, 1.0, (venv.num_envs, 2)).astype(np.float32) for _ in range(64)]

    def run(steps: int) -> tuple[float, float]:
        timer.spent = 0.0
        gc.disable()
        try:
            start = time.perf_counter()
            for k in range(steps):
                venv.step(pool[k % len(pool)])
            elapsed = time.perf_counter() - start
        finally:
            gc.enable()
        return N_ENVS * steps / elapsed, timer.spent / steps

    return run


def _vmas(seed: int):
    import torch
    import vmas

    torch.set_num_threads(1)
    env = vmas.make_env(
        "navigation", num_envs=N_ENVS, device="cpu", continuous_actions=True, n_agents=N_AGENTS, seed=seed
    )
    env.reset()
    generator = torch.Generator().manual_seed(seed)
    u_range = float(env.agents[0].u_range)
    pool = [
        [(2 * torch.rand(N_ENVS, 2, generator=generator) - 1) * u_range for _ in range(N_AGENTS)] for _ in range(64)
    ]

    def run(steps: int) -> tuple[float, None]:
        gc.disable()
        try:
            start = time.perf_counter()
            with torch.no_grad():
                for k in range(steps):
                    env.step(pool[k % len(pool)])
            elapsed = time.perf_counter() - start
        finally:
            gc.enable()
        return N_ENVS * steps / elapsed, None

    return run


def run(quick: bool = False) -> list[Contender]:
    steps, repeats = (10, 2) if quick else (60, 5)
    contenders = {
        "safe_swarm vector_env, cascaded": _ours("cascaded", 0),
        "safe_swarm vector_env, fl_qp2": _ours("fl_qp2", 0),
        "safe_swarm vector_env, none": _ours("none", 0),
    }
    if vmas_available():
        contenders["VMAS navigation"] = _vmas(0)
    else:
        progress("vmas: not installed, skipped")
    for step in contenders.values():  # warm-up
        step(2)
    results: dict[str, list] = {name: [] for name in contenders}
    for r in range(repeats):
        progress(f"vmas_compare repeat {r + 1}/{repeats}: {steps} batched steps x {len(contenders)} contenders")
        for name, step in contenders.items():
            results[name].append(step(steps))
    return [
        Contender(
            name,
            statistics.median(rate for rate, _ in runs),
            statistics.median(s for _, s in runs) if runs[0][1] is not None else None,
        )
        for name, runs in results.items()
    ]


def table(results: list[Contender]) -> str:
    vmas = next((c.rate for c in results if c.name.startswith("VMAS")), None)
    header = ["env", "B x agents", "swarm-steps/s (median)", "ms / batched step", "shield [ms / step]", "vs VMAS"]
    body = [
        [
            c.name,
            f"{N_ENVS} x {N_AGENTS}",
            f"{c.rate:,.0f}",
            f"{1e3 * N_ENVS / c.rate:.2f}",
            "-" if c.shield_s is None else f"{1e3 * c.shield_s:.2f}",
            f"{c.rate / vmas:.2f}x" if vmas else "n/a",
        ]
        for c in results
    ]
    return "\n".join(
        [
            markdown_table(header, body),
            "",
            "Target (issue 5): the cascaded shielded batch >= VMAS navigation's env-steps/s. VMAS 1.5 on CPU, "
            "`torch.set_num_threads(1)`, continuous actions, no auto-reset (navigation never ends without "
            "`max_steps`); ours auto-resets finished swarms inside the step and fills B x N info dicts.",
        ]
    )
