"""Sec. IV.C: antipodal swaps of 4-16 robots, cascaded (QP1 -> FL -> QP2) vs FL + QP2 alone.

Writes outputs/antipodal.md (the README table) and outputs/antipodal.json.
``--out docs`` refreshes the copies committed in docs/.
"""

import argparse
from pathlib import Path

from evaluation.paper import antipodal_table, swap_markdown, write_json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", type=int, nargs="+", default=[4, 8, 12, 16])
    parser.add_argument("--seeds", type=int, default=10, help="episodes per row")
    parser.add_argument("--seconds", type=float, default=40.0)
    parser.add_argument(
        "--out", type=Path, default=Path("outputs"), help="output folder (untracked; docs: the committed copies)"
    )
    args = parser.parse_args()
    rows = []
    for n in args.sizes:
        print(f"  {n} robots x {args.seeds} seeds ...", flush=True)
        rows += antipodal_table(sizes=(n,), seeds=range(args.seeds), seconds=args.seconds)
    table = swap_markdown(rows)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "antipodal.md").write_text(table + "\n")
    write_json(args.out / "antipodal.json", rows)


if __name__ == "__main__":
    main()
