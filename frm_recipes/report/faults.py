"""The sensor-fault section: each run's failure under graded sensor faults, and its verdicts.

A run's fault record is ``faults.json`` of ``recipes/study/measure_faults.py`` (``run["faults"]``):
CAT's protocol on the test scenes per fault and severity. A run's *fault failure* is its failure
rate (mean of both traffic modes) averaged over the seven faults at their middle severity
(`torchrl_frm.audit.MIDDLE`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from frm_recipes.report.audit import clean_cell, mode_mean, strongest
from frm_recipes.report.claims import claim
from frm_recipes.report.formatting import bounds, number, signed
from frm_recipes.report.loading import cat_baselines, td_loss, under_attack
from frm_recipes.report.statistics import (
    SEED,
    bootstrap,
    correlation_interval,
    enough,
    interval,
    mean_std,
    verdict_above,
)
from torchrl_frm.audit import MIDDLE, SEVERITIES
from torchrl_frm.envs.faults import FAULT_UNITS, FAULTS, SensorFaults

BASELINES = ("noise_l2loss", "faults_l2loss")
"""The robustness baselines without FRM: noise training and fault training (domain
randomisation)."""
METRICS = {"failure": "failure_rate", "crash": "crash_rate", "route completion": "route_completion"}


def fault_value(run: dict, fault: str, severity: float, key: str = "failure_rate") -> float | None:
    """``key`` (mean of both modes) of a run under ``fault`` at ``severity`` (0: clean), or None."""
    record = run.get("faults") or {}
    cell = (
        record.get("clean")
        if severity == 0
        else record.get("cells", {}).get(fault, {}).get(f"{severity:g}")
    )
    return None if cell is None else mode_mean(cell, key)


def fault_score(
    run: dict, key: str = "failure_rate", names: tuple[str, ...] | None = None
) -> float | None:
    """``key`` averaged over the faults ``names`` (default: all seven) at their middle severity.

    None unless all of them are measured.
    """
    chosen = MIDDLE if names is None else {name: MIDDLE[name] for name in names}
    values = [fault_value(run, name, severity, key) for name, severity in chosen.items()]
    return None if any(v is None for v in values) else float(np.mean(values))


def trained_faults(run: dict) -> frozenset[str]:
    """The faults (`torchrl_frm.envs.faults.FAULTS`) a run trained with (empty: none)."""
    config = run["record"]["config"].get("env", {}).get("faults")
    values = SensorFaults.from_dict(config).scalars()
    return frozenset(name for name, keys in FAULTS.items() if values[keys[0]] != 0)


def held_out_faults(groups: dict[str, list[dict]]) -> tuple[str, ...] | None:
    """The faults a fault-trained group never saw: the complement of its training faults.

    From the groups trained on some but not all of the seven faults; None without one, and
    ``ValueError`` when two such groups hold out different faults (one held-out set per page).
    """
    sets = {trained_faults(group[0]) for group in groups.values()}
    partial = {s for s in sets if s and s != frozenset(FAULTS)}
    if not partial:
        return None
    if len(partial) > 1:
        raise ValueError(f"groups hold out different faults: {sorted(map(sorted, partial))}")
    (seen,) = partial
    return tuple(name for name in FAULTS if name not in seen)


def measured(groups: dict[str, list[dict]]) -> dict[str, list[dict]]:
    """The groups' runs with a complete middle-severity fault record (empty groups dropped)."""
    kept = {n: [r for r in group if fault_score(r) is not None] for n, group in groups.items()}
    return {name: group for name, group in kept.items() if group}


def _candidates(groups: dict[str, list[dict]]) -> dict[str, list[dict]]:
    """The FRM variants: groups that are neither a cat run nor a baseline."""
    return {
        name: group
        for name, group in groups.items()
        if name not in BASELINES and group[0]["record"]["config"]["loss"]["variant"] != "cat"
    }


def middle_table(groups: dict[str, list[dict]]) -> list[str]:
    """Failure rate per fault at its middle severity, per variant (mean +- std over runs)."""
    header = " | ".join(f"{name} {MIDDLE[name]:g} {FAULT_UNITS[name]}" for name in MIDDLE)
    lines = [
        f"| variant (runs) | clean | {header} | mean of the faults |",
        "|---" * (len(MIDDLE) + 3) + "|",
    ]
    for name, group in groups.items():
        cells = [mean_std([fault_value(r, "clean", 0) for r in group])]
        cells += [mean_std([fault_value(r, f, s) for r in group]) for f, s in MIDDLE.items()]
        cells.append(mean_std([fault_score(r) for r in group]))
        lines.append(f"| {name} ({len(group)}) | " + " | ".join(cells) + " |")
    return lines


def summary_table(groups: dict[str, list[dict]]) -> list[str]:
    """Failure, crash rate and route completion, clean and averaged over the faults at middle."""
    lines = [
        "| variant (runs) | failure, clean | failure | crash rate | route completion |",
        "|---|---|---|---|---|",
    ]
    for name, group in groups.items():
        cells = [mean_std([fault_value(r, "clean", 0) for r in group])]
        cells += [mean_std([fault_score(r, key) for r in group]) for key in METRICS.values()]
        lines.append(f"| {name} ({len(group)}) | " + " | ".join(cells) + " |")
    return lines


def _difference(
    a: str, b: str, samples: dict[str, list[float]], rng: np.random.Generator
) -> tuple[str, str] | None:
    """``(95% CI of (a - b) in brackets, state)`` over the runs of ``samples``.

    ``better`` when the interval lies below 0, ``worse`` above, else ``unclear``; None without
    enough runs on either side.
    """
    if not enough(samples):
        return None
    statistic: Callable = lambda m: m[a] - m[b]  # noqa: E731
    low, high = interval(bootstrap(samples, statistic, rng))
    return bounds(low, high), "better" if high < 0 else "worse" if low > 0 else "unclear"


def _difference_states(
    groups: dict[str, list[dict]], pairs: list[tuple[str, str]], rng: np.random.Generator
) -> tuple[list[str], dict[tuple[str, str], str]]:
    """95% CI of (a - b) of the fault failure for each pair; ``better`` when it lies below 0."""
    rows, states = [], {}
    for a, b in pairs:
        samples = {a: [fault_score(r) for r in groups[a]], b: [fault_score(r) for r in groups[b]]}
        if (found := _difference(a, b, samples, rng)) is not None:
            rows.append(f"{a} - {b} {found[0]}")
            states[(a, b)] = found[1]
    return rows, states


def fault_claims(groups: dict[str, list[dict]]) -> list[dict]:
    """The section's verdicts over the runs with a fault record.

    F1 against cat and against the cat of the same TD loss (the squared loss alone moves the
    fault failure); F2a against both baselines; F2b against both baselines under the feature
    attacks (what noise training must match for FRM's PGD to buy nothing); F3 per attack set
    (the gradient attacks, every attack) on the failure rates and on their rise over the clean
    failure (which takes out how well a run drives unattacked).
    """
    rng = np.random.default_rng(SEED)
    candidates = _candidates(groups)
    cats = cat_baselines(groups)
    claims = []

    for tag, label, baseline in (
        ("F1a", "cat", lambda g: "cat" if "cat" in groups else None),
        ("F1b", "cat of the same TD loss", lambda g: cats.get(td_loss(g))),
    ):
        pairs = [(n, b) for n, g in candidates.items() if (b := baseline(g)) is not None]
        rows, states = _difference_states(groups, pairs, rng)
        claims.append(
            claim(
                f"{tag}. an FRM variant fails less than {label} under sensor faults",
                "(future work)",
                "; ".join(rows) or "-",
                "fault failure (the seven faults at their middle severity, both modes): 95% CI "
                f"of (variant - {label}) below 0",
                _verdict(list(states.values())),
            )
        )

    baselines = [b for b in BASELINES if b in groups]
    pairs = [(n, b) for n in candidates for b in baselines]
    rows, states = _difference_states(groups, pairs, rng)
    per_variant = [
        "better"
        if all(states.get((n, b)) == "better" for b in baselines) and baselines
        else "worse"
        if any(states.get((n, b)) == "worse" for b in baselines)
        else "unclear"
        for n in candidates
        if all((n, b) in states for b in baselines)
    ]
    claims.append(
        claim(
            "F2a. an FRM variant fails less than the noise- and fault-trained baselines",
            "(not measured)",
            "; ".join(rows) or "-",
            "fault failure: 95% CI of (variant - baseline) below 0 for both baselines",
            _verdict(per_variant) if len(baselines) == len(BASELINES) else "inconclusive",
        )
    )

    rows, per_variant = [], []
    for name in candidates:
        states = []
        for baseline in baselines:
            samples = {
                n: [
                    v for r in groups[n] if (v := under_attack(r, 0.05, "failure_rate")) is not None
                ]
                for n in (name, baseline)
            }
            if (found := _difference(name, baseline, samples, rng)) is not None:
                rows.append(f"{name} - {baseline} {found[0]}")
                states.append(found[1])
        if len(states) == len(BASELINES):
            per_variant.append(
                "better"
                if all(s == "better" for s in states)
                else "worse"
                if "worse" in states
                else "unclear"
            )
    claims.append(
        claim(
            "F2b. an FRM variant fails less than both baselines under the feature attacks",
            "(not measured)",
            "; ".join(rows) or "-",
            "failure under the strongest gradient attack at eps 0.05 (both modes): 95% CI of "
            "(variant - baseline) below 0 for both baselines",
            _verdict(per_variant),
        )
    )

    attack_sets = (
        (
            "the gradient attacks",
            lambda r: under_attack(r, 0.05, "failure_rate"),
            lambda r: under_attack(r, 0.0, "failure_rate"),
        ),
        (
            "every attack",
            lambda r: (s := strongest(r, "failure")) and s[1],
            lambda r: (c := clean_cell(r)) and mode_mean(c, "failure_rate"),
        ),
    )
    for label, attacked, clean in attack_sets:
        for measure, fault_of, attack_of in (
            ("failure", fault_score, attacked),
            (
                "rise over clean",
                lambda r: fault_score(r) - fault_value(r, "clean", 0),
                lambda r, a=attacked, c=clean: a(r) - c(r),
            ),
        ):
            pairs_xy = [
                (fault_of(r), attack_of(r))
                for g in groups.values()
                for r in g
                if attacked(r) is not None and clean(r) is not None
            ]
            if len(pairs_xy) < 3:
                continue
            x, y = zip(*pairs_xy, strict=True)
            rho, low, high = correlation_interval(list(x), list(y), rng)
            claims.append(
                claim(
                    f"F3. faults and feature attacks rank the runs alike ({measure}, {label})",
                    "(not measured)",
                    f"rho {signed(rho, 2)} {bounds(low, high, 2)} over {len(x)} runs",
                    f"Spearman's rho of the {measure} under faults and under the strongest of "
                    f"{label} at eps 0.05: 95% CI (bootstrap over runs) above 0",
                    verdict_above(low, high, 0.0),
                )
            )
    return claims


def _shows(trained: frozenset[str], held_out: tuple[str, ...], unseen_state: str | None) -> str:
    """What a group's fault failure shows: robustness, memorisation or neither, in words."""
    if trained >= set(held_out):
        return "trained on these faults: memorisation and robustness cannot be told apart"
    if unseen_state == "better":
        return "robustness: it fails less than plain cat on faults it never trained on"
    if unseen_state in ("worse", "unclear"):
        gain = "memorisation at most: " if trained else ""
        return gain + "no lead over plain cat on faults it never trained on"
    return "-"


def held_out_rows(groups: dict[str, list[dict]], held_out: tuple[str, ...]) -> list[str]:
    """Per group: the fault failure on the held-out faults and on the others, and what it shows.

    ``held_out``: `held_out_faults`. The comparison with plain cat of the same TD loss
    (`cat_baselines`) is the 95% CI of (group - cat) of the failure on the held-out faults.
    """
    rng = np.random.default_rng(SEED)
    cats = cat_baselines(groups)
    others = tuple(name for name in FAULTS if name not in held_out)
    lines = [
        f"| variant (runs) | trained on faults | failure, {', '.join(held_out)} (held out) | "
        f"failure, the other {len(others)} | held out: variant - plain cat (95% CI) "
        "| what it shows |",
        "|---|---|---|---|---|---|",
    ]
    for name, group in groups.items():
        trained = trained_faults(group[0])
        unseen = [fault_score(r, names=held_out) for r in group]
        seen = [fault_score(r, names=others) for r in group]
        baseline = cats.get(td_loss(group))
        difference, state = "-", None
        if baseline is not None and baseline != name:
            samples = {
                name: unseen,
                baseline: [fault_score(r, names=held_out) for r in groups[baseline]],
            }
            if (found := _difference(name, baseline, samples, rng)) is not None:
                difference, state = found
        lines.append(
            f"| {name} ({len(group)}) | {', '.join(n for n in FAULTS if n in trained) or 'none'} "
            f"| {mean_std(unseen)} | {mean_std(seen)} | {difference} | "
            f"{_shows(trained, held_out, state)} |"
        )
    return lines


def held_out_claims(groups: dict[str, list[dict]], held_out: tuple[str, ...]) -> list[dict]:
    """F4: the fair test of F2a, on the faults the held-out baseline never trained on.

    F4a: the held-out baseline fails less than plain cat of its TD loss there (fault training
    reaches faults it did not see); F4b: an FRM variant fails less than the held-out baseline
    there (FRM against domain randomisation, neither having seen these faults).
    """
    rng = np.random.default_rng(SEED)
    cats = cat_baselines(groups)
    baselines = [
        n for n, g in groups.items() if (t := trained_faults(g[0])) and not t >= set(held_out)
    ]
    score = {n: [fault_score(r, names=held_out) for r in g] for n, g in groups.items()}
    test = f"failure under {', '.join(held_out)} at their middle severity (both modes): 95% CI "

    def rows_and_states(pairs):
        rows, states = [], []
        for a, b in pairs:
            if (found := _difference(a, b, {a: score[a], b: score[b]}, rng)) is not None:
                rows.append(f"{a} - {b} {found[0]}")
                states.append(found[1])
        return rows, states

    pairs = [(b, cats[td_loss(groups[b])]) for b in baselines if td_loss(groups[b]) in cats]
    rows, states = rows_and_states(pairs)
    claims = [
        claim(
            "F4a. fault training fails less than plain cat under faults it never trained on",
            "(not measured)",
            "; ".join(rows) or "-",
            test + "of (held-out baseline - cat of its TD loss) below 0",
            _verdict(states),
        )
    ]
    rows, states = rows_and_states([(n, b) for n in _candidates(groups) for b in baselines])
    claims.append(
        claim(
            "F4b. an FRM variant fails less than fault training under faults neither trained on",
            "(not measured)",
            "; ".join(rows) or "-",
            test + "of (variant - held-out baseline) below 0",
            _verdict(states),
        )
    )
    return claims


def _verdict(states: list[str]) -> str:
    """Held when one comparison is better, not held when all are worse, else inconclusive."""
    if "better" in states:
        return "held"
    if states and all(s == "worse" for s in states):
        return "not held"
    return "inconclusive"


def fault_numbers(groups: dict[str, list[dict]]) -> dict[str, str]:
    """The section's numbers paragraph: each group's mean fault failure and its rise over clean.

    ``{"fault_means": "cat 0.333 (+0.245 over clean), ...", "fault_lowest": name}``, groups in
    order of their mean fault failure (ties by name).
    """
    means = {
        name: (
            float(np.mean([fault_score(r) for r in group])),
            float(np.mean([fault_score(r) - fault_value(r, "clean", 0) for r in group])),
        )
        for name, group in groups.items()
    }
    order = sorted(means, key=lambda n: (means[n][0], n))
    return {
        "fault_means": ", ".join(
            f"{n} {number(means[n][0])} ({signed(means[n][1])} over clean)" for n in order
        ),
        "fault_lowest": order[0],
    }


def measurement_cost(groups: dict[str, list[dict]]) -> dict[str, str]:
    """The cost of one policy's fault measurement, from the records' rollout wall times.

    ``{"fault_cost": "29 cells of 100 scenes in median 41 s (16-125 s over 41 policies; x86_64,
    1 threads)"}``: each policy's rollouts summed, then the median over policies, with the
    machines the records name.
    """
    seconds, machines, cells, scenes = [], set(), set(), set()
    for group in groups.values():
        for run in group:
            record = run["faults"]
            if record.get("rollouts"):
                seconds.append(sum(rollout["seconds"] for rollout in record["rollouts"]))
                cells.add(sum(rollout["cells"] for rollout in record["rollouts"]))
                scenes.add(len(record["scenario_ids"]))
                machines.add(record.get("machine", "machine not recorded"))
    if not seconds:
        return {"fault_cost": "not recorded"}
    cells_text, scenes_text = ("/".join(map(str, sorted(v))) for v in (cells, scenes))
    return {
        "fault_cost": f"{cells_text} cells of {scenes_text} scenes in median"
        f" {number(np.median(seconds), 0)} s ({number(min(seconds), 0)}-"
        f"{number(max(seconds), 0)} s over"
        f" {len(seconds)} policies; {' or '.join(sorted(machines))})"
    }


def severity_header() -> str:
    """The graded severities of each fault, for the page's prose."""
    return "; ".join(
        f"{name} {', '.join(f'{s:g}' for s in values)} {FAULT_UNITS[name]}"
        for name, values in SEVERITIES.items()
    )
