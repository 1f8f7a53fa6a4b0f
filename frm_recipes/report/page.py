"""The results page: the template's blocks filled with the study's tables, figures and verdicts.

The prose lives in ``results.md.tmpl`` beside this module: blocks that start at a line
``<!-- block NAME -->``, each with ``$placeholders``. `render` computes the values, keeps
the blocks whose every placeholder has one (a section without data is left out) and joins their
lines. Deterministic: the same records give the same page and figures byte for byte.
"""

from __future__ import annotations

import re
from pathlib import Path
from string import Template

import numpy as np

from frm_recipes.curves import plot as plot_curves
from frm_recipes.report import audit, faults, figures, tables, transfer
from frm_recipes.report.claims import ATTACK_EPS, attack_claims, claim_rows, claims
from frm_recipes.report.loading import VARIANTS, load_sweep, value_bias_of
from frm_recipes.report.statistics import SEED

TEMPLATE = Path(__file__).with_name("results.md.tmpl")
BLOCK = re.compile(r"^<!-- block (\w+) -->$", re.MULTILINE)


def template_blocks(text: str) -> list[tuple[str, Template]]:
    """``(name, template)`` of each block, in order (the text before the first is a comment)."""
    parts = BLOCK.split(text)
    return [
        (name, Template(body.removeprefix("\n").removesuffix("\n")))
        for name, body in zip(parts[1::2], parts[2::2], strict=True)
    ]


def fill(blocks: list[tuple[str, Template]], values: dict[str, str]) -> str:
    """The blocks whose placeholders all have values, substituted and joined line by line."""
    kept = []
    for _, template in blocks:
        names = {m["named"] or m["braced"] for m in template.pattern.finditer(template.template)}
        if names <= values.keys():
            kept.append(template.substitute(values))
    return "\n".join(kept)


def _relative(path: Path, page: Path) -> str:
    return str(path.resolve().relative_to(page.resolve().parent))


def _lines(lines: list[str]) -> str | None:
    return "\n".join(lines) if lines else None


def paper_values(
    runs: dict[str, list[dict]], figures_dir: Path, page: Path, study: Path
) -> dict[str, str | None]:
    """The values of the blocks about the paper's grid (Tables I and II, Figs 2 and 3, claims)."""
    values: dict[str, str | None] = {
        "table1": _lines(tables.table1(runs)),
        "table2": _lines(tables.table2(runs)),
        "calibration": _lines(tables.calibration_table(runs)),
    }
    profiles = tables.profiles_of({v: runs.get(v, []) for v in VARIANTS})
    if profiles:
        values["gradient_table"] = _lines(tables.gradient_table(profiles))
        out = figures.gradient_figure(profiles, figures_dir / "study_gradient_profile.png")
        values["gradient_figure"] = _relative(out, page)
    growth = figures.q_growth(runs, figures_dir / "study_q_growth.png")
    values["q_growth"] = None if growth is None else _relative(growth, page)
    records = [run["record"] for group in runs.values() for run in group]
    if records:
        values["fig2"] = _relative(plot_curves(records, figures_dir / "study_fig2.png"), page)
    fig3 = figures.fig3(runs, figures_dir / "study_fig3.png")
    values["fig3"] = None if fig3 is None else _relative(fig3, page)
    by_eps = load_sweep(study, runs)
    if len(by_eps) >= 2:
        metrics = [metric for _, group in figures.SWEEP_PANELS for metric in group]
        values["sweep_rows"] = _lines(tables.sweep_table(by_eps, metrics))
        out = figures.sweep_figure(by_eps, figures_dir / "study_eps_sweep.png")
        values["sweep_figure"] = _relative(out, page)
    grid_and_sweep = [run for v in VARIANTS if v != "joint" for run in runs.get(v, [])]
    grid_and_sweep += [run for group in by_eps.values() for run in group]
    values.update(crash_values(grid_and_sweep, figures_dir, page))
    values["claims_rows"] = claim_rows(claims(runs))
    values["runs_per_variant"] = ", ".join(f"{v} {len(runs.get(v, []))}" for v in VARIANTS)
    return values


def crash_values(runs: list[dict], figures_dir: Path, page: Path) -> dict[str, str]:
    """The crash block's values: rank correlations over the runs with a value bias (3 or more)."""
    measured = [run for run in runs if value_bias_of(run) is not None]
    if len(measured) < 3:
        return {}
    side = [r for r in measured if r["record"]["config"]["loss"]["variant"] in ("critic", "joint")]
    rng = np.random.default_rng(SEED)
    rows = tables.crash_table(figures.CRASH_FACTORS, (measured, side), rng)
    out = figures.crash_figure(measured, figures_dir / "study_crash_factors.png")
    return {
        "crash_runs": str(len(measured)),
        "crash_side_runs": str(len(side)),
        "crash_rows": "\n".join(rows),
        "crash_figure": _relative(out, page),
    }


def beyond_values(
    runs: dict[str, list[dict]], beyond: dict[str, list[dict]], figures_dir: Path, page: Path
) -> dict[str, str | None]:
    """The values of the blocks about the robust presets, against the study's cat and critic."""
    if not beyond:
        return {}
    rng = np.random.default_rng(SEED)
    groups = {"cat": runs.get("cat", []), "critic": runs.get("critic", []), **beyond}
    candidates = {  # a preset without FRM (cat_l2loss, noise or fault training) is a baseline
        name: group
        for name, group in beyond.items()
        if group[0]["record"]["config"]["loss"]["variant"] != "cat" and name not in faults.BASELINES
    }
    values: dict[str, str | None] = {
        "settings_table": _lines(tables.settings_table(groups)),
        "beyond_table": _lines(tables.beyond_table(groups)),
        "perception_table": _lines(tables.perception_table(groups)),
        "baseline_table": _lines(tables.baseline_table(groups, candidates)),
    }
    if candidates:
        target, values["recommendation"] = tables.target_table(candidates, runs.get("cat", []), rng)
        values["target_table"] = _lines(target)
    values["same_loss_table"] = _lines(tables.same_loss_target_table(groups, candidates, rng))
    profiles = tables.profiles_of(groups)
    if profiles:
        values["beyond_gradient_table"] = _lines(tables.gradient_table(profiles))
        out = figures.gradient_figure(profiles, figures_dir / "study_beyond_profile.png")
        values["beyond_gradient_figure"] = _relative(out, page)
    values.update(tables.deviation_budget(groups) or {})
    return values


def attack_values(
    groups: dict[str, list[dict]], figures_dir: Path, page: Path
) -> dict[str, str | None]:
    """The behaviour-under-attack block's values, over the runs with an attack record."""
    order = [v for v in VARIANTS if v in groups] + [n for n in groups if n not in VARIANTS]
    measured = {n: [r for r in groups[n] if r.get("attacks")] for n in order}
    measured = {n: g for n, g in measured.items() if g}
    if not measured:
        return {}
    out = figures.attack_figure(measured, figures_dir / "study_attacks.png")
    return {
        "attack_runs": ", ".join(f"{name} {len(group)}" for name, group in measured.items()),
        "attack_figure": None if out is None else _relative(out, page),
        "attack_table": _lines(tables.attack_table(measured, ATTACK_EPS)),
        "attack_claims_rows": claim_rows(attack_claims(measured)),
    }


def audit_values(
    groups: dict[str, list[dict]], figures_dir: Path, page: Path
) -> dict[str, str | None]:
    """The attack audit's and the learned adversaries' values, over the audited runs."""
    order = [v for v in VARIANTS if v in groups] + [n for n in groups if n not in VARIANTS]
    measured = audit.audited({n: groups[n] for n in order})
    if not measured:
        return {}
    values = {
        "audit_runs": ", ".join(f"{name} {len(group)}" for name, group in measured.items()),
        "audit_checks_table": _lines(audit.checks_table(measured)),
        "audit_strongest_table": _lines(audit.strongest_table(measured)),
        "audit_claims_rows": claim_rows(
            [*audit.claim_a_by_metric(measured), audit.adversarial_training_claim(measured)]
        ),
        "audit_gradient_claims_rows": claim_rows(audit.claim_a_by_metric(measured, "gradient")),
        "audit_outcome_table": _lines(audit.outcome_table(measured)),
        "audit_components_table": _lines(audit.components_table(measured)),
        "audit_burst_table": _lines(audit.burst_table(measured)),
        "sa_rl_table": _lines(audit.sa_rl_table(measured)),
    }
    values.update(audit.mechanism_values(measured) or {})
    out = figures.strongest_figure(measured, figures_dir / "study_audit_strongest.png")
    values["audit_strongest_figure"] = None if out is None else _relative(out, page)
    out = figures.burst_figure(measured, figures_dir / "study_audit_bursts.png")
    values["audit_burst_figure"] = None if out is None else _relative(out, page)
    learned = {n: [r for r in g if r.get("adversaries")] for n, g in measured.items()}
    learned = {n: g for n, g in learned.items() if g}
    if learned:
        out = figures.adversary_figure(learned, figures_dir / "study_adversaries.png")
        values["adversary_figure"] = _relative(out, page)
        values["adversary_runs"] = ", ".join(f"{n} {len(g)}" for n, g in learned.items())
    return values


def fault_values(
    groups: dict[str, list[dict]], figures_dir: Path, page: Path
) -> dict[str, str | None]:
    """The sensor-fault section's values, over the runs with a fault record."""
    order = [v for v in VARIANTS if v in groups] + [n for n in groups if n not in VARIANTS]
    measured = faults.measured({n: groups[n] for n in order})
    if not measured:
        return {}
    out = figures.fault_figure(measured, figures_dir / "study_faults.png")
    held_out = faults.held_out_faults(measured)
    if held_out is None:
        held = {"fault_held_out": "none yet", "fault_held_out_table": "", "fault_held_out_rows": ""}
    else:
        held = {
            "fault_held_out": ", ".join(held_out),
            "fault_held_out_table": _lines(faults.held_out_rows(measured, held_out)),
            "fault_held_out_rows": claim_rows(faults.held_out_claims(measured, held_out)),
        }
    return {
        **held,
        "fault_runs": ", ".join(f"{name} {len(group)}" for name, group in measured.items()),
        "fault_severities": faults.severity_header(),
        "fault_figure": None if out is None else _relative(out, page),
        "fault_middle_table": _lines(faults.middle_table(measured)),
        "fault_summary_table": _lines(faults.summary_table(measured)),
        "fault_claims_rows": claim_rows(faults.fault_claims(measured)),
        **faults.fault_numbers(measured),
        **faults.measurement_cost(measured),
    }


def metadrive_values(
    groups: dict[str, list[dict]],
    trained: list[dict],
    figures_dir: Path,
    page: Path,
    sources: dict[str, dict[str, list[dict]]] | None = None,
) -> dict[str, str | None]:
    """The MetaDrive section's values: the transfer of saved policies, the MetaDrive-trained run.

    ``groups``: the policies measured on both backends (cat, joint_l2loss; cat is the driver
    profile trained on the batched simulator); ``trained``: the drivers trained on MetaDrive;
    ``sources``: cat's and joint_l2loss's runs per training source
    (`frm_recipes.report.transfer.training_sources`), their table shown once a calibrated or
    randomised batched source has a run.
    """
    measured = transfer.measured(groups)
    if not measured:
        return {}
    out = figures.transfer_figure(measured, figures_dir / "study_metadrive_transfer.png")
    values = {
        "metadrive_runs": ", ".join(f"{name} {len(group)}" for name, group in measured.items()),
        "transfer_figure": _relative(out, page),
        "transfer_table": _lines(transfer.transfer_table(measured)),
        "transfer_claims_rows": claim_rows(transfer.transfer_claims(measured)),
    }
    trained = [run for run in trained if run.get("metadrive")]
    reference = measured.get("cat", [])
    if trained and reference:
        values["trained_table"] = _lines(transfer.trained_table(trained, reference))
        records = [run["record"] for run in (*reference, *trained)]
        out = plot_curves(records, figures_dir / "study_metadrive_curves.png", "env.backend")
        values["trained_curves"] = _relative(out, page)
    found = (sources or {}).values()
    if any(runs.get(source) for runs in found for source in transfer.SOURCE_SUFFIXES):
        values["sources_table"] = _lines(transfer.sources_table(sources))
    return values


def render(
    runs: dict[str, list[dict]],
    figures_dir: Path,
    page: Path,
    study: Path,
    beyond: dict[str, list[dict]] | None = None,
    transfer_groups: dict[str, list[dict]] | None = None,
    metadrive_trained: list[dict] | None = None,
    training_sources: dict[str, dict[str, list[dict]]] | None = None,
) -> str:
    """The Markdown page; writes the figures to ``figures_dir``.

    ``beyond``: the presets' runs; ``transfer_groups``, ``metadrive_trained`` and
    ``training_sources``: the MetaDrive section's (`metadrive_values`).
    """
    figures_dir.mkdir(parents=True, exist_ok=True)
    values = paper_values(runs, figures_dir, page, study)
    values.update(beyond_values(runs, beyond or {}, figures_dir, page))
    values.update(attack_values({**runs, **(beyond or {})}, figures_dir, page))
    values.update(audit_values({**runs, **(beyond or {})}, figures_dir, page))
    values.update(fault_values({**runs, **(beyond or {})}, figures_dir, page))
    values.update(
        metadrive_values(
            transfer_groups or {}, metadrive_trained or [], figures_dir, page, training_sources
        )
    )
    present = {name: value for name, value in values.items() if value is not None}
    return fill(template_blocks(TEMPLATE.read_text()), present)
