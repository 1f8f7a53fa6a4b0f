"""Sensor faults: each saved policy driven through CAT's protocol with faulty sensors.

    python recipes/study/measure_faults.py results/study/cat_seed0 results/study/joint_seed0 ...
    python recipes/study/measure_faults.py RUN --faults latency --severities 0.1 0.5 --scenes 20

For every run and every fault of ``--faults`` (`torchrl_frm.envs.faults.FAULTS`: lidar beams lost,
lidar range noise, missed detections, detector position and speed noise, latency, ego speed bias,
ego heading noise) at each of its graded severities (`torchrl_frm.audit.SEVERITIES`, in
physical units, the highest chosen so that cat fails clearly), the policy drives the first
``--scenes`` test scenes through CAT's protocol: a normal pass, then the adversarial pass
generated against it; the clean policy once. Per mode: failure rate, crash rate, route
completion and the rest of the episode summary.

Every missing cell drives in one batched rollout (per-env severities, one row group of
``--scenes`` envs per fault and severity), written to ``<run>/faults.json`` (``--out``: another
file name); cells already there are skipped. It records the rollout's wall seconds and the
machine: the cost of one policy's measurement.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from frm_recipes.cli import ArgumentParser, check_run_folders
from frm_recipes.factories import make_scene_env
from frm_recipes.measurement import fault_rollout
from frm_recipes.runs import (
    POLICY,
    RECORD,
    load_networks,
    saved_config,
    write_json,
)
from torchrl_frm.audit import SEVERITIES
from torchrl_frm.envs import TEST_IDS
from torchrl_frm.envs.faults import FAULT_UNITS, FAULTS, MISS_DURATION
from torchrl_frm.machine import machine_label


def measure_faults(
    run_dir: Path, faults: dict[str, list], scenes: int, out_name: str = "faults.json"
) -> dict:
    """Fill ``<run>/<out_name>`` with every missing (fault, severity) cell; returns its content.

    Every missing cell (and the clean policy, once) drives in one batched rollout.
    """
    out_path = run_dir / out_name
    data = json.loads(out_path.read_text()) if out_path.exists() else {}
    scenario_ids = data.setdefault("scenario_ids", list(TEST_IDS)[:scenes])
    if len(scenario_ids) != scenes:
        raise ValueError(f"{out_path} was measured on {len(scenario_ids)} scenes, not {scenes}")
    cells = data.setdefault("cells", {})
    groups = [("clean", 0.0)] * ("clean" not in data) + [
        (name, severity)
        for name, severities in faults.items()
        for severity in severities
        if f"{severity:g}" not in cells.get(name, {})
    ]
    if not groups:
        return data
    cfg = saved_config(run_dir)
    actor, _ = load_networks(run_dir, cfg, make_scene_env(cfg, num_envs=1), critic=False)
    start = time.perf_counter()
    with torch.no_grad():
        summaries = fault_rollout(cfg, actor, groups, scenario_ids)
    seconds = time.perf_counter() - start
    for (name, severity), summary in summaries.items():
        if name == "clean":
            data["clean"] = summary
        else:
            cells.setdefault(name, {})[f"{severity:g}"] = summary
    data["units"] = dict(FAULT_UNITS)
    data["miss_duration"] = MISS_DURATION
    data.setdefault("rollouts", []).append(
        {"cells": len(groups), "envs": len(groups) * scenes, "seconds": seconds}
    )
    data["machine"] = machine_label()
    write_json(out_path, data)
    return data


def main(argv: list[str] | None = None) -> None:
    """Parse the command line and measure each run."""
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", type=Path)
    parser.add_argument("--faults", nargs="+", default=list(SEVERITIES), choices=list(FAULTS))
    parser.add_argument(
        "--severities", nargs="+", type=float, help="instead of SEVERITIES (one fault only)"
    )
    parser.add_argument("--scenes", type=int, default=100, help="the first n test scenes")
    parser.add_argument("--out", default="faults.json", help="the record's file name in each run")
    args = parser.parse_args(argv)
    if not 1 <= args.scenes <= 100:
        parser.error("--scenes must be in [1, 100]")
    if args.severities is not None and len(args.faults) != 1:
        parser.error("--severities needs exactly one --faults")
    if args.severities is not None and 0 in args.severities:
        parser.error("--severities must be non-zero (the clean policy is measured once)")
    check_run_folders(parser, args.run_dirs, (RECORD, POLICY))
    faults = {
        name: list(args.severities) if args.severities is not None else list(SEVERITIES[name])
        for name in args.faults
    }
    for run in args.run_dirs:
        try:
            measure_faults(run, faults, args.scenes, args.out)
        except ValueError as error:
            parser.error(str(error))
        print(f"wrote {run / args.out}")


if __name__ == "__main__":
    main()
