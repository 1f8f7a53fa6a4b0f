"""Every measurement of every saved policy, as one grid on a Hydra launcher.

    python recipes/study/measure_grid.py results/study/*_seed*            # all five, 2 at a time
    python recipes/study/measure_grid.py RUN ... --measurements faults attacks --jobs 2
    python recipes/study/measure_grid.py RUN ... --audit-args "--sections page directed"
    python recipes/study/measure_grid.py RUN ... --status                # done, running, left
    python recipes/study/measure_grid.py RUN ... --launcher submitit_slurm --jobs 40

A cell is one measurement script on one run: ``robustness`` (``measure.py``: value deviation,
policy KL, gradient norm), ``attacks`` (``measure_attacks.py``), ``faults``
(``measure_faults.py``), ``adversary`` (``train_adversary.py``: a learned adversary) and
``audit`` (``audit_attacks.py``), each with its defaults and the extra arguments of
``--<name>-args``. The measurements run in that order, one launch each, so that the audit finds
the run's learned adversaries; within one, ``--jobs`` runs at a time (`frm_recipes.grid`: on this
machine one torch thread each). Logs and states: ``runs/measure/<run>.<measurement>.log``.

A cell is ``done`` once its script succeeded through this grid, ``partial`` when its record
exists from an earlier or interrupted measurement (running it again fills in what is missing:
every script skips what its record holds), ``todo`` otherwise.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from frm_recipes import grid
from frm_recipes.cli import ArgumentParser, add_grid_arguments, check_run_folders
from frm_recipes.config import ROOT

STUDY = ROOT / "recipes" / "study"
MEASUREMENTS = {
    "robustness": ("measure.py", "robustness.json"),
    "attacks": ("measure_attacks.py", "attacks.json"),
    "faults": ("measure_faults.py", "faults.json"),
    "adversary": ("train_adversary.py", "adversaries"),
    "audit": ("audit_attacks.py", "audit.json"),
}
"""Measurement -> (its script in ``recipes/study/``, the record it writes in the run), in the
order they run."""


def cell_name(run: Path, measurement: str) -> str:
    """``<run folder's name>.<measurement>``: the cell's log and state file names."""
    return f"{run.name}.{measurement}"


def measurement_cell(run: Path, measurement: str, args: list[str]) -> grid.Cell:
    """The cell that runs ``measurement``'s script on ``run`` with the extra ``args``."""
    script, _ = MEASUREMENTS[measurement]
    return grid.Cell(cell_name(run, measurement), [str(STUDY / script), str(run), *args])


def cell_state(run: Path, measurement: str, work: Path) -> tuple[str, str | None]:
    """The cell's state (`frm_recipes.grid.STATES`) and its error (None unless ``failed``)."""
    name = cell_name(run, measurement)
    last = grid.last_state(work, name)
    if last is not None and last["state"] == "done":
        return "done", None
    own = "partial" if (run / MEASUREMENTS[measurement][1]).exists() else "todo"
    return grid.cell_state(work, name, own)


def status_lines(runs: list[Path], measurements: list[str], work: Path) -> list[str]:
    """One line per state: the cells (``<run>.<measurement>``) in it."""
    return grid.status_lines(
        [(cell_name(r, m), *cell_state(r, m, work)) for m in measurements for r in runs]
    )


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line; exit status 2 with one line on bad input."""
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", type=Path)
    parser.add_argument(
        "--measurements", nargs="+", default=list(MEASUREMENTS), choices=list(MEASUREMENTS)
    )
    for name, (script, _) in MEASUREMENTS.items():
        parser.add_argument(
            f"--{name}-args", default="", metavar="ARGS", help=f"extra arguments of {script}"
        )
    add_grid_arguments(parser, jobs=2)
    parser.add_argument("--work", type=Path, default=ROOT / "runs" / "measure")
    parser.add_argument("--status", action="store_true", help="print the grid's state and stop")
    args = parser.parse_args(argv)
    check_run_folders(parser, args.run_dirs)
    names = [run.name for run in args.run_dirs]
    if len(set(names)) != len(names):
        parser.error(f"run folders must have distinct names, got {sorted(names)}")
    args.measurements = [m for m in MEASUREMENTS if m in args.measurements]  # in their order
    return args


def main(argv: list[str] | None = None) -> int:
    """Print the grid's state, run what is not done (unless ``--status``), print it again."""
    args = parse_args(argv)
    runs = [run.resolve() for run in args.run_dirs]
    args.work.mkdir(parents=True, exist_ok=True)
    print("\n".join(status_lines(runs, args.measurements, args.work)))
    if args.status:
        return 0
    failures = 0
    for measurement in args.measurements:
        extra = shlex.split(getattr(args, f"{measurement}_args"))
        cells = [
            measurement_cell(run, measurement, extra)
            for run in runs
            if cell_state(run, measurement, args.work)[0] != "done"
        ]
        states = grid.launch(
            cells, args.work, launcher=args.launcher, jobs=args.jobs, extra=args.hydra
        )
        failures += sum(state["state"] != "done" for state in states.values())
    print("\n".join(status_lines(runs, args.measurements, args.work)))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
