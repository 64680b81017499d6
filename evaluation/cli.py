"""Command line: ``safe-swarm demo --scenario billiard --policy pd --shield cascaded --out demo.gif``.

It lives above ``agents`` (it builds policies), so the env package never imports one.

Subcommands are argparse subparsers, each a ``_cmd_<name>(args)`` function; add one with a
``_add_<name>(subparsers)`` builder and an entry in ``COMMANDS``.
"""

from __future__ import annotations

import argparse
import difflib
import sys
from pathlib import Path

from safe_swarm_env.extras import exit_on_missing_extra
from safe_swarm_env.parallel_env import DISTURBANCES, SHIELDS
from safe_swarm_env.scenarios import SCENARIOS


def _choice(choices: tuple[str, ...]):
    """An argparse type accepting one of ``choices``; a misspelling gets a did-you-mean."""

    def parse(value: str) -> str:
        if value in choices:
            return value
        close = difflib.get_close_matches(value, choices, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise argparse.ArgumentTypeError(f"invalid choice {value!r}{hint}; choose from {', '.join(choices)}")

    parse.__name__ = "choice"
    return parse


def _add_demo(subparsers) -> None:
    p = subparsers.add_parser("demo", help="run one episode with a policy and write it to a GIF/MP4")
    p.add_argument("--scenario", default="billiard", type=_choice(SCENARIOS), help=f"one of {', '.join(SCENARIOS)}")
    p.add_argument("--n-agents", type=int, default=None, help="robots, for the scenarios that take it")
    p.add_argument(
        "--policy",
        default="pd",
        help="a make_policy name: pd, zero, random, learned (the shipped PPO checkpoint, needs the train extra), "
        "or a model .zip path",
    )
    p.add_argument("--shield", default="cascaded", type=_choice(SHIELDS), help=f"one of {', '.join(SHIELDS)}")
    p.add_argument(
        "--disturbance", default="none", type=_choice(DISTURBANCES), help=f"one of {', '.join(DISTURBANCES)}"
    )
    p.add_argument("--max-steps", type=int, default=None, help="episode limit (default: the env's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--every", type=int, default=10, help="keep every n-th step as a frame")
    p.add_argument("--fps", type=int, default=None, help="frames per second (default: real time)")
    p.add_argument("--out", default="outputs/demo.gif", help="output path, .gif or .mp4 (default under outputs/)")
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    from agents import make_policy
    from safe_swarm_env import parallel_env
    from safe_swarm_env.render import record_episode

    options = {"scenario": args.scenario, "shield": args.shield, "disturbance": args.disturbance}
    if args.n_agents is not None:
        options["n_agents"] = args.n_agents
    if args.max_steps is not None:
        options["max_cycles"] = args.max_steps
    env = parallel_env(render_mode="rgb_array", **options)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    policy = make_policy(args.policy, env)
    summary = record_episode(env, policy, args.out, seed=args.seed, every=args.every, fps=args.fps)
    env.close()
    print(
        f"wrote {args.out}: {summary['frames']} frames, {summary['steps']} steps "
        f"({summary['steps'] * env.dt:.1f} s), formation reached: {summary['reached']}, "
        f"total cost {summary['total_cost']:.0f}, min distance {summary['min_distance']:.3f} m"
    )
    return 0


COMMANDS = (_add_demo,)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="safe-swarm", description="Shielded unicycle swarm environments.")
    subparsers = parser.add_subparsers(dest="command", required=True)
    for add in COMMANDS:
        add(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        with exit_on_missing_extra(f"safe-swarm {args.command}"):
            return args.func(args)
    except ValueError as err:  # bad option values: a message, not a traceback
        print(f"safe-swarm {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
