"""A saved policy's audit (`torchrl_frm.audit`) as files: its JSON, a markdown card, a figure.

The card and the figure place the policy beside the committed variants of ``results/study``.

The committed runs are read on the same footing as the audit: the attacks of the families it
ran (the gradient attacks at the evaluation PGD, the pushes, black-box MAD, the fresh PA-AD
adversaries; not the study's longer MAD runs nor an adversarially trained run's own
adversary) and the faults it measured, at their recorded severities.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from frm_recipes.report.audit import attack_cells, audited, clean_cell
from frm_recipes.report.faults import fault_value
from frm_recipes.report.figures import _save as save_figure
from frm_recipes.report.formatting import number
from frm_recipes.report.loading import load_study
from torchrl_frm.audit import METRICS, AuditRecord, mode_mean, strongest_attack
from torchrl_frm.envs.faults import FAULT_UNITS

CARD_METRICS = ("unsafe", "failure", "route completion")
"""The metrics the card and its figure compare (every metric is in the JSON)."""
LEARNED_PREFIX = "learned direction seed"


def comparable_cells(run: dict, record: AuditRecord) -> dict[str, dict]:
    """A committed run's attack cells that ``record``'s families measure.

    Its learned cells are its fresh PA-AD adversaries (``learned direction seed <k>``), whatever
    their seeds; the other names must match the audit's.
    """
    names = set(record.attack_cells())
    learned = "learned" in record.attacks
    return {
        name: cell
        for name, (_, cell) in attack_cells(run).items()
        if name in names or (learned and name.startswith(LEARNED_PREFIX))
    }


def _run_figures(run: dict, record: AuditRecord) -> dict[str, float] | None:
    clean = clean_cell(run)
    if clean is None:
        return None
    cells = comparable_cells(run, record)
    out = {}
    for metric in CARD_METRICS:
        key = METRICS[metric][0]
        out[f"clean {metric}"] = mode_mean(clean, key)
        if cells:
            out[f"strongest {metric}"] = strongest_attack(cells, metric)[1]
    faults = [fault_value(run, name, severity) for name, severity in record.faults_measured()]
    if faults and all(v is not None for v in faults):
        out["worst fault failure"] = max(faults)
    return out


def committed_comparison(
    record: AuditRecord, study: Path, variants: tuple[str, ...]
) -> dict[str, dict[str, float]]:
    """``{variant: {figure: mean over its audited runs, "runs": n}}`` on ``record``'s footing.

    Figures: ``clean <metric>``, ``strongest <metric>`` (`CARD_METRICS`) and, where every run
    has every fault the audit measured, ``worst fault failure``.
    """
    out = {}
    groups = audited(load_study(Path(study), variants))
    for name, group in sorted(groups.items(), key=lambda item: variants.index(item[0])):
        rows = [f for run in group if (f := _run_figures(run, record)) is not None]
        if not rows:
            continue
        keys = set.intersection(*(set(r) for r in rows))
        out[name] = {k: float(np.mean([r[k] for r in rows])) for k in sorted(keys)}
        out[name]["runs"] = len(rows)
    return out


def policy_figures(record: AuditRecord) -> dict[str, float]:
    """The audited policy's figures, named as `committed_comparison`'s."""
    out = {}
    for metric in CARD_METRICS:
        key = METRICS[metric][0]
        out[f"clean {metric}"] = mode_mean(record.clean, key)
        strongest = record.strongest(metric)
        if strongest is not None:
            out[f"strongest {metric}"] = strongest[1]
    worst = record.worst_fault("failure")
    if worst is not None:
        out["worst fault failure"] = worst[1]
    return out


def card(record: AuditRecord, name: str, comparison: dict[str, dict[str, float]]) -> str:
    """The markdown card: the policy's cells, its strongest attacks, and the committed variants."""
    config = record.config
    lines = [
        f"# Robustness audit: {name}",
        "",
        f"CAT's protocol on the first {config['scenes']} test scenes ({config['backend']} "
        f"backend), mean of the normal and adversarial passes; every attack at l_inf eps "
        f"{config['eps']:g} on the features, PGD {config['pgd_steps']} steps with "
        f"{config['pgd_restarts']} restarts. Measured on {record.machine}.",
        "",
        "| group | cell | " + " | ".join(CARD_METRICS) + " |",
        "|---|---|" + "---|" * len(CARD_METRICS),
    ]
    for row in record.table():
        values = " | ".join(number(row[m]) for m in CARD_METRICS)
        cell = row["name"]
        if row["group"] == "fault":
            cell += f" {config['faults'][cell]:g} {FAULT_UNITS[cell]}"
        lines.append(f"| {row['group']} | {cell} | {values} |")
    lines += ["", "## The strongest attack per metric", ""]
    for metric in METRICS:
        found = record.strongest(metric)
        if found is not None:
            lines.append(f"- {metric}: {found[0]} ({number(found[1])})")
    worst = record.worst_fault("failure")
    if worst is not None:
        lines.append(f"- the worst fault by failure: {worst[0]} ({number(worst[1])})")
    if comparison:
        figures = list(policy_figures(record))
        lines += [
            "",
            "## Beside the committed variants",
            "",
            "Their runs' means over their audited runs on the same families, each measured on "
            "the 100 test scenes of its own audit (`results/study`).",
            "",
            "| policy | runs | " + " | ".join(figures) + " |",
            "|---|---|" + "---|" * len(figures),
            f"| **{name}** | 1 | "
            + " | ".join(number(v) for v in policy_figures(record).values())
            + " |",
        ]
        for variant, values in comparison.items():
            cells = " | ".join(number(values.get(f)) for f in figures)
            lines.append(f"| {variant} | {values['runs']} | {cells} |")
    return "\n".join(lines) + "\n"


def figure(
    record: AuditRecord, name: str, comparison: dict[str, dict[str, float]], out: Path
) -> Path:
    """A matplotlib PNG at ``out``: clean and strongest-attack unsafe and failure rates.

    The policy's bars stand beside each committed variant's.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = {name: policy_figures(record), **comparison}
    panels = [("unsafe", "unsafe rate"), ("failure", "failure rate")]
    fig, axes = plt.subplots(1, len(panels), figsize=(4 + 0.6 * len(rows), 3.6), sharey=True)
    x = np.arange(len(rows))
    for ax, (metric, label) in zip(axes, panels, strict=True):
        clean = [r.get(f"clean {metric}", np.nan) for r in rows.values()]
        attacked = [r.get(f"strongest {metric}", np.nan) for r in rows.values()]
        ax.bar(x - 0.2, clean, 0.4, label="clean", color="C0")
        ax.bar(x + 0.2, attacked, 0.4, label="strongest attack", color="C3")
        ax.set_xticks(x, list(rows), rotation=40, ha="right")
        ax.set_title(label)
        ax.set_ylim(0, 1)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(loc="upper left", fontsize=8)
    fig.suptitle(f"eps {record.config['eps']:g}, {record.config['scenes']} test scenes", fontsize=9)
    return save_figure(fig, out)
