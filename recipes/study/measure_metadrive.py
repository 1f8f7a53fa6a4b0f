"""Transfer to MetaDrive: saved policies on MetaDrive's physics beside the batched simulator.

    python recipes/study/measure_metadrive.py results/reference/driver_seed0 results/study/cat_seed0
    python recipes/study/measure_metadrive.py RUN --sections clean mad --scenes 20

Every section drives CAT's protocol (a normal pass, then the adversarial pass generated against
it) on the first ``--scenes`` test scenes, once on the batched simulator and once on MetaDrive
(``make_driving_env("metadrive")``, reactive background traffic), with the same policy, PGD
and scenes, and records each cell's summary in ``<run>/metadrive.json``:

- ``clean``: no attack;
- ``mad``: MAD at eps 0.05 (the evaluation PGD: 20 sign steps, 2 restarts);
- ``directed``: the audit's 8 pushes along fixed directions of [acceleration, steering];
- ``learned``: each finished learned adversary of the run (``<run>/adversaries/*``, trained on
  the batched simulator), its direction realised by the evaluation PGD.

A cell already in the record is skipped; the record is written after each, with the seconds each
took and the machine.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from frm_recipes.adversary import load_adversary
from frm_recipes.cli import ArgumentParser, check_run_folders
from frm_recipes.measurement import attack_rollout, directed_rollout, scene_envs
from frm_recipes.runs import (
    load_run,
    saved_config,
    write_json,
)
from torchrl_frm.attacks import PolicyProbe
from torchrl_frm.attacks.trainer import AdversarySettings
from torchrl_frm.audit import families, push_directions
from torchrl_frm.envs import TEST_IDS
from torchrl_frm.machine import machine_label
from torchrl_frm.pgd import PGDConfig

SECTIONS = ("clean", "mad", "directed", "learned")
BACKENDS = ("batched", "metadrive")
EPS = 0.05
RECORD_NAME = "metadrive.json"


def finished_adversaries(run_dir: Path) -> list[AdversarySettings]:
    """The settings of the run's learned adversaries whose training finished."""
    found = []
    for record in sorted((run_dir / "adversaries").glob("*/record.json")):
        data = json.loads(record.read_text())
        if data.get("finished"):
            found.append(AdversarySettings(**data["settings"]))
    return found


def learned_rollout(
    run_dir: Path, probe: PolicyProbe, settings: AdversarySettings, scenario_ids, backend: str
) -> dict:
    """CAT's protocol with a learned adversary attacking the run's policy on ``backend``."""
    make_env = scene_envs(saved_config(run_dir), backend)
    adversary = load_adversary(run_dir, settings)
    return families.learned_rollout(make_env, probe, adversary, settings, scenario_ids)


def measure(run_dir: Path, sections: list[str], scenes: int) -> dict:
    """Fill ``<run>/metadrive.json`` with every missing cell; returns its content."""
    out_path = run_dir / RECORD_NAME
    data = json.loads(out_path.read_text()) if out_path.exists() else {}
    scenario_ids = data.setdefault("scenario_ids", list(TEST_IDS)[:scenes])
    if len(scenario_ids) != scenes:
        raise ValueError(f"{out_path} was measured on {len(scenario_ids)} scenes, not {scenes}")
    data.setdefault("traffic", "reactive")
    data.setdefault("eps", EPS)
    data.setdefault("seconds", {})
    probe = PolicyProbe(load_run(run_dir)[2])
    config = PGDConfig.evaluation(EPS)
    cells = [(backend, section) for section in sections for backend in BACKENDS]
    for backend, section in tqdm(cells, desc=run_dir.name):
        results = data.setdefault(backend, {})
        if section in results:
            continue
        torch.manual_seed(0)
        start = time.perf_counter()
        if section == "clean":
            cell = attack_rollout(
                run_dir, probe, None, "random", [0.0], scenario_ids, config, backend
            )[0.0]
        elif section == "mad":
            cell = attack_rollout(
                run_dir, probe, None, "action", [EPS], scenario_ids, config, backend
            )[EPS]
        elif section == "directed":
            cell = directed_rollout(
                run_dir, probe, push_directions(), scenario_ids, config, backend
            )
        else:
            adversaries = finished_adversaries(run_dir)
            if not adversaries:
                continue  # no finished adversary: nothing to record
            cell = {
                s.name: learned_rollout(run_dir, probe, s, scenario_ids, backend)
                for s in adversaries
            }
        results[section] = cell
        data["seconds"][f"{backend}/{section}"] = time.perf_counter() - start
        data["machine"] = machine_label()
        write_json(out_path, data)
    return data


def main(argv: list[str] | None = None) -> None:
    """Parse the command line and measure each run."""
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", type=Path)
    parser.add_argument("--sections", nargs="+", default=list(SECTIONS), choices=SECTIONS)
    parser.add_argument("--scenes", type=int, default=100, help="the first n test scenes")
    args = parser.parse_args(argv)
    if not 1 <= args.scenes <= len(TEST_IDS):
        parser.error(f"--scenes must be in [1, {len(TEST_IDS)}]")
    check_run_folders(parser, args.run_dirs)
    for run in args.run_dirs:
        try:
            measure(run, args.sections, args.scenes)
        except ValueError as error:
            parser.error(str(error))
        print(f"wrote {run / RECORD_NAME}")


if __name__ == "__main__":
    main()
