"""Run a W&B sweep config here, with no W&B server: W&B's own search engine picks each trial.

    python recipes/sweep_local.py                                   # recipes/sweep_eps.yaml
    python recipes/sweep_local.py --sweep my.yaml collector.total_frames=20000
    python recipes/sweep_local.py --sweep recipes/study/sweep_eps.yaml --jobs 2 threads=1
    python recipes/sweep_local.py --sweep recipes/study/sweep_eps.yaml --status threads=1

``sweeps.next_run`` (the engine behind ``wandb sweep``) proposes the next point from the finished
trials; each trial is ``recipes/cat_frm.py`` with the proposed ``key=value`` overrides plus the
extra ones given here, in W&B offline mode unless ``WANDB_MODE`` says otherwise. A summary of
every trial goes to ``<output.dir>/sweep_<name>.json``, beside the trials' runs (``output.dir``
may be a sweep parameter, as in ``study/sweep_eps.yaml``).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import sweeps
import yaml

from frm_recipes.cli import ArgumentParser
from frm_recipes.config import CONFIG_DIR, ROOT, load_config
from frm_recipes.runs import (
    CHECKPOINT,
    RECORD,
    load_record,
    run_name,
    run_state,
    state_lines,
    write_json,
)

POLL_SECONDS = 1.0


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
    """One line per state of a grid sweep's trials (done, partial, left): their run names."""
    states = []
    for overrides in grid_trials(yaml.safe_load(sweep_path.read_text()), extra):
        cfg = load_config(overrides)
        run_dir = Path(cfg["output"]["dir"]) / run_name(cfg)
        states.append((run_dir.name, run_state(run_dir / RECORD, run_dir / CHECKPOINT)))
    return state_lines(states)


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
    sweep_path: Path, extra: list[str], max_trials: int | None = None, jobs: int = 1
) -> list[dict]:
    """Run the sweep's trials, ``jobs`` at a time; returns one summary dict per trial, in order.

    A trial proposed while others run sees them as running (the grid skips their points). A
    trial whose run already finished is skipped by the recipe, and an interrupted one resumes
    from its checkpoint, so a stopped sweep goes on when started again.
    """
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    sweep_config = yaml.safe_load(sweep_path.read_text())
    violations = sweeps.schema_violations_from_proposed_config(sweep_config)
    if violations:
        raise ValueError(f"{sweep_path} is not a valid sweep config: {violations}")
    metric = sweep_config.get("metric", {}).get("name")
    program = ROOT / sweep_config["program"]
    env = {**os.environ, "WANDB_MODE": os.environ.get("WANDB_MODE", "offline")}
    finished: list[sweeps.SweepRun] = []
    summaries: dict[int, dict] = {}
    running: dict[int, tuple[subprocess.Popen, sweeps.SweepRun, dict, list[str]]] = {}
    exhausted = False
    while running or not exhausted:
        while not exhausted and len(running) < jobs:
            if max_trials is not None and len(finished) + len(running) >= max_trials:
                exhausted = True
                break
            pending = [
                sweeps.SweepRun(name=str(i), config=p.config, state=sweeps.RunState.running)
                for i, (_, p, _, _) in running.items()
            ]
            proposal = sweeps.next_run(sweep_config, finished + pending)
            if proposal is None:
                exhausted = True
                break
            overrides = trial_overrides(proposal) + list(extra)
            cfg = load_config(overrides)  # fails here, before the trial, on a bad key or value
            index = len(finished) + len(running)
            print(f"trial {index + 1}: {' '.join(overrides)}", flush=True)
            process = subprocess.Popen([sys.executable, str(program), *overrides], env=env)
            running[index] = (process, proposal, cfg, overrides)
        done = [i for i, (process, *_) in running.items() if process.poll() is not None]
        if not done:
            time.sleep(POLL_SECONDS)
        for index in done:
            process, proposal, cfg, overrides = running.pop(index)
            run, summaries[index] = trial_summary(
                proposal, cfg, overrides, process.returncode, metric
            )
            finished.append(run)
    ordered = [summaries[i] for i in sorted(summaries)]
    name = sweep_config.get("name", sweep_path.stem)
    # beside the trials' runs (output.dir may be a sweep parameter), else in the default folder
    trial_dirs = {Path(summary["record"]).parents[1] for summary in ordered}
    out_dir = (
        trial_dirs.pop()
        if len(trial_dirs) == 1
        else Path(load_config(list(extra))["output"]["dir"])
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / f"sweep_{name}.json", {"sweep": sweep_config, "trials": ordered})
    for summary in ordered:
        print(f"{metric}={summary[metric]}  {' '.join(summary['overrides'])}")
    return ordered


def main(argv: list[str] | None = None) -> None:
    """Command line entry point."""
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweep", type=Path, default=CONFIG_DIR / "sweep_eps.yaml")
    parser.add_argument("--max-trials", type=int, default=None)
    parser.add_argument(
        "--jobs", type=int, default=1, help="trials at once (with threads=1: one per core)"
    )
    parser.add_argument(
        "--status", action="store_true", help="print which trials are done, partial, left; run none"
    )
    parser.add_argument("overrides", nargs="*", help="section.key=value passed to every trial")
    args = parser.parse_args(argv)
    if not args.sweep.is_file():
        parser.error(f"no sweep file at {args.sweep}")
    if args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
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
        for s in run_sweep(args.sweep, args.overrides, args.max_trials, args.jobs)
        if s["exit_code"] != 0
    ]
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
