"""Paper Fig. 4: six shielded unicycles into a billiard rack around obstacles (the main demo).

Writes outputs/fig4_billiard.png and outputs/fig4_billiard.json.
``--out docs`` refreshes the copies committed in docs/.
"""

import argparse
from pathlib import Path

from evaluation.paper import fig4, fig4_metrics, plot_fig4, write_json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seconds", type=float, default=70.0)
    parser.add_argument(
        "--out", type=Path, default=Path("outputs"), help="output folder (untracked; docs: the committed copies)"
    )
    args = parser.parse_args()
    print(f"simulating {args.seconds:.0f} s of the billiard scene (seed {args.seed}) ...", flush=True)
    scenario, traj = fig4(args.seed, args.seconds)
    metrics = fig4_metrics(scenario, traj)
    plot_fig4(scenario, traj, args.out / "fig4_billiard.png")
    write_json(args.out / "fig4_billiard.json", metrics)
    for key, value in vars(metrics).items():
        print(f"  {key:24s} {value:.4g}")
    print(f"wrote {args.out / 'fig4_billiard.png'} and {args.out / 'fig4_billiard.json'}")


if __name__ == "__main__":
    main()
