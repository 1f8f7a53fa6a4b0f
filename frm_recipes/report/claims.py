"""The verdicts: the paper's seven claims, and the robust-critic target criterion by criterion.

Each paper claim is one function of the study (``{variant: [run]}``) and a generator, returning
``{"claim", "paper", "ours", "test", "verdict"}``; a verdict is *held*, *not held* or
*inconclusive* by the page's bootstrap rule (`frm_recipes.report.statistics`).
"""

from __future__ import annotations

import numpy as np

from frm_recipes.report.formatting import bounds, number, percent, signed, times
from frm_recipes.report.loading import (
    EVAL_EPS,
    FRM,
    MODES,
    VARIANTS,
    closed_loop,
    sweep_values,
    table2_value,
    under_attack,
)
from frm_recipes.report.statistics import (
    SEED,
    bootstrap,
    correlation_interval,
    enough,
    interval,
    lowest_of_all,
    verdict_above,
)

MARGIN = 0.04
"""The paper's "within about +-0.04 of CAT", in crash rate and route completion."""

Runs = dict[str, list[dict]]
Better = list[tuple[str, str]]
"""``(label, "yes" | "no" | "unclear")``: is an FRM variant clearly better than cat there."""


def claim(claim: str, paper: str, ours: str, test: str, verdict: str) -> dict:
    """One row of the claims table."""
    return {"claim": claim, "paper": paper, "ours": ours, "test": test, "verdict": verdict}


def claim_rows(rows: list[dict]) -> str:
    """The Markdown rows of a claims table, the verdict in bold."""
    return "\n".join(
        f"| {c['claim']} | {c['paper']} | {c['ours']} | {c['test']} | **{c['verdict']}** |"
        for c in rows
    )


def combined(verdicts: list[str]) -> str:
    """Held when every part is, not held when one part is not, inconclusive otherwise."""
    if all(v == "held" for v in verdicts):
        return "held"
    return "not held" if "not held" in verdicts else "inconclusive"


def table2_samples(runs: Runs, variant: str, metric: str) -> list[float]:
    """The measured runs' Table II ``metric`` of one variant."""
    values = [table2_value(run, metric) for run in runs.get(variant, [])]
    return [v for v in values if v is not None]


def closed_loop_samples(runs: Runs, variant: str, mode: str, metric: str) -> list[float]:
    """The runs' final ``mode/metric`` of one variant."""
    return [closed_loop(run, mode, metric) for run in runs.get(variant, [])]


def value_deviation_cut(runs: Runs, rng: np.random.Generator) -> dict:
    """Claim 1: critic FRM cuts value deviation more than 6x, in mean and q95."""
    parts = []
    for metric in ("value_deviation_mean", "value_deviation_q95"):
        samples = {v: table2_samples(runs, v, metric) for v in ("cat", "critic")}
        if not enough(samples):
            parts.append(("-", "inconclusive"))
            continue
        low, high = interval(bootstrap(samples, lambda m: m["cat"] / m["critic"], rng))
        ratio = np.mean(samples["cat"]) / np.mean(samples["critic"])
        text = f"{times(ratio)} [{number(low, 2)}, {number(high, 2)}]"
        parts.append((text, verdict_above(low, high, 6.0)))
    return claim(
        "1. critic FRM cuts value deviation > 6x (mean and q95)",
        "6.4x / 4.5x",
        f"mean {parts[0][0]}, q95 {parts[1][0]}",
        "95% CI of cat / critic above 6 for both",
        combined([v for _, v in parts]),
    )


def lowest_gradient_norm(runs: Runs, rng: np.random.Generator) -> dict:
    """Claim 2: critic FRM has the lowest gradient norm of the four variants."""
    samples = {v: table2_samples(runs, v, "grad_norm_mean") for v in VARIANTS}
    if enough(samples):
        verdict = lowest_of_all(samples, "critic", rng)
        ours = "cat / critic " + times(np.mean(samples["cat"]) / np.mean(samples["critic"]))
    else:
        verdict, ours = "inconclusive", "-"
    return claim(
        "2. critic FRM gives the largest cut in gradient norm",
        "4.7x, lowest",
        ours,
        "95% CI of (other - critic) above 0 for cat, actor and joint",
        verdict,
    )


def joint_policy_kl(runs: Runs, rng: np.random.Generator) -> dict:
    """Claim 3: joint FRM cuts policy KL by more than 75% and has the lowest KL."""
    samples = {v: table2_samples(runs, v, "policy_kl_mean") for v in VARIANTS}
    if enough(samples):
        low, high = interval(bootstrap(samples, lambda m: 1 - m["joint"] / m["cat"], rng))
        cut = verdict_above(low, high, 0.75)
        verdict = combined([cut, lowest_of_all(samples, "joint", rng)])
        point = 1 - np.mean(samples["joint"]) / np.mean(samples["cat"])
        ours = f"cut {percent(point)} [{percent(low)}, {percent(high)}]"
    else:
        verdict, ours = "inconclusive", "-"
    return claim(
        "3. joint FRM cuts policy KL > 75% and has the lowest KL",
        "-79%, lowest",
        ours,
        "95% CI of 1 - joint / cat above 0.75, and of (other - joint) above 0 for every other",
        verdict,
    )


def actor_raises_kl(runs: Runs, rng: np.random.Generator) -> dict:
    """Claim 4: actor FRM raises policy KL."""
    samples = {v: table2_samples(runs, v, "policy_kl_mean") for v in ("cat", "actor")}
    if enough(samples):
        low, high = interval(bootstrap(samples, lambda m: m["actor"] - m["cat"], rng))
        verdict = verdict_above(low, high, 0.0)
        point = np.mean(samples["actor"]) - np.mean(samples["cat"])
        ours = f"{signed(point)} {bounds(low, high)}"
    else:
        verdict, ours = "inconclusive", "-"
    return claim(
        "4. actor FRM raises policy KL", "+3.54", ours, "95% CI of actor - cat above 0", verdict
    )


def crash_within_margin(runs: Runs, rng: np.random.Generator) -> tuple[dict, Better]:
    """Claim 5: no FRM variant lowers crash rates clearly (all within +-0.04 of cat)."""
    rows, states, better = [], [], []
    for variant in FRM:
        for mode in MODES:
            samples = {
                v: closed_loop_samples(runs, v, mode, "crash_rate") for v in ("cat", variant)
            }
            if not enough(samples):
                states.append("unclear")
                better.append((f"{variant} crash {mode}", "unclear"))
                continue
            low, high = interval(bootstrap(samples, lambda m, v=variant: m[v] - m["cat"], rng))
            rows.append(f"{variant} {mode[:3]} {bounds(low, high)}")
            if high < -MARGIN:
                states.append("lower")
            elif low > MARGIN:
                states.append("higher")
            else:
                states.append("within" if -MARGIN <= low and high <= MARGIN else "unclear")
            state = "yes" if high < -MARGIN else "no" if low > -MARGIN else "unclear"
            better.append((f"{variant} crash {mode}", state))
    if states and all(s == "within" for s in states):
        verdict = "held"
    else:
        verdict = "not held" if {"lower", "higher"} & set(states) else "inconclusive"
    row = claim(
        "5. no FRM variant lowers crash rates clearly (all within +-0.04 of cat)",
        "-0.025 to +0.041",
        "; ".join(rows) or "-",
        "95% CI of (variant - cat) inside [-0.04, 0.04] for every variant and mode; "
        "not held if one lies wholly below -0.04 or above +0.04",
        verdict,
    )
    return row, better


def route_completion_order(runs: Runs, rng: np.random.Generator) -> tuple[dict, Better]:
    """Claim 6: every FRM variant lowers route completion; actor the most, joint the least."""
    drops, states, better = {}, [], []
    for variant in FRM:
        samples = {
            v: closed_loop_samples(runs, v, "normal", "route_completion") for v in ("cat", variant)
        }
        if not enough(samples):
            states.append("inconclusive")
            better.append((f"{variant} RC", "unclear"))
            continue
        low, high = interval(bootstrap(samples, lambda m, v=variant: m[v] - m["cat"], rng))
        drops[variant] = (np.mean(samples[variant]) - np.mean(samples["cat"]), low, high)
        states.append("held" if high < 0 else "not held" if low > 0 else "inconclusive")
        better.append(
            (f"{variant} RC", "yes" if low > MARGIN else "no" if high < MARGIN else "unclear")
        )
    order = "inconclusive"
    if len(drops) == 3:
        rc = {v: closed_loop_samples(runs, v, "normal", "route_completion") for v in FRM}
        pairs = [  # the claimed order, as "first - second < 0" in RC change
            interval(bootstrap(rc, lambda m, a=a, b=b: m[a] - m[b], rng))
            for a, b in (("actor", "critic"), ("critic", "joint"))
        ]
        reversed_ = interval(bootstrap(rc, lambda m: m["actor"] - m["joint"], rng))
        if all(high < 0 for _, high in pairs):
            order = "held"
        elif reversed_[0] > 0 or any(low > 0 for low, _ in pairs):
            order = "not held"
    row = claim(
        "6. every FRM variant lowers route completion; actor the most, joint the least",
        "-0.287 / -0.103 / -0.081 (normal)",
        "; ".join(f"{v} {signed(d)} {bounds(lo, hi)}" for v, (d, lo, hi) in drops.items()) or "-",
        "95% CI of (variant - cat) normal RC below 0 for each, and of actor - critic and "
        "critic - joint below 0 (the order); not held if one lies above 0, or actor - joint does",
        combined([*states, order]),
    )
    return row, better


def robustness_without_driving(premises: list[dict], better: Better) -> dict:
    """Claim 7, the thesis: the robustness of claims 1-2 comes without better driving.

    "not applicable" unless claims 1 and 2 are both held (its precondition).
    """
    first = [c["verdict"] for c in premises]
    if first != ["held", "held"]:
        verdict = "not applicable"  # its premise (1-2) is not established
    elif any(state == "yes" for _, state in better):
        verdict = "not held"
    else:
        verdict = "held" if all(state == "no" for _, state in better) else "inconclusive"
    clearly = [label for label, state in better if state == "yes"]
    undecided = [label for label, state in better if state == "unclear"]
    return claim(
        "7. better value robustness (1-2) does not bring better closed-loop behaviour",
        "yes",
        f"claims 1-2: {', '.join(first)}; clearly better than cat: "
        f"{', '.join(clearly) or 'none'}; undecided: {', '.join(undecided) or 'none'}",
        "with 1 and 2 held: held when no FRM variant is clearly better than cat (95% CI of its "
        "crash change above -0.04 in both modes and of its normal RC change below +0.04), not "
        "held when one is (crash CI wholly below -0.04 or RC CI wholly above +0.04)",
        verdict,
    )


def claims(runs: Runs) -> list[dict]:
    """The paper's seven claims, in order, from one generator (the page is deterministic)."""
    rng = np.random.default_rng(SEED)
    rows = [
        value_deviation_cut(runs, rng),
        lowest_gradient_norm(runs, rng),
        joint_policy_kl(runs, rng),
        actor_raises_kl(runs, rng),
    ]
    crash, crash_better = crash_within_margin(runs, rng)
    completion, completion_better = route_completion_order(runs, rng)
    thesis = robustness_without_driving(rows[:2], crash_better + completion_better)
    return [*rows, crash, completion, thesis]


def _ratio(m: dict) -> np.ndarray:
    return m["v"] / m["cat"]


def _difference(m: dict) -> np.ndarray:
    return m["v"] - m["cat"]


def _size(m: dict) -> np.ndarray:
    return np.abs(m["v"])


TARGETS = (  # (title, metric, statistic of the resampled means, "<=" or ">=", bound)
    ("value deviation <= cat / 3", "value_deviation_mean", _ratio, "<=", 1 / 3),
    ("crash normal <= cat + 0.04", "normal/crash_rate", _difference, "<=", MARGIN),
    ("crash adversarial <= cat + 0.04", "adversarial/crash_rate", _difference, "<=", MARGIN),
    ("RC normal >= cat - 0.02", "normal/route_completion", _difference, ">=", -0.02),
    ("abs(value bias) <= 2", "value_bias_mean", _size, "<=", 2.0),
)
"""The robust-critic target (the robust-critic issue), one row per criterion."""


def target_verdicts(
    group: list[dict], cat: list[dict], rng: np.random.Generator
) -> list[tuple[str, float]]:
    """The robust-critic target, criterion by criterion: ``(verdict, statistic)`` each.

    The statistic (a ratio or a difference to cat's mean over seeds, or the variant's own mean)
    is resampled over seeds with the page's bootstrap: *held* when its 95% interval lies inside
    the target, *not held* when it lies outside, *inconclusive* otherwise or with fewer than 2
    seeds on a side. The statistic at the means comes with it (nan without runs).
    """
    out = []
    for _, metric, statistic, side, bound in TARGETS:
        samples = {"v": sweep_values(group, metric)}
        if statistic is not _size:  # a ratio or a difference to cat's
            samples["cat"] = sweep_values(cat, metric)
        if not all(samples.values()):
            out.append(("inconclusive", float("nan")))
            continue
        point = float(statistic({k: np.mean(v) for k, v in samples.items()}))
        if not enough(samples):
            out.append(("inconclusive", point))
            continue
        low, high = interval(bootstrap(samples, statistic, rng))
        inside, outside = (
            (high <= bound, low > bound) if side == "<=" else (low >= bound, high < bound)
        )
        out.append(("held" if inside else "not held" if outside else "inconclusive", point))
    return out


def met_by_mean(point: float, side: str, bound: float) -> bool:
    """Whether a criterion's statistic at the means lies inside its target."""
    return point <= bound if side == "<=" else point >= bound


def shortfall(verdicts: list[tuple[str, float]]) -> float:
    """How far the statistics at the means miss their bounds: the sum of relative misses.

    ``(point - bound) / |bound|`` for a missed ``<=`` criterion, ``(bound - point) / |bound|``
    for a missed ``>=`` one, 0 for a met one; a criterion without runs (nan) counts 1.
    """
    total = 0.0
    for (_, point), (*_, side, bound) in zip(verdicts, TARGETS, strict=True):
        if np.isnan(point):
            total += 1.0
        elif not met_by_mean(point, side, bound):
            total += abs(point - bound) / abs(bound)
    return total


def short_of(verdicts: list[tuple[str, float]]) -> str:
    """The criteria a variant does not hold, each with its verdict and statistic at the means."""
    missed = []
    for (verdict, point), (title, _, _, side, bound) in zip(verdicts, TARGETS, strict=True):
        if verdict != "held":
            by_mean = ", met by the mean" if met_by_mean(point, side, bound) else ""
            missed.append(f"{title} is {verdict} ({number(point)}{by_mean})")
    return "; ".join(missed)


ATTACK_EPS = EVAL_EPS
"""The eps of the behaviour-under-attack verdicts (Table II's)."""


def frm_lowers_failure_under_attack(
    groups: Runs, rng: np.random.Generator, eps: float = ATTACK_EPS
) -> dict:
    """Claim A: some FRM variant fails less than cat under the strongest attack (both modes).

    Held when some variant's 95% CI of (variant - cat) lies below 0, not held when every
    variant's lies above 0, inconclusive otherwise.
    """
    cat = [
        v for r in groups.get("cat", []) if (v := under_attack(r, eps, "failure_rate")) is not None
    ]
    rows, states = [], []
    for name, group in groups.items():
        if name == "cat" or not group or group[0]["record"]["config"]["loss"]["variant"] == "cat":
            continue
        mine = [v for r in group if (v := under_attack(r, eps, "failure_rate")) is not None]
        samples = {"cat": cat, name: mine}
        if not enough(samples):
            states.append("unclear")
            continue
        low, high = interval(bootstrap(samples, lambda m, n=name: m[n] - m["cat"], rng))
        rows.append(f"{name} {bounds(low, high)}")
        states.append("lower" if high < 0 else "higher" if low > 0 else "unclear")
    if "lower" in states:
        verdict = "held"
    else:
        verdict = "not held" if states and all(s == "higher" for s in states) else "inconclusive"
    return claim(
        "A. an FRM variant fails less than cat under the strongest attack",
        "(not measured)",
        "; ".join(rows) or "-",
        f"at eps {eps:g}, failure rate as the mean of both modes: held when some variant's 95% CI "
        "of (variant - cat) lies below 0, not held when every one lies above 0",
        verdict,
    )


def value_deviation_ranks_failure(
    groups: Runs, rng: np.random.Generator, eps: float = ATTACK_EPS
) -> dict:
    """Claim B: Table II's value deviation ranks the runs as their failure under attack does.

    Spearman's rho over every run with both measurements, with a bootstrap over runs: held when
    its 95% interval lies above 0, not held below 0, inconclusive otherwise (the paper's
    decoupling of representation and behaviour predicts inconclusive or not held).
    """
    pairs = [
        (table2_value(run, "value_deviation_mean"), under_attack(run, eps, "failure_rate"))
        for group in groups.values()
        for run in group
    ]
    pairs = [(vd, f) for vd, f in pairs if vd is not None and f is not None]
    ours, verdict = "-", "inconclusive"
    if len(pairs) >= 3:
        rho, low, high = correlation_interval([vd for vd, _ in pairs], [f for _, f in pairs], rng)
        ours = f"rho {signed(rho, 2)} {bounds(low, high, 2)} over {len(pairs)} runs"
        verdict = verdict_above(low, high, 0.0)
    return claim(
        "B. value deviation ranks the runs as their failure under attack does",
        "decoupled",
        ours,
        f"Spearman's rho of Table II value deviation and failure rate under the strongest attack "
        f"at eps {eps:g}, over runs: held when its 95% interval lies above 0, not held below 0",
        verdict,
    )


def attack_claims(groups: Runs) -> list[dict]:
    """The two behaviour-under-attack verdicts, from one generator."""
    rng = np.random.default_rng(SEED)
    return [
        frm_lowers_failure_under_attack(groups, rng),
        value_deviation_ranks_failure(groups, rng),
    ]
