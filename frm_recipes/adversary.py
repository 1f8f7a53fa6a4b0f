"""Learned adversaries of the study's saved runs: where they live and how they are trained.

The trainer is the library's (`torchrl_frm.attacks.trainer`); this module places its output in
a run folder, ``<run>/adversaries/<settings.name>/`` (``adversary.pt`` and ``record.json``),
and reads it back.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule

from frm_recipes.runs import load_run, safe_load, write_json
from torchrl_frm.attacks import PolicyProbe
from torchrl_frm.attacks.trainer import (
    AdversarySettings,
    Victim,
    adversary_action_spec,
    evaluate_adversary,
    make_adversary_networks,
)
from torchrl_frm.attacks.trainer import train_adversary as train_in_memory
from torchrl_frm.audit import push_directions, strongest_attack

ADVERSARY = "adversary.pt"


def best_push(victim_run: Path) -> tuple[str, list[float]]:
    """``(angle, direction)``: the strongest fixed push against a run, by failure rate.

    Reads the ``directed`` section of ``<run>/audit.json`` (``recipes/study/audit_attacks.py``:
    the pushes of `torchrl_frm.audit.push_directions` at the evaluation PGD), strongest by the
    failure rate, mean of both modes (the rule of ``keep="best"``, ties by the audit's rule).
    """
    path = Path(victim_run) / "audit.json"
    directed = json.loads(path.read_text()).get("directed") if path.exists() else None
    if not directed:
        raise ValueError(
            f"{path} has no pushes: run recipes/study/audit_attacks.py {victim_run} "
            "--sections directed first"
        )
    angle = strongest_attack(directed, "failure")[0]
    return angle, push_directions(len(directed))[angle]


def adversary_dir(victim_run: Path, settings: AdversarySettings) -> Path:
    """``<victim run>/adversaries/<settings.name>``: where the adversary and its record go."""
    return Path(victim_run) / "adversaries" / settings.name


def run_victim(run_dir: Path) -> Victim:
    """The saved policy of a finished run, with its run's reward and scenario bank."""
    cfg, _, loss, _ = load_run(run_dir)
    return Victim(PolicyProbe(loss), dict(cfg["env"]["reward"]), cfg["env"]["bank_seed"])


def train_adversary(
    victim: Victim,
    settings: AdversarySettings,
    out: Path,
    *,
    name: str = "victim",
    progress: bool = True,
) -> dict:
    """Train with `torchrl_frm.attacks.trainer.train_adversary` and save it; returns the record.

    Writes ``out/adversary.pt`` and ``out/record.json`` (the record, with ``finished``).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    actor, record = train_in_memory(victim, settings, name=name, progress=progress)
    torch.save(actor.state_dict(), out / ADVERSARY)
    record["finished"] = True
    write_json(out / "record.json", record)
    return record


def train_run_adversary(victim_run: Path, settings: AdversarySettings) -> dict:
    """Train the adversary of ``settings`` against a saved run, into `adversary_dir`.

    A folder whose record says ``finished`` is skipped (its record is returned).
    """
    out = adversary_dir(victim_run, settings)
    record_path = out / "record.json"
    if record_path.exists():
        record = json.loads(record_path.read_text())
        if record.get("finished"):
            return record
    return train_adversary(run_victim(victim_run), settings, out, name=str(victim_run))


def load_adversary(victim_run: Path, settings: AdversarySettings) -> TensorDictModule:
    """The trained adversary actor of ``settings`` against ``victim_run`` (CPU)."""
    actor, _ = make_adversary_networks(adversary_action_spec(settings))
    actor.load_state_dict(safe_load(adversary_dir(victim_run, settings) / ADVERSARY))
    return actor


def remeasure_final(victim_run: Path, settings: AdversarySettings) -> dict:
    """Measure a finished adversary's ``final`` again (e.g. after the summary gained a metric).

    Loads ``adversary.pt``, runs CAT's protocol with the evaluation realiser of the settings
    it trained with (its record's), rewrites the record's ``final`` and ``final_eval_s``;
    returns the record. ``settings`` only names the adversary.
    """
    path = adversary_dir(victim_run, settings) / "record.json"
    record = json.loads(path.read_text())
    if not record.get("finished"):
        raise ValueError(f"{path} is not a finished adversary")
    settings = AdversarySettings(**record["settings"])
    start = time.perf_counter()
    actor = load_adversary(victim_run, settings)
    victim = run_victim(victim_run)
    torch.manual_seed(settings.seed)
    record["final"] = evaluate_adversary(victim, settings, actor, settings.evaluation_realiser())
    record["final_eval_s"] = time.perf_counter() - start
    write_json(path, record)
    return record
