"""Paper Fig. 2: two robots start 0.2 m apart with D_s = 0.6 m and the ZCBF pushes them back out.

Writes outputs/fig2_robustness.png and outputs/fig2_robustness.json.
``--out docs`` refreshes the copies committed in docs/.
"""

import argparse
from pathlib import Path

from evaluation.paper import fig2, fig2_metrics, plot_fig2, write_json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--out", type=Path, default=Path("outputs"), help="output folder (untracked; docs: the committed copies)"
    )
    args = parser.parse_args()
    scenario, traj = fig2(args.seed)
    metrics = fig2_metrics(scenario, traj)
    plot_fig2(scenario, traj, args.out / "fig2_robustness.png")
    write_json(args.out / "fig2_robustness.json", metrics)
    for key, value in vars(metrics).items():
        print(f"  {key:28s} {value}")
    print(f"wrote {args.out / 'fig2_robustness.png'}")


if __name__ == "__main__":
    main()
