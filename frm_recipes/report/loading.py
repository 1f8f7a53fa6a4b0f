"""The study's records as the page reads them: runs per variant, and each run's figures.

A run is ``{"record": record.json, "robustness": robustness.json or None}`` (the latter written by
``recipes/study/measure.py``); a study is ``{variant: [run, ...]}`` over its ``<variant>_seed<k>``
folders.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

from frm_recipes.config import VARIANTS as RECIPE_VARIANTS
from frm_recipes.config import adversary_training_on
from frm_recipes.runs import RECORD, load_record, parse_cell_name
from torchrl_frm.audit import mode_mean, strongest_attack
from torchrl_frm.envs.faults import SensorFaults
from torchrl_frm.envs.observation import NAVIGATION_ENTRIES, OBSERVATION_LAYOUT

VARIANTS = tuple(RECIPE_VARIANTS)
"""The paper's four variants, in the page's order (``cat``: no FRM)."""
FRM = VARIANTS[1:]

MODES = ("normal", "adversarial")

BLOCKS = tuple(OBSERVATION_LAYOUT)
NAVIGATION = OBSERVATION_LAYOUT["navigation"]
COMPLETION, ROUTE_LEFT, SPEED_NEEDED = (
    NAVIGATION_ENTRIES[name] for name in ("completion", "route_left", "speed_needed")
)
EVAL_EPS = 0.05  # Table II's attack (measure.py --eps)


def run_files(folder: Path, record: dict) -> dict:
    """A run folder's records; None for each one not measured (``adversaries``: empty).

    ``record``; ``robustness``: ``robustness.json`` of ``recipes/study/measure.py``;
    ``attacks``: ``attacks.json`` of ``recipes/study/measure_attacks.py``; ``audit``:
    ``audit.json`` of ``recipes/study/audit_attacks.py``; ``faults``: ``faults.json`` of
    ``recipes/study/measure_faults.py``; ``metadrive``: ``metadrive.json`` of
    ``recipes/study/measure_metadrive.py``; ``adversaries``: the records of the run's finished
    learned adversaries (``adversaries/*/record.json``, a list).
    """
    robustness, attacks = folder / "robustness.json", folder / "attacks.json"
    audit, faults = folder / "audit.json", folder / "faults.json"
    metadrive = folder / "metadrive.json"
    adversaries = sorted((folder / "adversaries").glob("*/record.json"))
    return {
        "record": record,
        "robustness": json.loads(robustness.read_text()) if robustness.exists() else None,
        "attacks": json.loads(attacks.read_text()) if attacks.exists() else None,
        "audit": json.loads(audit.read_text()) if audit.exists() else None,
        "faults": json.loads(faults.read_text()) if faults.exists() else None,
        "metadrive": json.loads(metadrive.read_text()) if metadrive.exists() else None,
        "adversaries": [
            r for path in adversaries if (r := json.loads(path.read_text())).get("finished")
        ],
    }


def value_bias_of(run: dict) -> dict | None:
    """The run's ``value_bias`` section, or None (not measured, or measured before it existed)."""
    return (run["robustness"] or {}).get("value_bias")


def load_study(study: Path, variants: tuple[str, ...] = VARIANTS) -> dict[str, list[dict]]:
    """``variant -> [run]`` with each run's ``record`` and (if measured) ``robustness``."""
    runs: dict[str, list[dict]] = defaultdict(list)
    for folder in sorted(study.glob("*_seed*")):
        cell = parse_cell_name(folder.name)
        if cell is None or cell[0] not in variants or not (folder / RECORD).is_file():
            continue
        record = load_record(folder)
        if not record.get("finished"):
            continue
        runs[cell[0]].append({"seed": cell[1], **run_files(folder, record)})
    for variant in runs:
        runs[variant].sort(key=lambda run: run["seed"])
    return dict(runs)


def load_sweep(study: Path, runs: dict[str, list[dict]]) -> dict[float, list[dict]]:
    """``eps -> [run]`` of joint runs, the sweep's (``<study>/sweep/``) and the grid's.

    Each run is ``{"record", "robustness"}`` as in `load_study` (``robustness`` is None
    for a run ``measure.py`` has not measured).
    """
    by_eps: dict[float, list[dict]] = defaultdict(list)
    for path in sorted((study / "sweep").glob(f"*/{RECORD}")):
        record = load_record(path.parent)
        if record.get("finished") and record["config"]["loss"]["variant"] == "joint":
            by_eps[float(record["config"]["loss"]["eps"])].append(run_files(path.parent, record))
    for run in runs.get("joint", []):
        by_eps[float(run["record"]["config"]["loss"]["eps"])].append(run)
    return dict(sorted(by_eps.items()))


def closed_loop(run: dict, mode: str, metric: str) -> float:
    """A run's final figure (mean of its last evaluations)."""
    return float(run["record"]["final"][f"{mode}/{metric}"])


def table2_value(run: dict, metric: str) -> float | None:
    """A run's Table II value, or None when it was not measured."""
    robustness = run["robustness"]
    return None if robustness is None else float(robustness["table2"][metric])


def profile_of(run: dict) -> dict | None:
    """The run's ``gradient_profile`` and ``calibration`` sections merged, or None."""
    robustness = run["robustness"] or {}
    if "gradient_profile" not in robustness or "calibration" not in robustness:
        return None
    return {**robustness["gradient_profile"], **robustness["calibration"]}


def run_factor(run: dict, metric: str) -> float:
    """A run's ``mode/metric`` (record), ``value_bias_mean`` (calibration) or Table II metric."""
    if metric == "value_bias_mean":
        return float(value_bias_of(run)[metric])
    if "/" in metric:
        return float(run["record"]["final"][metric])
    return float(table2_value(run, metric))


def sweep_values(runs: list[dict], metric: str) -> list[float]:
    """One sweep metric (see `run_factor`) over runs, measured ones only for the critic's."""
    if metric == "value_bias_mean":
        runs = [run for run in runs if value_bias_of(run) is not None]
    elif "/" not in metric:
        runs = [run for run in runs if run["robustness"] is not None]
    return [run_factor(run, metric) for run in runs]


def pgd_step(config: dict) -> float:
    """A run's PGD step: ``loss.step_size``, or ``eps / loss.step_ratio`` when that was set."""
    loss = config["loss"]
    ratio = loss.get("step_ratio")
    return float(loss["step_size"]) if ratio is None else float(loss["eps"]) / ratio


def describe(config: dict) -> str:
    """A run's FRM settings in a few words, from its saved config."""
    loss = config["loss"]
    side = {"cat": "no FRM", "actor": "actor side", "critic": "critic side", "joint": "both sides"}
    parts = [side[loss["variant"]]]
    noise = loss.get("num_steps", 3) == 0 and loss.get("start", "zero") == "random"
    if loss["variant"] != "cat" and noise:
        parts = [
            f"{side[loss['variant']]} read uniform noise in the {loss.get('ball', 'linf')} "
            f"{float(loss['eps']):g} ball (no PGD step)"
        ]
    elif loss["variant"] != "cat":
        objectives = []
        if loss["variant"] in ("critic", "joint"):
            objective = loss.get("critic_objective", "worst")
            beta = f" beta {loss.get('critic_beta', 1.0):g}" if objective == "smooth" else ""
            objectives.append(f"critic {objective}{beta}")
        if loss["variant"] in ("actor", "joint"):
            objective = loss.get("actor_objective", "worst")
            beta = f" beta {loss.get('actor_beta', 1.0):g}" if objective == "smooth" else ""
            objectives.append(f"actor {objective}{beta}")
        parts.append(", ".join(objectives))
        parts.append(
            f"{loss.get('ball', 'linf')} {float(loss['eps']):g}, step {pgd_step(config):g}"
        )
        blocks = loss.get("perturb_blocks")
        parts.append("all features" if blocks is None else "perception blocks only")
    parts.append(f"TD loss {loss.get('loss_function', 'smooth_l1')}")
    faults = SensorFaults.from_dict(config.get("env", {}).get("faults"))
    if faults.active:
        split = "one fault per env" if config["env"].get("fault_split") else "all at once"
        parts.append(f"trained with sensor faults ({split})")
    if adversary_training_on(config):
        adversary = config["adversary_training"]
        parts.append(
            f"trained against a learned {adversary['parametrisation']} adversary "
            f"({adversary['schedule']}, {adversary['share']:g} of the envs, l_inf "
            f"{float(adversary['eps']):g})"
        )
    return "; ".join(parts)


def td_loss(group: list[dict]) -> str:
    """The TD loss a group of runs trained with (``smooth_l1`` for records without the key)."""
    return group[0]["record"]["config"]["loss"].get("loss_function", "smooth_l1")


def plain_cat(config: dict) -> bool:
    """Whether a run is plain cat: no FRM, no sensor faults, no learned adversary in training.

    The TD loss may be any: "cat with the same TD loss" is the plain cat of that loss.
    """
    faults = SensorFaults.from_dict(config.get("env", {}).get("faults"))
    return (
        config["loss"]["variant"] == "cat"
        and not faults.active
        and not adversary_training_on(config)
    )


def cat_baselines(groups: dict[str, list[dict]]) -> dict[str, str]:
    """``{TD loss: name}`` of the plain cat groups (`plain_cat`), one per TD loss.

    Chosen by their settings, whatever the groups' order; two plain cat groups with one TD loss
    are ambiguous and raise ``ValueError`` naming both.
    """
    baselines: dict[str, str] = {}
    for name, group in groups.items():
        if not group or not plain_cat(group[0]["record"]["config"]):
            continue
        loss = td_loss(group)
        if loss in baselines:
            raise ValueError(
                f"two plain cat groups train with the TD loss {loss}: {baselines[loss]} and {name}"
            )
        baselines[loss] = name
    return baselines


def attack_eps(run: dict) -> list[float]:
    """The eps a run's attack record has a strongest attack at, ascending (0: the clean run)."""
    record = run.get("attacks") or {}
    measured = sorted(float(e) for e, cell in record.get("strongest", {}).items() if cell)
    return [0.0, *measured] if measured and "clean" in record else []


def _audit_rerun(run: dict, eps: float) -> dict | None:
    """The audit's re-run of the gradient attacks (its ``page`` section) if it was at ``eps``."""
    audit = run.get("audit") or {}
    if not audit.get("page") or eps == 0 or audit.get("attack_eps") != eps:
        return None
    return audit["page"]


def under_attack(run: dict, eps: float, metric: str) -> float | None:
    """``metric`` (``normal/failure_rate``, ...) under the strongest attack at ``eps`` (0: clean).

    The strongest by failure (mean of both modes; `torchrl_frm.audit.strongest_attack`'s ties)
    of the gradient attacks at ``eps``: the audit's re-run where it re-ran them (it replaces the
    attack record's cells), else the attack record's cells. ``failure_rate`` alone: the mean of
    the two traffic modes. None where the run has no such measurement.
    """
    if eps == 0:
        cell = attack_cell(run, "clean", eps)
    else:
        rerun = _audit_rerun(run, eps)
        record = (run.get("attacks") or {}).get("cells", {})
        names = [n for n in rerun if n != "clean"] if rerun else list(record)
        attacks = {n: c for n in names if (c := attack_cell(run, n, eps)) is not None}
        found = strongest_attack(attacks, "failure")
        stored = (run.get("attacks") or {}).get("strongest", {}).get(f"{eps:g}")
        cell = stored if found is None else attacks[found[0]]  # a record of the choice alone
    if not cell:
        return None
    if metric == "failure_rate":
        return mode_mean(cell, "failure_rate")
    return float(cell[metric])


def attack_cell(run: dict, attack: str, eps: float) -> dict | None:
    """The summary of one (attack, eps) cell of a run, or None.

    ``attack="clean"``: the clean run, whatever ``eps`` (the audit's clean pass is the same,
    bit for bit). The audit's re-run of the gradient attacks replaces the attack record's cell
    where it re-ran that attack at ``eps``, so that every table, claim and figure reads one
    figure per attack.
    """
    record = run.get("attacks") or {}
    if attack == "clean":
        return record.get("clean")
    rerun = _audit_rerun(run, eps)
    if rerun is not None and attack in rerun:
        return rerun[attack]
    return (record.get("cells", {}).get(attack) or {}).get(f"{eps:g}")
