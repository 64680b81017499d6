"""Seeded evaluation of nominal policies behind each shield: a Markdown table and a plot.

``python -m train.evaluate`` runs PD and the learned policy with shield cascaded / fl_qp2 / none over
100 seeded billiard episodes per row and writes docs/evaluation.md and docs/evaluation.png;
``--quick`` is a smoke run (3 short episodes per row, written under runs/).
``python -m train.evaluate --swarms billiard antipodal:8 ...`` writes the per-swarm table (``run_swarms``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

COLUMNS = (
    ("success", "success rate", "{:.0%}"),
    ("safe", "safe rate", "{:.0%}"),
    ("finish", "per-agent finish rate", "{:.0%}"),
    ("time", "mean time to formation [s]", "{:.1f}"),
    ("collisions", "collisions / episode", "{:.2f}"),
    ("cost", "violation robot-steps / episode", "{:.1f}"),
    ("intervention", "mean shield intervention [-]", "{:.3f}"),
)
FINISH_RADIUS = 0.1
"""A robot has finished when it ends the episode within this distance of its slot in the formation [m]."""


def violations(env) -> tuple[np.ndarray, np.ndarray]:
    """Robot pairs (N, N) upper triangle and robot-obstacle pairs (N, M) in violation now, by the env's
    cost rule: closer than D_s - tolerance, or deeper than tolerance into an obstacle's keep-out."""
    base = env.unwrapped
    states, tol, ds = base.state(), base.options.collision_tolerance, base.shield_config.safe_distance
    p = states[:, :2]
    gaps = np.hypot(*(p[:, None, :] - p[None, :, :]).transpose(2, 0, 1))  # (N, N)
    pairs = np.triu(gaps < ds - tol, k=1)
    obstacles = base.obstacles
    if obstacles.shape[0] == 0:
        return pairs, np.zeros((len(p), 0), dtype=bool)
    clearance = np.hypot(*(p[:, None, :] - obstacles[None, :, :2]).transpose(2, 0, 1)) - obstacles[:, 2] - ds / 2
    return pairs, clearance < -tol


def run_episode(env, policy, seed: int) -> dict:
    """One seeded episode; its success, safety, finish fraction, time, collision events, cost, intervention.

    A collision is the onset of a violation of one pair (robot-robot or robot-obstacle): a pair that
    stays in contact counts once; ``cost`` counts robot-steps in violation (the env's cost).
    """
    observations, _ = env.reset(seed=seed)
    base = env.unwrapped
    pairs, obstacle_pairs = violations(env)
    collisions = int(pairs.sum() + obstacle_pairs.sum())
    steps, cost, intervention, reached = 0, 0.0, 0.0, False
    while base.agents:
        observations, _, terminations, _, infos = env.step(policy(observations))
        steps += 1
        cost += sum(i["cost"] for i in infos.values())
        intervention += sum(i["shield_intervention"] for i in infos.values())
        now, now_obstacle = violations(env)
        collisions += int((now & ~pairs).sum() + (now_obstacle & ~obstacle_pairs).sum())
        pairs, obstacle_pairs = now, now_obstacle
        reached = reached or any(terminations.values())
    final = base.state()[:, :2]
    finished = np.hypot(*(final - base.scenario.goals).T) <= FINISH_RADIUS
    return {
        "seed": seed,
        "success": bool(reached),
        "safe": cost == 0.0,
        "finish": float(finished.mean()),
        "time": steps * base.dt if reached else float("nan"),
        "collisions": collisions,
        "cost": cost,
        "intervention": intervention / max(steps * base.n, 1),
        "steps": steps,
    }


def summarize(episodes: list[dict]) -> dict:
    """Means over episodes (time over the successful ones only)."""
    times = [e["time"] for e in episodes if e["success"]]
    out = {key: float(np.mean([e[key] for e in episodes])) for key, _, _ in COLUMNS if key != "time"}
    out["time"] = float(np.mean(times)) if times else float("nan")
    out["episodes"] = len(episodes)
    return out


def evaluate(env, policy, seeds, progress: bool = True) -> dict:
    """Summary of ``policy`` on ``env`` over the given seeds (one process)."""
    from tqdm import tqdm

    return summarize([run_episode(env, policy, s) for s in tqdm(list(seeds), disable=not progress, leave=False)])


def _chunk(task: tuple) -> tuple[str, str, list[dict]]:
    """Worker: episodes of one (policy, shield) row over a chunk of seeds; task[5] (optional) is the
    swarm, ``NAME`` or ``NAME:N`` (default billiard)."""
    import torch

    import safe_swarm_env
    from agents import make_policy
    from train.vec_env import parse_swarm

    torch.set_num_threads(1)
    policy_name, shield, seeds, max_steps, checkpoint = task[:5]
    scenario, n_agents = parse_swarm(task[5] if len(task) > 5 else "billiard")
    env = safe_swarm_env.parallel_env(scenario=scenario, n_agents=n_agents, shield=shield, max_steps=max_steps)
    if policy_name == "prior":  # the learned policy's hand-written prior with a zero residual
        from agents.learned import PriorPolicy

        policy = PriorPolicy(env)
    elif policy_name == "orca_pd":  # the shipped policy's prior (ORCA handing over to PD), zero residual
        from agents.learned import PlannerPriorPolicy

        policy = PlannerPriorPolicy(env)
    else:
        policy = make_policy(checkpoint if policy_name == "learned" and checkpoint else policy_name, env)
    return policy_name, shield, [run_episode(env, policy, s) for s in seeds]


def markdown(rows: dict, episodes: int, max_steps: int) -> str:
    head = "| policy | shield | " + " | ".join(title for _, title, _ in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    for (policy, shield), s in rows.items():
        cells = ["-" if np.isnan(s[k]) else fmt.format(s[k]) for k, _, fmt in COLUMNS]
        lines.append(f"| {label(policy)} | {shield} | " + " | ".join(cells) + " |")
    return (
        f"# Evaluation: PD vs learned nominal policy behind each shield (billiard)\n\n"
        f"{episodes} seeded episodes per row (seeds 0..{episodes - 1}), at most {max_steps} steps "
        f"({max_steps * 0.02:.0f} s), deterministic policies. Success: formation reached at rest; safe: no "
        f"violation in the episode; per-agent finish: robot ends within {FINISH_RADIUS} m of its slot; "
        "time to formation over the successful episodes; a collision is the onset of one pair's "
        "violation (robot-robot or robot-obstacle); intervention is |u - unshielded u| per robot-step.\n\n"
        + "\n".join(lines)
        + "\n"
    )


def plot(rows: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shields = list(dict.fromkeys(s for _, s in rows))
    policies = list(dict.fromkeys(p for p, _ in rows))
    panels = [("success", "success rate"), ("collisions", "collisions / episode"), ("intervention", "intervention")]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    x = np.arange(len(shields))
    width = 0.8 / len(policies)
    for ax, (key, title) in zip(axes, panels, strict=True):
        for k, policy in enumerate(policies):
            values = [rows.get((policy, s), {}).get(key, np.nan) for s in shields]
            bars = ax.bar(x + (k - (len(policies) - 1) / 2) * width, values, width, label=policy)
            ax.bar_label(bars, fmt="%.2f", fontsize=7)
        ax.set_xticks(x, shields)
        ax.set_title(title)
    axes[0].set_ylim(0, 1.3)
    axes[0].legend(loc="upper center", fontsize=8, ncol=len(policies))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save(results: dict, path: Path) -> None:
    """Episodes and summary of every row with at least one episode, as JSON (``--reuse`` reads it)."""
    rows = {
        f"{p}/{s}": {"summary": summarize(sorted(eps, key=lambda e: e["seed"])), "episodes": eps}
        for (p, s), eps in results.items()
        if eps
    }
    path.write_text(json.dumps(rows, indent=1))


SWARM_COLUMNS = (
    ("success", "success", "{:.0%}"),
    ("time", "time to formation [s]", "{:.1f}"),
    ("collisions", "collisions / episode", "{:.2f}"),
    ("intervention", "intervention [-]", "{:.3f}"),
)


def label(policy: str) -> str:
    """Row label of a policy: its name, or a model file's stem."""
    return Path(policy).stem if policy.endswith(".zip") else policy


def swarm_markdown(rows: dict, seeds: list[int], max_steps: int, title: str) -> str:
    """Table of (swarm, shield, policy) rows, and per swarm and shield the learned / PD time ratio."""
    head = "| swarm | shield | policy | " + " | ".join(t for _, t, _ in SWARM_COLUMNS) + " | time / PD's |"
    lines = [head, "|" + "---|" * (len(SWARM_COLUMNS) + 4)]
    for (swarm, policy, shield), s in rows.items():
        pd = rows.get((swarm, "pd", shield))
        cells = ["-" if np.isnan(s[k]) else fmt.format(s[k]) for k, _, fmt in SWARM_COLUMNS]
        ratio = "-" if pd is None or np.isnan(s["time"]) or np.isnan(pd["time"]) else f"{s['time'] / pd['time']:.2f}"
        lines.append(f"| {swarm} | {shield} | {label(policy)} | " + " | ".join(cells) + f" | {ratio} |")
    return (
        f"# {title}\n\n"
        f"{len(seeds)} seeded episodes per row (seeds {seeds[0]}..{seeds[-1]}, never used for training or tuning), "
        f"at most {max_steps} steps ({max_steps * 0.02:.0f} s), deterministic policies, every row of one swarm "
        "measured in the same run. Time to formation over the successful episodes; a collision is the onset "
        "of one pair's violation; intervention is |u - unshielded u| per robot-step.\n\n" + "\n".join(lines) + "\n"
    )


def run_swarms(argv: list[str] | None = None) -> dict:
    """``python -m train.evaluate --swarms billiard antipodal:8 ...``: one row per swarm, policy, shield."""
    parser = argparse.ArgumentParser(description="PD vs learned per swarm (the generalisation table)")
    parser.add_argument("--swarms", nargs="+", required=True, help="NAME or NAME:N each")
    parser.add_argument("--policies", nargs="+", default=["pd", "learned"])
    parser.add_argument("--shields", nargs="+", default=["cascaded"])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=4000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="docs/generalization", help="path stem of the .md and .json written")
    parser.add_argument("--title", default="Generalisation: PD vs the learned policy per swarm")
    args = parser.parse_args(argv)
    from tqdm import tqdm

    seeds = list(range(args.first_seed, args.first_seed + args.episodes))
    chunk = max(1, min(10, args.episodes // max(args.workers, 1)))
    keys = [(w, p, s) for w in args.swarms for s in args.shields for p in args.policies]
    results: dict[tuple, list[dict]] = {key: [] for key in keys}
    tasks = [
        (p, s, seeds[i : i + chunk], args.max_steps, "", w) for w, p, s in keys for i in range(0, len(seeds), chunk)
    ]
    start = time.time()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tqdm(total=len(keys) * len(seeds), desc="episodes", unit="ep") as bar:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(max(args.workers, 1)) as pool:
            for task, (_, _, episodes) in zip(tasks, pool.imap(_chunk, tasks), strict=True):
                results[(task[5], task[0], task[1])].extend(episodes)
                bar.update(len(episodes))
    rows = {key: summarize(sorted(eps, key=lambda e: e["seed"])) for key, eps in results.items()}
    text = swarm_markdown(rows, seeds, args.max_steps, args.title)
    out.with_suffix(".md").write_text(text + f"\nwall {time.time() - start:.0f} s, {args.workers} workers\n")
    payload = {"/".join(k): {"summary": rows[k], "episodes": results[k]} for k in keys}
    out.with_suffix(".json").write_text(json.dumps(payload, indent=1))
    print(text)
    print(f"wall {time.time() - start:.0f} s -> {out}.md")
    return rows


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=100, help="seeded episodes per row (seeds 0..episodes-1)")
    parser.add_argument(
        "--policies",
        nargs="+",
        default=["pd", "learned"],
        help="make_policy names or model paths; 'orca_pd' = the shipped policy's prior (ORCA handing over to PD) "
        "with a zero residual; 'prior' = the legacy billiard model's prior with a zero residual",
    )
    parser.add_argument("--shields", nargs="+", default=["cascaded", "fl_qp2", "none"])
    parser.add_argument("--checkpoint", default="", help="model file used for 'learned' (default: the shipped one)")
    parser.add_argument("--max-steps", type=int, default=4000, help="episode truncation [steps of 0.02 s]")
    parser.add_argument("--workers", type=int, default=2, help="processes (1 = in this process)")
    parser.add_argument("--out-dir", default="", help="where evaluation.md/.png/.json go (default docs/)")
    parser.add_argument("--reuse", nargs="*", default=[], help="evaluation.json files whose rows are not re-run")
    parser.add_argument("--quick", action="store_true", help="smoke run: 3 episodes of 200 steps, out in runs/")
    args = parser.parse_args(argv)
    if args.quick:
        args.episodes, args.max_steps = 3, 200
    out = Path(args.out_dir or ("runs/evaluation_quick" if args.quick else "docs"))
    out.mkdir(parents=True, exist_ok=True)

    from tqdm import tqdm

    results: dict[tuple[str, str], list[dict]] = {(p, s): [] for p in args.policies for s in args.shields}
    for path in args.reuse:  # rows measured by an earlier run with the same settings
        for key, row in json.loads(Path(path).read_text()).items():
            p, s = key.split("/", 1)
            if (p, s) in results and len(row["episodes"]) == args.episodes:
                results[(p, s)] = row["episodes"]
    chunk = max(1, min(10, args.episodes // max(args.workers, 1)))
    tasks = [
        (p, s, list(range(i, min(i + chunk, args.episodes))), args.max_steps, args.checkpoint)
        for p in args.policies
        for s in args.shields
        for i in range(0, args.episodes, chunk)
        if not results[(p, s)]
    ]
    start = time.time()
    with tqdm(total=sum(len(t[2]) for t in tasks), desc="episodes", unit="ep") as bar:
        if args.workers > 1:
            import multiprocessing

            with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
                for p, s, episodes in pool.imap_unordered(_chunk, tasks):
                    results[(p, s)].extend(episodes)
                    bar.update(len(episodes))
                    save(results, out / "evaluation.json")  # a killed run can be continued with --reuse
        else:
            for task in tasks:
                p, s, episodes = _chunk(task)
                results[(p, s)].extend(episodes)
                bar.update(len(episodes))
                save(results, out / "evaluation.json")
    rows = {key: summarize(sorted(eps, key=lambda e: e["seed"])) for key, eps in results.items()}
    (out / "evaluation.md").write_text(markdown(rows, args.episodes, args.max_steps))
    save(results, out / "evaluation.json")
    plot(rows, out / "evaluation.png")
    print((out / "evaluation.md").read_text())
    print(f"wall {time.time() - start:.0f} s -> {out}/evaluation.md, evaluation.png")
    return rows


if __name__ == "__main__":
    from safe_swarm_env.extras import exit_on_missing_extra

    with exit_on_missing_extra("python -m train.evaluate"):  # a missing extra: one line naming it
        if "--swarms" in sys.argv[1:]:
            run_swarms(sys.argv[1:])
        else:
            main(sys.argv[1:])
