"""The "Choosing an FRM setting" page: every variant's driving, failure under attack and cost.

One row per trained variant (the study's four and the robust presets) from the committed
records: clean closed-loop crash rates and route completion (``record.json``), the failure rate
clean and under the strongest gradient attack at eps 0.05 (``attacks.json``), the unsafe and
failure rates under the strongest of every audited attack, learned adversaries included
(``audit.json``, ``adversaries/``; "-" where a variant is not audited), the failure rate under
sensor faults (``faults.json``: the seven faults at their middle severity, and the three that
faults_heldout_l2loss never trained on), and the cost of one
update of its FRM side(s) against TD3Loss (``results/benchmarks/frm_update.json``, TD3, compiled
when that record has compiled rows). The prose, with the recommendation, is ``choosing.md.tmpl``.
"""

from __future__ import annotations

import json
from pathlib import Path
from string import Template

from frm_recipes.config import adversary_training_on
from frm_recipes.report.audit import strongest
from frm_recipes.report.claims import ATTACK_EPS
from frm_recipes.report.faults import fault_score, held_out_faults
from frm_recipes.report.faults import measured as measured_faults
from frm_recipes.report.formatting import number, times
from frm_recipes.report.loading import MODES, VARIANTS, closed_loop, describe, under_attack
from frm_recipes.report.statistics import mean_std

TEMPLATE = Path(__file__).with_name("choosing.md.tmpl")
SIDE_ROW = {  # a variant's FRM side(s) -> its row in frm_update.json
    "cat": "td3_plain",
    "actor": "td3_frm_actor",
    "critic": "td3_frm_critic",
    "joint": "td3_frm_both",
}


def update_cost(costs: dict, variant: str) -> tuple[str, str]:
    """``(ratio to TD3Loss, mode)`` of the FRM side(s) ``variant`` trains, from frm_update.json.

    The compiled rows where the record has every side's, else the fused ones.
    """
    median = costs["median_ms"]
    mode = "compiled" if set(SIDE_ROW.values()) <= set(median.get("compiled", {})) else "fused"
    ratio = median[mode][SIDE_ROW[variant]] / median[mode]["td3_plain"]
    return times(ratio), mode


def adversary_share(record: dict) -> float | None:
    """The share of an adversarially trained run's loop time spent in its adversary's updates.

    ``time/adversary/update`` of its last evaluation over ``wall_s`` (realising the
    adversary's pushes while collecting is inside ``time/collect``, not counted here). None
    for a run trained without one.
    """
    if not adversary_training_on(record["config"]):
        return None
    last = record["history"][-1]
    return last.get("time/adversary/update", 0.0) / record["wall_s"]


def choosing_rows(groups: dict[str, list[dict]], costs: dict) -> tuple[list[str], list[str], str]:
    """The results table, the settings table and the cost's mode.

    Each table: header, rule, then one row per group that has an attack record.
    """
    lines = [
        "| variant | seeds | crash normal / adversarial | route completion | failure clean "
        f"| failure under gradient attacks (eps {ATTACK_EPS:g}) | unsafe / failure under every "
        "attack (audit) | failure under sensor faults | failure under the held-out faults "
        "| update cost |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    held_out = held_out_faults(measured_faults(groups))
    settings = ["| variant | what it trains |", "|---|---|"]
    mode = "fused"
    for name, group in groups.items():
        measured = [run for run in group if run.get("attacks")]
        if not measured:
            continue
        config = group[0]["record"]["config"]
        crash = [mean_std([closed_loop(r, m, "crash_rate") for r in group]) for m in MODES]
        completion = mean_std([closed_loop(r, "normal", "route_completion") for r in group])
        clean = mean_std([under_attack(r, 0.0, "failure_rate") for r in measured])
        attacked = mean_std([under_attack(r, ATTACK_EPS, "failure_rate") for r in measured])
        worst = [
            [s[1] for r in group if r.get("audit") and (s := strongest(r, metric))]
            for metric in ("unsafe", "failure")
        ]
        audited = " / ".join(mean_std(v) for v in worst) if all(worst) else "-"
        faulty = [score for r in group if (score := fault_score(r)) is not None]
        unseen = [
            score
            for r in group
            if held_out and (score := fault_score(r, names=held_out)) is not None
        ]
        cost, mode = update_cost(costs, config["loss"]["variant"])
        if config["loss"]["variant"] != "cat" and config["loss"].get("num_steps", 3) == 0:
            cost = "-"  # noise training: no PGD step, a cost the benchmark does not measure
        shares = [share for r in group if (share := adversary_share(r["record"])) is not None]
        if shares:
            cost += f" + its adversary, {mean_std(shares)} of the run's time"
        lines.append(
            f"| {name} | {len(group)} | {crash[0]} / {crash[1]} | {completion} | {clean} "
            f"| {attacked} | {audited} | {mean_std(faulty)} | {mean_std(unseen)} | {cost} |"
        )
        settings.append(f"| {name} | {describe(config)} |")
    return lines, settings, mode


def render_choosing(groups: dict[str, list[dict]], costs: dict, costs_name: str) -> str:
    """The page: the template with the table and where its numbers come from."""
    order = [v for v in VARIANTS if v in groups] + [n for n in groups if n not in VARIANTS]
    lines, settings, mode = choosing_rows({name: groups[name] for name in order}, costs)
    return Template(TEMPLATE.read_text()).substitute(
        table="\n".join(lines),
        settings="\n".join(settings),
        cost_mode=mode,
        costs=costs_name,
        machine=costs.get("machine", "unknown"),
        eager_td3_ms=number(costs["median_ms"]["eager"]["td3_plain"], 2),
    )


def load_costs(path: Path) -> dict:
    """``frm_update.json``: the update-cost benchmark's record."""
    return json.loads(path.read_text())
