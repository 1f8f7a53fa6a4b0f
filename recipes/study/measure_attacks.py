"""Behaviour under attack: each saved policy driven through CAT's protocol with attacked features.

    python recipes/study/measure_attacks.py results/study/cat_seed0 results/study/critic_seed0 ...
    python recipes/study/measure_attacks.py RUN --eps 0.05 --attacks action transfer --scenes 20

For every run, every attack of ``--attacks`` (``random``, ``action``: MAD, ``critic``: the policy's
own critic, ``transfer``: the critic of a cat run of another seed, ``<study>/cat_seed<k+1 mod
5>``, which did not train with this policy) and every eps of ``--eps``, the policy acts on
attacked observations (:class:`torchrl_frm.metrics.AttackedPolicy`, the evaluation PGD of
``--pgd-steps`` steps and ``--restarts`` restarts) through CAT's protocol on the first
``--scenes`` test scenes: a normal pass, then the adversarial pass generated against it. Per
mode: crash rate, route completion, failure rate (the episodes that do not arrive: crash, off
road or time-out) and the rest of the episode summary; eps 0 once, as the clean reference; and
per eps the strongest attack (the highest failure rate, the mean of both modes).

All the eps of an attack (and eps 0 with the first attack) drive in one batched rollout, one
row group of envs per eps (per-row radii: the evaluation PGD at the largest eps, its sign steps
scaled to each row's ball, which is the evaluation PGD at that row's eps).

Writes ``<run>/attacks.json`` after every attack, so a stopped measurement resumes where it
was; cells already there are skipped. It records the wall seconds of each attack's rollout and
the machine.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from frm_recipes.cli import ArgumentParser, check_run_folders
from frm_recipes.measurement import attack_rollout, strongest, transfer_source
from frm_recipes.runs import (
    CRITIC,
    load_run,
    missing_files,
    write_json,
)
from torchrl_frm.attacks import PolicyProbe
from torchrl_frm.envs import TEST_IDS
from torchrl_frm.machine import machine_label
from torchrl_frm.pgd import PGDConfig

ATTACKS = ("random", "action", "critic", "transfer")
EPS = (0.01, 0.02, 0.05, 0.1)


def measure_attacks(
    run_dir: Path,
    attacks: list[str],
    eps_values: list[float],
    scenes: int,
    config_for_eps,
    transfer_from: Path | None,
) -> dict:
    """Fill ``<run>/attacks.json`` with every missing (attack, eps) cell; returns its content.

    One rollout per attack covers its missing eps (and eps 0, the clean reference, with the
    first); ``seconds`` records each rollout's wall time, ``machine`` where it ran.
    """
    out_path = run_dir / "attacks.json"
    data = json.loads(out_path.read_text()) if out_path.exists() else {}
    data.setdefault("cells", {})
    data.setdefault("seconds", {})
    _, _, loss, _ = load_run(run_dir)
    scenario_ids = data.setdefault("scenario_ids", list(TEST_IDS)[:scenes])
    if len(scenario_ids) != scenes:
        raise ValueError(f"{out_path} was measured on {len(scenario_ids)} scenes, not {scenes}")
    probe = PolicyProbe(loss)
    judge = None
    if "transfer" in attacks:
        source = transfer_from or transfer_source(run_dir)
        data["transfer_from"] = str(source)
        judge = PolicyProbe(load_run(source)[2])
    unit = config_for_eps(max(eps_values))
    for attack in tqdm(attacks, desc=run_dir.name, unit="attack"):
        todo = [e for e in eps_values if f"{e:g}" not in data["cells"].get(attack, {})]
        clean = "clean" not in data
        if not todo and not clean:
            continue
        torch.manual_seed(0)
        start = time.perf_counter()
        group = [0.0] * clean + todo
        summaries = attack_rollout(run_dir, probe, judge, attack, group, scenario_ids, unit)
        data["seconds"][attack] = data["seconds"].get(attack, 0.0) + time.perf_counter() - start
        if clean:
            data["clean"] = summaries.pop(0.0)
        for eps, summary in summaries.items():
            data["cells"].setdefault(attack, {})[f"{eps:g}"] = summary
        data["strongest"] = {f"{e:g}": strongest(data["cells"], e) for e in eps_values}
        data["machine"] = machine_label()
        example = config_for_eps(0.05)
        data["pgd_at_eps_0.05"] = {f: getattr(example, f) for f in example.__dataclass_fields__}
        write_json(out_path, data)
    return data


def main(argv: list[str] | None = None) -> None:
    """Parse the command line and measure each run."""
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", type=Path)
    parser.add_argument("--attacks", nargs="+", default=list(ATTACKS), choices=ATTACKS)
    parser.add_argument("--eps", nargs="+", type=float, default=list(EPS))
    parser.add_argument("--scenes", type=int, default=100, help="the first n test scenes")
    parser.add_argument("--pgd-steps", type=int, default=20)
    parser.add_argument("--restarts", type=int, default=2)
    parser.add_argument("--transfer-from", type=Path, help="default: cat_seed<k+1 mod 5> beside")
    args = parser.parse_args(argv)
    if any(e <= 0 for e in args.eps):
        parser.error("--eps values must be > 0 (eps 0 is measured once, as the clean reference)")
    if not 1 <= args.scenes <= 100:
        parser.error("--scenes must be in [1, 100]")
    if args.pgd_steps < 1 or args.restarts < 0:
        parser.error("--pgd-steps must be >= 1 and --restarts >= 0")
    check_run_folders(parser, args.run_dirs)
    if args.transfer_from is not None and missing_files(args.transfer_from, (CRITIC,)):
        parser.error(f"{args.transfer_from} has no critic.pt")

    def config_for_eps(eps: float) -> PGDConfig:
        return PGDConfig.evaluation(eps, num_steps=args.pgd_steps, restarts=args.restarts)

    for run in args.run_dirs:
        try:
            measure_attacks(
                run, args.attacks, args.eps, args.scenes, config_for_eps, args.transfer_from
            )
        except ValueError as error:
            parser.error(str(error))
        print(f"wrote {run / 'attacks.json'}")


if __name__ == "__main__":
    main()
