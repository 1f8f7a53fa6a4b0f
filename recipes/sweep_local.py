"""Run a W&B sweep config here, with no W&B server: W&B's own search engine picks each trial.

    python recipes/sweep_local.py                                   # recipes/sweep_eps.yaml
    python recipes/sweep_local.py --sweep my.yaml collector.total_frames=20000
    python recipes/sweep_local.py --sweep recipes/study/sweep_eps.yaml --jobs 2 threads=1
    python recipes/sweep_local.py --sweep recipes/study/sweep_eps.yaml --status threads=1
    python recipes/sweep_local.py --launcher submitit_slurm --jobs 8   # trials as SLURM jobs

``sweeps.next_run`` (the engine behind ``wandb sweep``) proposes the next point from the finished
trials; each trial is ``recipes/cat_frm.py`` with the proposed ``key=value`` overrides plus the
extra ones given here, in W&B offline mode unless ``WANDB_MODE`` says otherwise. The trials run on
a Hydra launcher (`frm_recipes.grid`; ``--launcher joblib``, the default: ``--jobs`` at once on
this machine, one torch thread each: ``threads=1`` says so in the run's config and name too, as
the study's sweep did), a grid sweep's trials in one launch, a random or Bayesian
one's ``--jobs`` at a time (each batch proposed from the trials finished before it). Each trial's
output goes to ``<output.dir>/<run name>.log``. A summary of every trial goes to
``<output.dir>/sweep_<name>.json``, beside the trials' runs (``output.dir`` may be a sweep
parameter, as in ``study/sweep_eps.yaml``).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import sweeps
import yaml

from frm_recipes import grid
from frm_recipes.cli import ArgumentParser, add_grid_arguments
from frm_recipes.config import CONFIG_DIR, ROOT, load_config
from frm_recipes.runs import (
    CHECKPOINT,
    RECORD,
    load_record,
    run_name,
    run_state,
    write_json,
)


def trial_overrides(proposal: sweeps.SweepRun) -> list[str]:
    """``key=value`` overrides of a proposed trial."""
    return [f"{key}={value['value']}" for key, value in proposal.config.items()]


def grid_trials(sweep_config: dict, extra: list[str]) -> list[list[str]]:
    """Every trial of a grid sweep, in the engine's order: each one's ``key=value`` overrides."""
    if sweep_config.get("method") != "grid":
        raise ValueError(
            f"only a grid sweep has a fixed list of trials, not {sweep_config.get('method')!r}"
        )
    proposed: list[sweeps.SweepRun] = []
    while (proposal := sweeps.next_run(sweep_config, proposed)) is not None:
        proposed.append(
            sweeps.SweepRun(
                name=str(len(proposed)), config=proposal.config, state=sweeps.RunState.finished
            )
        )
    return [trial_overrides(run) + list(extra) for run in proposed]


def status_lines(sweep_path: Path, extra: list[str]) -> list[str]:
    """One line per state of a grid sweep's trials (`frm_recipes.grid.STATES`): run names."""
    states = []
    for overrides in grid_trials(yaml.safe_load(sweep_path.read_text()), extra):
        cfg = load_config(overrides)
        run_dir = Path(cfg["output"]["dir"]) / run_name(cfg)
        own = run_state(run_dir / RECORD, run_dir / CHECKPOINT)
        states.append((run_dir.name, *grid.cell_state(run_dir.parent, run_dir.name, own)))
    return grid.status_lines(states)


def trial_summary(
    proposal: sweeps.SweepRun, cfg: dict, overrides: list[str], code: int, metric: str
) -> tuple[sweeps.SweepRun, dict]:
    """The finished trial as W&B's engine sees it, and its summary for ``sweep_<name>.json``."""
    run_dir = Path(cfg["output"]["dir"]) / run_name(cfg)
    record_path = run_dir / RECORD
    record = load_record(run_dir) if record_path.exists() else {}
    # the run's final figure: the mean of its last evaluations, keyed without "eval/"
    value = (record.get("final") or {}).get(metric.removeprefix("eval/"))
    run = sweeps.SweepRun(
        name=run_name(cfg),
        config=proposal.config,
        state=sweeps.RunState.finished if code == 0 else sweeps.RunState.failed,
        summaryMetrics={} if value is None else {metric: value},
    )
    return run, {
        "overrides": overrides,
        "exit_code": code,
        "record": str(record_path),
        metric: value,
    }


def run_sweep(
    sweep_path: Path,
    extra: list[str],
    max_trials: int | None = None,
    jobs: int = 1,
    launcher: str = "joblib",
    hydra_overrides: list[str] = (),
) -> list[dict]:
    """Run the sweep's trials on ``launcher``, ``jobs`` at a time; one summary dict per trial.

    A grid's trials are proposed at once and launched together; other methods propose
    ``jobs`` trials per batch, each seeing the earlier batches' results (and the trials of its
    own batch as running). A trial whose run already finished is skipped by the recipe, and an
    interrupted one resumes from its checkpoint, so a stopped sweep goes on when started again.
    """
    grid.launcher_overrides(launcher, jobs)  # fails here on a bad launcher or jobs
    sweep_config = yaml.safe_load(sweep_path.read_text())
    violations = sweeps.schema_violations_from_proposed_config(sweep_config)
    if violations:
        raise ValueError(f"{sweep_path} is not a valid sweep config: {violations}")
    metric = sweep_config.get("metric", {}).get("name")
    program = ROOT / sweep_config["program"]
    env = {"WANDB_MODE": os.environ.get("WANDB_MODE", "offline")}
    batch_size = None if sweep_config.get("method") == "grid" else jobs
    finished: list[sweeps.SweepRun] = []
    summaries: list[dict] = []
    while max_trials is None or len(finished) < max_trials:
        batch: list[tuple[sweeps.SweepRun, dict, list[str]]] = []
        while batch_size is None or len(batch) < batch_size:
            if max_trials is not None and len(finished) + len(batch) >= max_trials:
                break
            pending = [
                sweeps.SweepRun(name=str(i), config=p.config, state=sweeps.RunState.running)
                for i, (p, _, _) in enumerate(batch)
            ]
            proposal = sweeps.next_run(sweep_config, finished + pending)
            if proposal is None:
                break
            overrides = trial_overrides(proposal) + list(extra)
            cfg = load_config(overrides)  # fails here, before any trial, on a bad key or value
            print(f"trial {len(finished) + len(batch) + 1}: {' '.join(overrides)}", flush=True)
            batch.append((proposal, cfg, overrides))
        if not batch:
            break
        states = _launch_trials(batch, program, env, launcher, jobs, hydra_overrides)
        for proposal, cfg, overrides in batch:
            state = states[run_name(cfg)]
            run, summary = trial_summary(
                proposal, cfg, overrides, state.get("exit_code", -1), metric
            )
            finished.append(run)
            summaries.append(summary)
    name = sweep_config.get("name", sweep_path.stem)
    # beside the trials' runs (output.dir may be a sweep parameter), else in the default folder
    trial_dirs = {Path(summary["record"]).parents[1] for summary in summaries}
    out_dir = (
        trial_dirs.pop()
        if len(trial_dirs) == 1
        else Path(load_config(list(extra))["output"]["dir"])
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / f"sweep_{name}.json", {"sweep": sweep_config, "trials": summaries})
    for summary in summaries:
        print(f"{metric}={summary[metric]}  {' '.join(summary['overrides'])}")
    return summaries


def _launch_trials(
    batch: list[tuple[sweeps.SweepRun, dict, list[str]]],
    program: Path,
    env: dict[str, str],
    launcher: str,
    jobs: int,
    hydra_overrides: list[str],
) -> dict[str, dict]:
    """Launch a batch of trials; returns each run name's final state.

    Each trial's log and state go beside its run, in its ``output.dir``.
    """
    by_folder: dict[Path, list[grid.Cell]] = {}
    for _, cfg, overrides in batch:
        cell = grid.Cell(name=run_name(cfg), command=[str(program), *overrides], env=env)
        by_folder.setdefault(Path(cfg["output"]["dir"]), []).append(cell)
    states = {}
    for folder, cells in by_folder.items():
        states.update(
            grid.launch(cells, folder, launcher=launcher, jobs=jobs, extra=hydra_overrides)
        )
    return states


def main(argv: list[str] | None = None) -> None:
    """Command line entry point."""
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweep", type=Path, default=CONFIG_DIR / "sweep_eps.yaml")
    parser.add_argument("--max-trials", type=int, default=None)
    add_grid_arguments(parser, jobs=1, what="trials")
    parser.add_argument(
        "--status", action="store_true", help="print which trials are done, partial, left; run none"
    )
    parser.add_argument("overrides", nargs="*", help="section.key=value passed to every trial")
    args = parser.parse_args(argv)
    if not args.sweep.is_file():
        parser.error(f"no sweep file at {args.sweep}")
    try:
        load_config(args.overrides)
    except ValueError as error:
        parser.error(str(error))
    if args.status:
        try:
            print("\n".join(status_lines(args.sweep, args.overrides)))
        except ValueError as error:
            parser.error(str(error))
        return
    failed = [
        s
        for s in run_sweep(
            args.sweep, args.overrides, args.max_trials, args.jobs, args.launcher, args.hydra
        )
        if s["exit_code"] != 0
    ]
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
