"""Learning curves of recipe runs: crash rate and route completion, normal and adversarial traffic.

    python recipes/plot.py runs/<a> runs/<b> runs/<c> --out docs/figures/curve.png

One panel per metric and traffic mode, against frames; runs are grouped by their ``label``
(``--label-key``, default the loss variant) into a mean +- std band over seeds. The random policy
and the scripted IDM keeper (``record.json``'s ``baselines``) are dashed reference lines. Reads
``record.json`` files only.
"""

from __future__ import annotations

from pathlib import Path

from frm_recipes.cli import ArgumentParser
from frm_recipes.curves import label_of, load_records, plot


def main(argv: list[str] | None = None) -> Path:
    """Parse the command line, write the figure, print its path."""
    parser = ArgumentParser(description="Learning curves of recipe runs (PNG).")
    parser.add_argument("run_dirs", nargs="+", help="run folders with record.json")
    parser.add_argument("--out", default="learning_curves.png", help="PNG path")
    parser.add_argument("--label-key", default="loss.variant", help="config key that groups runs")
    parser.add_argument("--policy", choices=("online", "target"), default="online")
    args = parser.parse_args(argv)
    try:
        records = load_records(args.run_dirs)
        for record in records:
            label_of(record, args.label_key)
    except ValueError as error:
        parser.error(str(error))
    out = plot(records, Path(args.out), args.label_key, args.policy)
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
