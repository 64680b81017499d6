"""Training curves of several runs side by side (the shield-vs-penalty comparison): return, cumulative cost, success.

``python -m train.curves runs/a/episodes.csv:shielded runs/b/episodes.csv:penalty --out docs/safe_rl_curves.png``
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np


def read_episodes(path: Path) -> dict[str, np.ndarray]:
    """Columns of a run's episodes.csv as float arrays (timesteps, wall_s, return, length, cost, success)."""
    with open(path) as f:
        rows = list(csv.DictReader(f))
    keys = ("timesteps", "wall_s", "return", "length", "cost", "success")
    return {k: np.array([float(r[k]) for r in rows]) for k in keys}


def plot_runs(runs: dict[str, Path], out: Path, window: int = 20) -> None:
    """Three panels over robot transitions: moving mean of the team return, cumulative training cost
    (robot-steps in violation), moving success rate of the (stochastic) training episodes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    for name, path in runs.items():
        e = read_episodes(path)
        steps = e["timesteps"] / 1e6
        w = max(1, min(window, len(steps)))
        mean = np.convolve(e["return"], np.ones(w) / w, mode="valid")
        axes[0].plot(steps[w - 1 :], mean, label=name)
        axes[1].plot(steps, np.cumsum(e["cost"]), label=f"{name}: {e['cost'].sum():.0f}")
        axes[2].plot(steps[w - 1 :], np.convolve(e["success"], np.ones(w) / w, mode="valid"), label=name)
    titles = (f"team return (mean of {window} episodes)", "cumulative training cost [robot-steps]", "training success")
    for ax, title in zip(axes, titles, strict=True):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("robot transitions [M]")
        ax.legend(fontsize=8)
    axes[1].set_yscale("symlog")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("runs", nargs="+", help="PATH/episodes.csv:LABEL each")
    parser.add_argument("--out", required=True, help="PNG to write")
    args = parser.parse_args(argv)
    runs = {}
    for spec in args.runs:
        path, _, name = spec.rpartition(":")
        runs[name] = Path(path)
    plot_runs(runs, Path(args.out))


if __name__ == "__main__":
    main(sys.argv[1:])
