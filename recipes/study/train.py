"""The paper's grid: TD3 x {cat, actor, critic, joint} x seeds 0-4 on the driver profile.

    python recipes/study/train.py                  # run what is left of the grid, two at a time
    python recipes/study/train.py --variants cat --seeds 0 1 --jobs 1
    python recipes/study/train.py --status         # what is done, running and left; no training
    python recipes/study/train.py --variants critic_smooth_l2 cat_l2loss --seeds 0 1  # presets

Each cell is an ordinary recipe run, ``python recipes/cat_frm.py profile=<profile>
loss.variant=<v> seed=<k>`` (eps 0.05, PGD step 0.01, 3 steps: the recipe's defaults), trained in
``runs/study/<v>_seed<k>/`` (checkpoints stay there) and, once finished, copied to
``results/study/<v>_seed<k>/`` (``record.json``, ``policy.pt``, ``critic.pt``; never the
checkpoint). A variant is one of the paper's four (``loss.variant``) or a robust-FRM preset of
``recipes/robust/`` (``robust=<name>``, the screening of variants beyond the paper); its name is
the cell's. A finished cell is skipped; an interrupted one resumes from its checkpoint (the recipe
does that when the same command is run again). ``--jobs 2`` runs two cells at once with one torch
thread each (``benchmarks/parallel_runs.py`` measures whether that beats one two-thread run).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

from frm_recipes.cli import ArgumentParser
from frm_recipes.config import CONFIG_DIR, ROOT, VARIANTS, load_config, profiles, robust_presets
from frm_recipes.runs import (
    CHECKPOINT,
    CRITIC,
    POLICY,
    RECORD,
    cell_name,
    load_record,
    run_state,
    state_lines,
)

ARTIFACTS = (RECORD, POLICY, CRITIC)


def cell_overrides(
    profile: str, variant: str, seed: int, work: Path, threads: int | None
) -> list[str]:
    """The recipe overrides of one cell (``threads``: torch threads, None for torch's default)."""
    return [
        f"profile={profile}",
        f"robust={variant}" if variant in robust_presets() else f"loss.variant={variant}",
        f"seed={seed}",
        *([] if threads is None else [f"threads={threads}"]),
        f"output.dir={work}",
        f"output.name={cell_name(variant, seed)}",
        "logger.backend=none",
    ]


def grid_cells(variants: list[str], seeds: list[int]) -> list[tuple[str, int]]:
    """The cells in run order, seed by seed: a grid stopped part way has every variant alike."""
    return [(variant, seed) for seed in seeds for variant in variants]


def cell_state(variant: str, seed: int, work: Path, results: Path) -> str:
    """``done`` (a finished record in ``results``), ``partial`` (a checkpoint) or ``todo``."""
    name = cell_name(variant, seed)
    return run_state(results / name / RECORD, work / name / CHECKPOINT)


def publish(variant: str, seed: int, work: Path, results: Path) -> Path:
    """Copy a finished run's small files into ``results``; returns the folder."""
    name = cell_name(variant, seed)
    source, target = work / name, results / name
    if not load_record(source).get("finished"):
        raise RuntimeError(f"{source} did not finish")
    target.mkdir(parents=True, exist_ok=True)
    for artifact in ARTIFACTS:
        if (source / artifact).is_file():
            shutil.copy2(source / artifact, target / artifact)
    return target


def status_lines(cells: list[tuple[str, int]], work: Path, results: Path) -> list[str]:
    """One line per state: which cells are done, partial (resumable) and left."""
    return state_lines([(cell_name(*cell), cell_state(*cell, work, results)) for cell in cells])


def run_grid(
    cells: list[tuple[str, int]],
    *,
    profile: str,
    work: Path,
    results: Path,
    jobs: int,
    extra: list[str],
) -> int:
    """Train every cell not yet done, ``jobs`` at a time; returns the number of failures."""
    pending = [c for c in cells if cell_state(*c, work, results) != "done"]
    threads = 1 if jobs > 1 else None
    running: dict[tuple[str, int], subprocess.Popen] = {}
    failures = 0
    while pending or running:
        while pending and len(running) < jobs:
            variant, seed = pending.pop(0)
            overrides = cell_overrides(profile, variant, seed, work, threads)
            log = (work / f"{cell_name(variant, seed)}.log").open("a")
            print(f"start {cell_name(variant, seed)}", flush=True)
            running[(variant, seed)] = subprocess.Popen(
                [sys.executable, str(CONFIG_DIR / "cat_frm.py"), *overrides, *extra],
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        time.sleep(2)
        for cell, process in list(running.items()):
            if process.poll() is None:
                continue
            del running[cell]
            if process.returncode == 0:
                print(f"done {cell_name(*cell)} -> {publish(*cell, work, results)}", flush=True)
            else:
                failures += 1
                print(f"failed {cell_name(*cell)} (exit {process.returncode}); see the log")
    return failures


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line; exit status 2 with one line on bad input."""
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), metavar="VARIANT")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--profile", default="driver")
    parser.add_argument("--jobs", type=int, default=2, help="cells at once (1 thread each if > 1)")
    parser.add_argument("--work", type=Path, default=ROOT / "runs" / "study")
    parser.add_argument("--results", type=Path, default=ROOT / "results" / "study")
    parser.add_argument("--status", action="store_true", help="print the grid's state and stop")
    parser.add_argument("overrides", nargs="*", help="extra recipe overrides (key=value)")
    args = parser.parse_args(argv)
    known = [*VARIANTS, *robust_presets()]
    unknown = [v for v in args.variants if v not in known]
    if unknown:
        parser.error(f"--variants must be among {known}, got {unknown}")
    if any(seed < 0 for seed in args.seeds):
        parser.error("--seeds must be >= 0")
    if args.profile not in profiles():
        parser.error(f"--profile must be one of {profiles()}, got {args.profile!r}")
    if args.jobs < 1:
        parser.error("--jobs must be >= 1")
    try:
        load_config([f"profile={args.profile}", *args.overrides])
    except ValueError as error:
        parser.error(str(error))
    return args


def main(argv: list[str] | None = None) -> int:
    """Print the grid's state, train what is left (unless ``--status``), print it again."""
    args = parse_args(argv)
    cells = grid_cells(args.variants, args.seeds)
    args.work.mkdir(parents=True, exist_ok=True)
    for line in status_lines(cells, args.work, args.results):
        print(line)
    if args.status:
        return 0
    failures = run_grid(
        cells,
        profile=args.profile,
        work=args.work,
        results=args.results,
        jobs=args.jobs,
        extra=args.overrides,
    )
    for line in status_lines(cells, args.work, args.results):
        print(line)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
