"""The paper's grid: TD3 x {cat, actor, critic, joint} x seeds 0-4 on the driver profile.

    python recipes/study/train.py                  # run what is left of the grid, two at a time
    python recipes/study/train.py --variants cat --seeds 0 1 --jobs 1
    python recipes/study/train.py --status         # what is done, running, failed and left
    python recipes/study/train.py --variants critic_smooth_l2 cat_l2loss --seeds 0 1  # presets
    python recipes/study/train.py --launcher submitit_slurm --jobs 20  # a SLURM job array
    python recipes/study/train.py --launcher submitit_slurm --hydra hydra.launcher.partition=cpu

Each cell is an ordinary recipe run, ``python recipes/cat_frm.py profile=<profile>
loss.variant=<v> seed=<k>`` (eps 0.05, PGD step 0.01, 3 steps: the recipe's defaults), trained in
``runs/study/<v>_seed<k>/`` (checkpoints stay there) and, once finished, copied to
``results/study/<v>_seed<k>/`` (``record.json``, ``policy.pt``, ``critic.pt`` and, trained
against a learned adversary, ``training_adversary.pt``; never the checkpoint). A variant is one
of the paper's four (``loss.variant``) or a robust-FRM preset of ``recipes/robust/``
(``robust=<name>``, the screening of variants beyond the paper); its name is the cell's. A
finished cell is skipped; an interrupted one resumes from its checkpoint (the recipe does that
when the same command is run again). The cells run on a Hydra launcher
(`frm_recipes.grid`): ``--launcher joblib`` (the default) runs ``--jobs`` cells at once on this
machine with one torch thread each (``benchmarks/parallel_runs.py`` measures whether that beats
one two-thread run), ``submitit_slurm`` submits them as a SLURM job array of ``--jobs`` at a time.
Each cell's output goes to ``runs/study/<cell>.log``; a failed cell is listed by ``--status`` with
its error and does not stop the others.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from frm_recipes import grid
from frm_recipes.adversarial_training import TRAINING_ADVERSARY
from frm_recipes.cli import ArgumentParser, add_grid_arguments
from frm_recipes.config import CONFIG_DIR, ROOT, VARIANTS, load_config, profiles, robust_presets
from frm_recipes.runs import CHECKPOINT, CRITIC, POLICY, RECORD, cell_name, run_state

ARTIFACTS = (RECORD, POLICY, CRITIC, TRAINING_ADVERSARY)
"""The files a finished cell publishes (those it has: the adversary of adversarial training)."""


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


def cell_state(variant: str, seed: int, work: Path, results: Path) -> tuple[str, str | None]:
    """The cell's state (`frm_recipes.grid.STATES`) and its error (None unless ``failed``).

    ``done``: a finished record in ``results``; ``running``; ``failed``: its last job;
    ``partial``: a checkpoint to resume from; ``todo``.
    """
    name = cell_name(variant, seed)
    return grid.cell_state(work, name, run_state(results / name / RECORD, work / name / CHECKPOINT))


def status_lines(cells: list[tuple[str, int]], work: Path, results: Path) -> list[str]:
    """One line per state: which cells are done, running, failed (with errors), partial, left."""
    return grid.status_lines([(cell_name(*c), *cell_state(*c, work, results)) for c in cells])


def grid_cell(
    profile: str,
    variant: str,
    seed: int,
    work: Path,
    results: Path,
    threads: int | None,
    extra: list[str],
) -> grid.Cell:
    """One cell as a grid job: the recipe run, then its small files copied into ``results``."""
    name = cell_name(variant, seed)
    return grid.Cell(
        name=name,
        command=[
            str(CONFIG_DIR / "cat_frm.py"),
            *cell_overrides(profile, variant, seed, work, threads),
            *extra,
        ],
        publish=(str(work / name), str(results / name), list(ARTIFACTS)),
    )


def run_grid(
    cells: list[tuple[str, int]],
    *,
    profile: str,
    work: Path,
    results: Path,
    jobs: int,
    extra: list[str],
    launcher: str = "joblib",
    launcher_overrides: list[str] = (),
) -> int:
    """Train every cell not yet done on ``launcher``, ``jobs`` at a time; returns the failures."""
    threads = grid.default_threads(launcher, jobs)
    pending = [
        grid_cell(profile, *cell, work, results, threads, extra)
        for cell in cells
        if cell_state(*cell, work, results)[0] != "done"
    ]
    states = grid.launch(
        pending, work, launcher=launcher, jobs=jobs, threads=threads, extra=launcher_overrides
    )
    return sum(state["state"] != "done" for state in states.values())


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line; exit status 2 with one line on bad input."""
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), metavar="VARIANT")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--profile", default="driver")
    add_grid_arguments(parser, jobs=2)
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
        launcher=args.launcher,
        launcher_overrides=args.hydra,
    )
    for line in status_lines(cells, args.work, args.results):
        print(line)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
