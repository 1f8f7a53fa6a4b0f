"""Run a W&B sweep config here, with no W&B server: W&B's own search engine picks each trial.

    python recipes/sweep_local.py                                   # recipes/sweep_eps.yaml
    python recipes/sweep_local.py --sweep my.yaml collector.total_frames=20000

``sweeps.next_run`` (the engine behind ``wandb sweep``) proposes the next point from the finished
trials; each trial is ``recipes/cat_frm.py`` with the proposed ``key=value`` overrides plus the
extra ones given here, in W&B offline mode unless ``WANDB_MODE`` says otherwise. A summary of
every trial goes to ``<output.dir>/sweep_<name>.json``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import sweeps
import yaml

from cli import ArgumentParser
from utils import load_config, run_name, write_json

HERE = Path(__file__).parent


def trial_overrides(proposal: sweeps.SweepRun) -> list[str]:
    """``key=value`` overrides of a proposed trial."""
    return [f"{key}={value['value']}" for key, value in proposal.config.items()]


def run_sweep(sweep_path: Path, extra: list[str], max_trials: int | None = None) -> list[dict]:
    """Run the sweep's trials one after another; returns one summary dict per trial."""
    sweep_config = yaml.safe_load(sweep_path.read_text())
    violations = sweeps.schema_violations_from_proposed_config(sweep_config)
    if violations:
        raise ValueError(f"{sweep_path} is not a valid sweep config: {violations}")
    metric = sweep_config.get("metric", {}).get("name")
    program = HERE / Path(sweep_config["program"]).name
    env = {**os.environ, "WANDB_MODE": os.environ.get("WANDB_MODE", "offline")}
    finished, summaries = [], []
    while max_trials is None or len(finished) < max_trials:
        proposal = sweeps.next_run(sweep_config, finished)
        if proposal is None:
            break
        overrides = trial_overrides(proposal) + list(extra)
        cfg = load_config(overrides)  # fails here, before the trial, on a bad key or value
        print(f"trial {len(finished) + 1}: {' '.join(overrides)}", flush=True)
        code = subprocess.run([sys.executable, str(program), *overrides], env=env).returncode
        record_path = Path(cfg["output"]["dir"]) / run_name(cfg) / "record.json"
        record = json.loads(record_path.read_text()) if record_path.exists() else {}
        # the run's final figure: the mean of its last evaluations, keyed without "eval/"
        value = (record.get("final") or {}).get(metric.removeprefix("eval/"))
        state = sweeps.RunState.finished if code == 0 else sweeps.RunState.failed
        finished.append(
            sweeps.SweepRun(
                name=run_name(cfg),
                config=proposal.config,
                state=state,
                summaryMetrics={} if value is None else {metric: value},
            )
        )
        summaries.append(
            {"overrides": overrides, "exit_code": code, "record": str(record_path), metric: value}
        )
    name = sweep_config.get("name", sweep_path.stem)
    out_dir = Path(load_config(list(extra))["output"]["dir"])
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / f"sweep_{name}.json", {"sweep": sweep_config, "trials": summaries})
    for summary in summaries:
        print(f"{metric}={summary[metric]}  {' '.join(summary['overrides'])}")
    return summaries


def main(argv: list[str] | None = None) -> None:
    """Command line entry point."""
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweep", type=Path, default=HERE / "sweep_eps.yaml")
    parser.add_argument("--max-trials", type=int, default=None)
    parser.add_argument("overrides", nargs="*", help="section.key=value passed to every trial")
    args = parser.parse_args(argv)
    if not args.sweep.is_file():
        parser.error(f"no sweep file at {args.sweep}")
    try:
        load_config(args.overrides)
    except ValueError as error:
        parser.error(str(error))
    failed = [
        s for s in run_sweep(args.sweep, args.overrides, args.max_trials) if s["exit_code"] != 0
    ]
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
