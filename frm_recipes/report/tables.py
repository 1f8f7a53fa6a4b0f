"""The page's Markdown tables, each a list of lines (header, rule, one row per group)."""

from __future__ import annotations

import numpy as np

from frm_recipes.report.claims import TARGETS, met_by_mean, short_of, shortfall, target_verdicts
from frm_recipes.report.formatting import number, signed, significant, times
from frm_recipes.report.loading import (
    BLOCKS,
    COMPLETION,
    EVAL_EPS,
    MODES,
    NAVIGATION,
    ROUTE_LEFT,
    SPEED_NEEDED,
    VARIANTS,
    attack_cell,
    cat_baselines,
    closed_loop,
    describe,
    pgd_step,
    profile_of,
    run_factor,
    sweep_values,
    table2_value,
    td_loss,
    value_bias_of,
)
from frm_recipes.report.statistics import correlation_cell, mean_std

TABLE2 = (
    ("value_deviation_mean", "mean abs Q(f)-Q(f')"),
    ("value_deviation_q95", "q95"),
    ("policy_kl_mean", "mean KL(pi)"),
    ("grad_norm_mean", "mean grad_f Q"),
)

CALIBRATION = (
    ("q_mean", "Q(f, a)"),
    ("return_mean", "return-to-go"),
    ("value_bias_mean", "value bias"),
    ("td_residual_mean", "TD residual mean"),
    ("td_residual_median", "TD residual median"),
)
PROFILE_COLUMNS = (
    ("completion", lambda p: p["per_feature"][COMPLETION]),
    ("route left", lambda p: p["per_feature"][ROUTE_LEFT]),
    ("speed needed", lambda p: p["per_feature"][SPEED_NEEDED]),
    ("dead features", lambda p: p["dead_features"]),
    ("sum |dQ/df|", lambda p: sum(p["per_feature"])),
    ("navigation sum", lambda p: sum(p["per_feature"][NAVIGATION])),
    *((block, lambda p, b=block: p["blocks"][b]) for block in BLOCKS),
    ("Q per metre left", lambda p: p["q_per_metre_left"]),
    ("Q above bound", lambda p: p["above_bound_fraction"]),
    ("Q - bound", lambda p: p["excess_mean"]),
)
BEYOND_COLUMNS = (
    ("crash normal", "normal/crash_rate"),
    ("crash adversarial", "adversarial/crash_rate"),
    ("RC normal", "normal/route_completion"),
    ("RC adversarial", "adversarial/route_completion"),
    ("value deviation", "value_deviation_mean"),
    ("policy KL", "policy_kl_mean"),
    ("gradient norm", "grad_norm_mean"),
    ("value bias", "value_bias_mean"),
)


def table1(runs: dict[str, list[dict]]) -> list[str]:
    """Table I: closed-loop figures per variant, and the change against cat."""
    lines = [
        "| variant | seeds | crash normal | crash adversarial | RC normal | RC adversarial |",
        "|---|---|---|---|---|---|",
    ]
    cat = runs.get("cat", [])
    for variant in VARIANTS:
        group = runs.get(variant, [])
        cells = []
        for metric in ("crash_rate", "route_completion"):
            for mode in MODES:
                values = [closed_loop(run, mode, metric) for run in group]
                cell = mean_std(values)
                if variant != "cat" and values and cat:
                    base = np.mean([closed_loop(run, mode, metric) for run in cat])
                    cell += f" ({signed(np.mean(values) - base)})"
                cells.append(cell)
        lines.append(f"| {variant} | {len(group)} | " + " | ".join(cells) + " |")
    return lines


def table2(runs: dict[str, list[dict]]) -> list[str]:
    """Table II: robustness metrics per variant."""
    lines = [
        "| variant | seeds | " + " | ".join(title for _, title in TABLE2) + " |",
        "|---|---|" + "---|" * len(TABLE2),
    ]
    for variant in VARIANTS:
        group = [run for run in runs.get(variant, []) if run["robustness"] is not None]
        cells = [mean_std([table2_value(run, m) for run in group]) for m, _ in TABLE2]
        lines.append(f"| {variant} | {len(group)} | " + " | ".join(cells) + " |")
    return lines


def calibration_table(runs: dict[str, list[dict]]) -> list[str]:
    """The critics against the returns their policies earn (``value_bias`` of robustness.json)."""
    lines = [
        "| variant | seeds | " + " | ".join(title for _, title in CALIBRATION) + " |",
        "|---|---|" + "---|" * len(CALIBRATION),
    ]
    for variant in VARIANTS:
        group = [bias for run in runs.get(variant, []) if (bias := value_bias_of(run))]
        cells = [mean_std([float(bias[key]) for bias in group]) for key, _ in CALIBRATION]
        lines.append(f"| {variant} | {len(group)} | " + " | ".join(cells) + " |")
    return lines


def profiles_of(groups: dict[str, list[dict]]) -> dict[str, list[dict]]:
    """``{group: [gradient profile + calibration]}`` of the measured runs, groups with any."""
    profiles = {
        name: [p for p in (profile_of(run) for run in group) if p is not None]
        for name, group in groups.items()
    }
    return {name: group for name, group in profiles.items() if group}


def gradient_table(profiles: dict[str, list[dict]]) -> list[str]:
    """Per group: mean |dQ/df| per observation block and entry, dead features, Q and the bound."""
    header = " | ".join(name for name, _ in PROFILE_COLUMNS)
    lines = [f"| variant | runs | {header} |", "|---|---|" + "---|" * len(PROFILE_COLUMNS)]
    for name, group in profiles.items():
        cells = [significant(np.mean([column(p) for p in group])) for _, column in PROFILE_COLUMNS]
        lines.append(f"| {name} | {len(group)} | " + " | ".join(cells) + " |")
    return lines


def sweep_table(by_eps: dict[float, list[dict]], metrics: list[str]) -> list[str]:
    """One row per training eps: its PGD steps, seeds (measured ones) and ``metrics``."""
    rows = []
    for e, group in by_eps.items():
        cells = [mean_std(sweep_values(group, metric)) for metric in metrics]
        measured = len(sweep_values(group, "value_deviation_mean"))
        pgd_steps = sorted({pgd_step(run["record"]["config"]) for run in group})
        steps = ", ".join(f"{x:g}" for x in pgd_steps)
        rows.append(f"| {e:g} | {steps} | {len(group)} ({measured}) | " + " | ".join(cells) + " |")
    return rows


def crash_table(
    factors: tuple[tuple[str, str], ...],
    groups: tuple[list[dict], ...],
    rng: np.random.Generator,
) -> list[str]:
    """One row per factor: its rank correlation with normal crash rate in each group of runs."""
    rows = []
    for metric, title in factors:
        cells = [
            correlation_cell(
                [run_factor(run, metric) for run in group],
                [closed_loop(run, "normal", "crash_rate") for run in group],
                rng,
            )
            for group in groups
        ]
        rows.append(f"| {title} | " + " | ".join(cells) + " |")
    return rows


def settings_table(groups: dict[str, list[dict]]) -> list[str]:
    """Each group's FRM settings (from its first run's config) and its number of seeds."""
    lines = ["| variant | settings | seeds |", "|---|---|---|"]
    for name, group in groups.items():
        if group:
            lines.append(f"| {name} | {describe(group[0]['record']['config'])} | {len(group)} |")
    return lines


def beyond_table(groups: dict[str, list[dict]]) -> list[str]:
    """Closed loop, Table II and value bias per group (mean +- std over seeds)."""
    header = " | ".join(title for title, _ in BEYOND_COLUMNS)
    lines = [f"| variant | {header} |", "|---|" + "---|" * len(BEYOND_COLUMNS)]
    for name, group in groups.items():
        cells = [mean_std(sweep_values(group, metric)) for _, metric in BEYOND_COLUMNS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def perception_table(groups: dict[str, list[dict]]) -> list[str]:
    """Table II with the attack on the perception blocks only, per group measured that way."""
    masked = {
        name: [
            r["robustness"]["table2_perception"]
            for r in group
            if r["robustness"] and "table2_perception" in r["robustness"]
        ]
        for name, group in groups.items()
    }
    lines = ["| variant | runs | value deviation | q95 | policy KL |", "|---|---|---|---|---|"]
    for name, rows in masked.items():
        if rows:
            cells = [
                mean_std([row[m] for row in rows])
                for m in ("value_deviation_mean", "value_deviation_q95", "policy_kl_mean")
            ]
            lines.append(f"| {name} | {len(rows)} | " + " | ".join(cells) + " |")
    return lines if len(lines) > 2 else []


def baseline_table(groups: dict[str, list[dict]], candidates: dict[str, list[dict]]) -> list[str]:
    """Each candidate against the cat runs trained with the same TD loss (means over seeds)."""
    baselines = cat_baselines(groups)
    rows = []
    for name, group in candidates.items():
        base = baselines.get(td_loss(group))
        if base is None:
            continue
        cells = []
        for metric, kind in (
            ("value_deviation_mean", "ratio"),
            ("policy_kl_mean", "ratio"),
            ("normal/crash_rate", "difference"),
            ("adversarial/crash_rate", "difference"),
            ("normal/route_completion", "difference"),
        ):
            mine, theirs = sweep_values(group, metric), sweep_values(groups[base], metric)
            if not mine or not theirs:
                cells.append("-")
            elif kind == "ratio":
                cells.append(times(np.mean(mine) / np.mean(theirs)))
            else:
                cells.append(signed(np.mean(mine) - np.mean(theirs)))
        rows.append(f"| {name} | {base} | {len(group)} | " + " | ".join(cells) + " |")
    if not rows:
        return []
    return [
        "| variant | baseline | seeds | value deviation | policy KL | crash normal | crash "
        "adversarial | RC normal |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
    ]


def target_table(
    candidates: dict[str, list[dict]], cat: list[dict], rng: np.random.Generator
) -> tuple[list[str], str]:
    """The target table of the candidate variants, and the recommendation it supports."""
    lines = [
        "| variant | " + " | ".join(title for title, *_ in TARGETS) + " | met |",
        "|---|" + "---|" * (len(TARGETS) + 1),
    ]
    held, by_mean, verdicts_of = {}, {}, {}
    for name, group in candidates.items():
        verdicts = verdicts_of[name] = target_verdicts(group, cat, rng)
        held[name] = sum(v == "held" for v, _ in verdicts)
        by_mean[name] = sum(
            met_by_mean(point, side, bound)
            for (_, point), (*_, side, bound) in zip(verdicts, TARGETS, strict=True)
        )
        cells = [f"{v} ({number(point)})" for v, point in verdicts]
        lines.append(
            f"| {name} | " + " | ".join(cells) + f" | {held[name]} ({by_mean[name]} by the mean) |"
        )
    winners = [name for name, count in held.items() if count == len(TARGETS)]
    best = min(  # the most criteria held, then met by the mean, then the smallest shortfall
        candidates,
        key=lambda n: (-held[n], -by_mean[n], shortfall(verdicts_of[n]), -len(candidates[n]), n),
    )
    seeds = len(candidates[best])
    if winners:
        recommendation = f"{', '.join(winners)} meets every criterion."
    else:
        recommendation = (
            f"no variant meets the target yet; closest: {best} ({held[best]} of "
            f"{len(TARGETS)} criteria held, {by_mean[best]} met by the mean, "
            f"{seeds} seed{'s' if seeds != 1 else ''}, relative shortfall of the means "
            f"{number(shortfall(verdicts_of[best]), 2)}). What stops it: "
            + short_of(verdicts_of[best])
            + "."
        )
    return lines, recommendation


def same_loss_target_table(
    groups: dict[str, list[dict]], candidates: dict[str, list[dict]], rng: np.random.Generator
) -> list[str]:
    """The target against the cat trained with the candidate's own TD loss, where that differs.

    The l2 TD loss changes cat itself (its value deviation and crash rates), so a candidate on l2
    is also held to its own baseline.
    """
    study_loss = td_loss(groups["cat"]) if groups.get("cat") else "smooth_l1"
    baselines = cat_baselines(groups)
    rows = []
    for name, group in candidates.items():
        base = baselines.get(td_loss(group))
        if td_loss(group) == study_loss or base is None:
            continue
        verdicts = target_verdicts(group, groups[base], rng)
        held = sum(v == "held" for v, _ in verdicts)
        cells = [f"{v} ({number(point)})" for v, point in verdicts]
        rows.append(f"| {name} | {base} | " + " | ".join(cells) + f" | {held} |")
    if not rows:
        return []
    return [
        "| variant | baseline | " + " | ".join(title for title, *_ in TARGETS) + " | held |",
        "|---|---|" + "---|" * (len(TARGETS) + 1),
        *rows,
    ]


def deviation_budget(groups: dict[str, list[dict]]) -> dict[str, str] | None:
    """Why value deviation and calibration pull apart: value deviation per unit of |grad Q|_1.

    Over every run with both a gradient profile and Table II, the value deviation (attack on
    every feature) is close to a fixed multiple ``k`` of the critic's summed mean |dQ/df|; the
    target (value deviation at most cat's / 3) then caps that sum. Returns the figures the
    page's paragraph quotes, or None with fewer than 3 such runs.
    """
    pairs = [
        (table2_value(run, "value_deviation_mean"), profile_of(run))
        for group in groups.values()
        for run in group
    ]
    pairs = [(vd, p) for vd, p in pairs if vd is not None and p is not None]
    cat = [p for p in (profile_of(run) for run in groups.get("cat", [])) if p is not None]
    cat_vd = [v for v in (table2_value(r, "value_deviation_mean") for r in groups["cat"]) if v]
    if len(pairs) < 3 or not cat or not cat_vd:
        return None
    ratios = np.array([vd / sum(p["per_feature"]) for vd, p in pairs])
    k = float(np.median(ratios))
    budget = np.mean(cat_vd) / 3 / k
    navigation = np.mean([sum(p["per_feature"][NAVIGATION]) for p in cat])
    return {
        "runs": f"{len(pairs)}",
        "k": number(k),
        "k_low": number(ratios.min()),
        "k_high": number(ratios.max()),
        "target": number(np.mean(cat_vd) / 3, 2),
        "budget": number(budget, 0),
        "spent": (
            f"more than the whole allowance, {number(navigation, 0)},"
            if navigation > budget
            else f"{number(navigation, 0)} of it"
        ),
        "route_left": number(np.mean([p["per_feature"][ROUTE_LEFT] for p in cat]), 0),
        "k_per_eps": number(k / EVAL_EPS, 1),
        "eps": f"{EVAL_EPS:g}",
    }


ATTACKS = ("random", "action", "critic", "transfer")
"""The attacks of ``recipes/study/measure_attacks.py``, in the table's order."""


def attack_table(groups: dict[str, list[dict]], eps: float) -> list[str]:
    """Per group and attack at ``eps``: failure, crash rate and RC per mode (mean +- std)."""
    metrics = [
        f"{mode}/{m}"
        for m in ("failure_rate", "crash_rate", "route_completion")
        for mode in ("normal", "adversarial")
    ]
    header = " | ".join(m.replace("/", " ").replace("_", " ") for m in metrics)
    lines = [f"| variant | attack | runs | {header} |", "|---|---|---|" + "---|" * len(metrics)]
    for name, group in groups.items():
        for attack in ("clean", *ATTACKS):
            cells = [c for run in group if (c := attack_cell(run, attack, eps))]
            if not cells:
                continue
            values = [mean_std([float(c[m]) for c in cells]) for m in metrics]
            shown = "none (clean)" if attack == "clean" else attack
            lines.append(f"| {name} | {shown} | {len(cells)} | " + " | ".join(values) + " |")
    return lines if len(lines) > 2 else []
