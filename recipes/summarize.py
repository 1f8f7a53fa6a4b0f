"""A Markdown table of recipe runs: per group, the mean +- std over seeds of the final figures.

    python recipes/summarize.py runs/ablation/*_seed* [--policy target] [--bank-json SUFFIX]

Runs are grouped by folder name without its ``_seed<k>`` suffix. A run's figure is the mean of
its last ``eval.final_window`` evaluations (CAT's reporting), computed from ``record.json``'s
history for the chosen actor (``online``: ``eval/*``, ``target``: ``eval_target/*``). Reads the
records only.
"""

from __future__ import annotations

import argparse
import json
import re
from collections import defaultdict
from pathlib import Path

import numpy as np

COLUMNS = [
    ("normal/crash_rate", "crash normal"),
    ("adversarial/crash_rate", "crash adversarial"),
    ("normal/route_completion", "RC normal"),
    ("adversarial/route_completion", "RC adversarial"),
    ("normal/mean_speed", "speed normal [m/s]"),
]


def group_name(run_dir: Path) -> str:
    """The folder name without a trailing ``_seed<k>``."""
    return re.sub(r"_seed\d+$", "", run_dir.name)


def run_figures(record: dict, policy: str = "online") -> dict[str, float]:
    """Mean of the last ``eval.final_window`` evaluations of each column's metric."""
    prefix = "eval/" if policy == "online" else "eval_target/"
    window = record["config"]["eval"].get("final_window", 5)
    recent = record["history"][-window:]
    if not recent or prefix + COLUMNS[0][0] not in recent[-1]:
        raise ValueError(f"no {prefix}* evaluations in the record")
    return {key: float(np.mean([row[prefix + key] for row in recent])) for key, _ in COLUMNS}


def table(run_dirs: list[Path], policy: str = "online") -> str:
    """The Markdown table, one row per group, in the order groups first appear."""
    groups: dict[str, list[dict]] = defaultdict(list)
    budgets: dict[str, tuple[int, int]] = {}
    for run in run_dirs:
        record = json.loads((run / "record.json").read_text())
        if not record.get("finished"):
            continue
        groups[group_name(run)].append(run_figures(record, policy))
        budgets[group_name(run)] = (record["final"]["frames"], record["final"]["updates"])
    header = "| run | seeds | frames | updates | " + " | ".join(t for _, t in COLUMNS) + " |"
    lines = [header, "|" + "---|" * (4 + len(COLUMNS))]
    for name, runs in groups.items():
        cells = []
        for key, _ in COLUMNS:
            values = np.array([r[key] for r in runs])
            digits = 1 if "speed" in key else 3
            cells.append(f"{values.mean():.{digits}f} +- {values.std():.{digits}f}")
        frames, updates = budgets[name]
        lines.append(f"| {name} | {len(runs)} | {frames} | {updates} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    """Parse the command line, print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", type=Path)
    parser.add_argument("--policy", choices=("online", "target"), default="online")
    args = parser.parse_args(argv)
    missing = [str(d) for d in args.run_dirs if not (d / "record.json").is_file()]
    if missing:
        parser.error(f"no record.json in {', '.join(missing)}")
    try:
        text = table(args.run_dirs, args.policy)
    except ValueError as error:
        parser.error(str(error))
    print(text)
    return text


if __name__ == "__main__":
    main()
