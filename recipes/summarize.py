"""A Markdown table of recipe runs: per group, mean +- sample std over seeds of their figures.

    python recipes/summarize.py runs/ablation/*_seed* [--policy target]
    python recipes/summarize.py results/reference/driver_seed* --targets

Runs are grouped by folder name without its ``_seed<k>`` suffix. A run's figure is the mean of
its last ``eval.final_window`` evaluations (CAT's reporting), computed from ``record.json``'s
history for the chosen actor (``online``: ``eval/*``, ``target``: ``eval_target/*``). Reads the
records only. ``--targets``: the driver targets per run against the run's figures, its last
evaluation and the saved policy on an unseen bank (``<run>/unseen_bank<k>.json``, written by
``recipes/evaluate.py <run> --bank-seed <k> --json``).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from frm_recipes.cli import ArgumentParser
from frm_recipes.runs import RECORD, final_metrics, group_name, load_record

COLUMNS = [
    ("normal/crash_rate", "crash normal"),
    ("adversarial/crash_rate", "crash adversarial"),
    ("normal/route_completion", "RC normal"),
    ("adversarial/route_completion", "RC adversarial"),
    ("normal/mean_speed", "speed normal [m/s]"),
]


def run_figures(record: dict, policy: str = "online") -> dict[str, float]:
    """Mean of the last ``eval.final_window`` evaluations of each column's metric."""
    prefix = "eval/" if policy == "online" else "eval_target/"
    if not record["history"] or prefix + COLUMNS[0][0] not in record["history"][-1]:
        raise ValueError(f"no {prefix}* evaluations in the record")
    window = record["config"]["eval"].get("final_window", 5)
    cfg = {"eval": {"policy": policy, "final_window": window}}
    figures = final_metrics(cfg, record["history"], frames=0, updates=0)
    return {key: float(figures[key]) for key, _ in COLUMNS}


def table(run_dirs: list[Path], policy: str = "online", unfinished: bool = False) -> str:
    """The Markdown table, one row per group, in the order groups first appear.

    ``unfinished``: also stopped runs, their figures over the evaluations they reached (the
    group's name says ``(stopped)``, its frames and updates are the last evaluation's).
    """
    groups: dict[str, list[dict]] = defaultdict(list)
    budgets: dict[str, tuple[int, int]] = {}
    for run in run_dirs:
        record = load_record(run)
        name = group_name(run.name)
        if not record.get("finished"):
            if not unfinished:
                continue
            name = f"{name} (stopped)"
            last = record["history"][-1]
            budgets[name] = (last["frames"], int(last["train/updates"]))
        else:
            budgets[name] = (record["final"]["frames"], record["final"]["updates"])
        groups[name].append(run_figures(record, policy))
    header = "| run | seeds | frames | updates | " + " | ".join(t for _, t in COLUMNS) + " |"
    lines = [header, "|" + "---|" * (4 + len(COLUMNS))]
    for name, runs in groups.items():
        cells = []
        for key, _ in COLUMNS:
            values = np.array([r[key] for r in runs])
            digits = 1 if "speed" in key else 3
            cell = f"{values.mean():.{digits}f}"
            if len(values) > 1:  # one run has no spread to show
                cell += f" +- {values.std(ddof=1):.{digits}f}"
            cells.append(cell)
        frames, updates = budgets[name]
        lines.append(f"| {name} | {len(runs)} | {frames} | {updates} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


TARGETS = {
    "normal/crash_rate": ("<=", 0.15),
    "adversarial/crash_rate": ("<=", 0.35),
    "normal/route_completion": (">=", 0.85),
}


def targets_table(run_dirs: list[Path], policy: str = "online") -> str:
    """The driver targets: per run and over runs, met or missed.

    Each cell: the run's figure (mean of its last evaluations), its last evaluation and the
    saved policy on the unseen bank.
    """
    header = "| run | " + " | ".join(f"{k} ({op} {v})" for k, (op, v) in TARGETS.items()) + " |"
    lines = [header, "|---|" + "---|" * len(TARGETS)]
    columns: dict[str, list[float]] = defaultdict(list)
    for run in run_dirs:
        record = load_record(run)
        figures = run_figures(record, policy)
        last = record["final"]["last"]
        unseen = sorted(run.glob("unseen_bank*.json"))
        other = json.loads(unseen[0].read_text()) if unseen else {}
        cells = []
        for key, (op, bound) in TARGETS.items():
            value = figures[key]
            ok = value <= bound if op == "<=" else value >= bound
            columns[key].append(value)
            extra = f"; unseen {other[key]:.3f}" if key in other else ""
            cells.append(f"{value:.3f} {'met' if ok else 'missed'} (last {last[key]:.3f}{extra})")
        lines.append(f"| {run.name} | " + " | ".join(cells) + " |")
    cells = []
    for key in TARGETS:
        values = np.array(columns[key])
        cells.append(f"{values.mean():.3f} +- {values.std(ddof=1) if len(values) > 1 else 0:.3f}")
    lines.append(f"| mean +- std ({len(run_dirs)} runs) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    """Parse the command line, print the table."""
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", type=Path)
    parser.add_argument("--policy", choices=("online", "target"), default="online")
    parser.add_argument("--targets", action="store_true", help="the driver targets per run")
    parser.add_argument(
        "--unfinished",
        action="store_true",
        help="also stopped runs, over the evaluations they reached",
    )
    args = parser.parse_args(argv)
    missing = [str(d) for d in args.run_dirs if not (d / RECORD).is_file()]
    if missing:
        parser.error(f"no {RECORD} in {', '.join(missing)}")
    try:
        if args.targets:
            text = targets_table(args.run_dirs, args.policy)
        else:
            text = table(args.run_dirs, args.policy, unfinished=args.unfinished)
    except ValueError as error:
        parser.error(str(error))
    print(text)
    return text


if __name__ == "__main__":
    main()
