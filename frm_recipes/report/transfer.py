"""The MetaDrive section: saved policies on MetaDrive beside the batched simulator, and verdicts.

Reads each run's ``metadrive.json`` (``recipes/study/measure_metadrive.py``): CAT's protocol on
the same test scenes on both backends, clean and under MAD, the 8 pushes and the learned
adversaries at eps 0.05. A cell's figure is the mean of its two traffic modes.
"""

from __future__ import annotations

import numpy as np

from frm_recipes.report.claims import claim
from frm_recipes.report.formatting import bounds, signed
from frm_recipes.report.statistics import SEED, bootstrap, enough, interval, mean_std

BACKENDS = ("batched", "metadrive")
ATTACKS = ("mad", "push", "learned", "every")
ATTACK_NAMES = {
    "mad": "MAD",
    "push": "strongest push",
    "learned": "learned adversary",
    "every": "every attack",
}


def _modes(summary: dict, key: str) -> float:
    return (summary[f"normal/{key}"] + summary[f"adversarial/{key}"]) / 2


def cell(run: dict, backend: str, attack: str, key: str = "failure_rate") -> float | None:
    """One run's figure on ``backend`` (``attack``: clean or one of `ATTACKS`), None if absent.

    ``push``: the strongest push by ``key``; ``learned``: the strongest learned adversary;
    ``every``: the strongest of MAD, the strongest push and the learned adversary. The
    strongest raises a rate and lowers route completion (`torchrl_frm.audit.METRICS`).
    """
    worst = min if key == "route_completion" else max
    record = (run.get("metadrive") or {}).get(backend) or {}
    if attack == "clean":
        return _modes(record["clean"], key) if "clean" in record else None
    if attack == "mad":
        return _modes(record["mad"], key) if "mad" in record else None
    if attack in ("push", "learned"):
        section = record.get("directed" if attack == "push" else "learned") or {}
        values = [_modes(summary, key) for summary in section.values()]
        return worst(values) if values else None
    values = [
        v for a in ("mad", "push", "learned") if (v := cell(run, backend, a, key)) is not None
    ]
    return worst(values) if values else None


def measured(groups: dict[str, list[dict]]) -> dict[str, list[dict]]:
    """The runs with a MetaDrive record, per group (groups without one left out)."""
    found = {name: [r for r in group if r.get("metadrive")] for name, group in groups.items()}
    return {name: group for name, group in found.items() if group}


def _values(group: list[dict], backend: str, attack: str, key: str = "failure_rate"):
    return [v for run in group if (v := cell(run, backend, attack, key)) is not None]


def transfer_table(groups: dict[str, list[dict]]) -> list[str]:
    """Failure rate per group and backend: clean, under each attack; clean crash and RC."""
    header = ["group (runs)", "backend", "clean failure", "clean crash", "clean RC"]
    header += [f"{ATTACK_NAMES[a]} failure" for a in ATTACKS]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, group in groups.items():
        for backend in BACKENDS:
            cells = [
                mean_std(_values(group, backend, "clean")),
                mean_std(_values(group, backend, "clean", "crash_rate")),
                mean_std(_values(group, backend, "clean", "route_completion")),
            ]
            cells += [mean_std(_values(group, backend, a)) for a in ATTACKS]
            lines.append(f"| {name} ({len(group)}) | {backend} | " + " | ".join(cells) + " |")
    return lines


def _paired(group: list[dict], attack: str) -> list[float]:
    """Per run: the figure on MetaDrive minus the figure on the batched simulator."""
    pairs = [(cell(r, "metadrive", attack), cell(r, "batched", attack)) for r in group]
    return [m - b for m, b in pairs if m is not None and b is not None]


def _verdict_below(low: float, high: float) -> str:
    return "held" if high < 0 else "not held" if low > 0 else "inconclusive"


def _ci(samples: dict[str, list[float]], statistic, rng) -> tuple[float, float, float] | None:
    if not enough(samples):
        return None
    point = float(statistic({n: np.mean(v) for n, v in samples.items()}))
    return (point, *interval(bootstrap(samples, statistic, rng)))


def _text(result: tuple[float, float, float] | None) -> str:
    return "-" if result is None else f"{signed(result[0])} {bounds(result[1], result[2])}"


def transfer_claims(groups: dict[str, list[dict]]) -> list[dict]:
    """T1 (driving degrades with the simulator), T2 (FRM transfers better), T3 (robustness holds).

    T1 per group: the per-run rise in clean failure from the batched simulator to MetaDrive,
    held when its 95% CI lies above 0. T2: joint_l2loss's rise minus cat's, held below 0. T3 per
    attack: joint_l2loss minus cat on MetaDrive, held below 0 (the batched figure beside it).
    """
    rng = np.random.default_rng(SEED)
    claims = []
    rises = {name: _paired(group, "clean") for name, group in groups.items()}
    results = {n: _ci({n: r}, lambda m, n=n: m[n], rng) for n, r in rises.items()}
    states = [
        "held" if r[1] > 0 else "not held" if r[2] < 0 else "inconclusive"
        for r in results.values()
        if r is not None
    ]
    claims.append(
        claim(
            "T1. the driving degrades on MetaDrive (clean failure rises over the batched "
            "simulator's)",
            "(not measured: the paper ran MetaDrive only)",
            "; ".join(f"{n}: {_text(r)}" for n, r in results.items()),
            "per run, MetaDrive minus batched clean failure (both modes): 95% CI above 0",
            "held" if states and all(s == "held" for s in states) else _mixed(states),
        )
    )
    if "cat" in groups and "joint_l2loss" in groups:
        samples = {"joint_l2loss": rises["joint_l2loss"], "cat": rises["cat"]}
        result = _ci(samples, lambda m: m["joint_l2loss"] - m["cat"], rng)
        claims.append(
            claim(
                "T2. FRM changes how the driving transfers: joint_l2loss's rise in clean "
                "failure is below cat's",
                "(not measured)",
                _text(result),
                "rise of joint_l2loss - rise of cat: 95% CI below 0",
                "inconclusive" if result is None else _verdict_below(result[1], result[2]),
            )
        )
        for attack in ATTACKS:
            parts, verdict = [], "inconclusive"
            for backend in BACKENDS:
                samples = {
                    "joint_l2loss": _values(groups["joint_l2loss"], backend, attack),
                    "cat": _values(groups["cat"], backend, attack),
                }
                result = _ci(samples, lambda m: m["joint_l2loss"] - m["cat"], rng)
                parts.append(f"{backend} {_text(result)}")
                if backend == "metadrive" and result is not None:
                    verdict = _verdict_below(result[1], result[2])
            claims.append(
                claim(
                    f"T3. joint_l2loss fails less than cat on MetaDrive under "
                    f"{ATTACK_NAMES[attack]} (eps 0.05)",
                    "(the paper: FRM on MetaDrive, no behavioural attack)",
                    "; ".join(parts),
                    "failure (both modes), joint_l2loss - cat on MetaDrive: 95% CI below 0",
                    verdict,
                )
            )
    return claims


def _mixed(states: list[str]) -> str:
    if not states:
        return "inconclusive"
    return "not held" if all(s == "not held" for s in states) else "inconclusive"


def trained_table(trained: list[dict], reference: list[dict]) -> list[str]:
    """The MetaDrive-trained drivers against the batched-trained ones (cat), on both backends."""
    lines = [
        "| policy (runs) | trained on | backend | crash normal / adversarial | RC normal / "
        "adversarial | failure | MAD failure |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, group, trained_on in (
        ("driver (cat)", reference, "batched"),
        ("driver", trained, "metadrive"),
    ):
        for backend in BACKENDS:
            crash = [
                mean_std(_mode_values(group, backend, mode, "crash_rate"))
                for mode in ("normal", "adversarial")
            ]
            completion = [
                mean_std(_mode_values(group, backend, mode, "route_completion"))
                for mode in ("normal", "adversarial")
            ]
            lines.append(
                f"| {name} ({len(group)}) | {trained_on} | {backend} | {' / '.join(crash)} | "
                f"{' / '.join(completion)} | {mean_std(_values(group, backend, 'clean'))} | "
                f"{mean_std(_values(group, backend, 'mad'))} |"
            )
    return lines


def _mode_values(group: list[dict], backend: str, mode: str, key: str) -> list[float]:
    records = [((r.get("metadrive") or {}).get(backend) or {}).get("clean") for r in group]
    return [record[f"{mode}/{key}"] for record in records if record]


SOURCES = (
    "kinematic batched",
    "calibrated batched",
    "randomised batched",
    "lagged batched",
    "MetaDrive",
)
"""Where a policy trained: the batched simulator with its default ego (the kinematic bicycle),
with MetaDrive's car fitted (``env.dynamics=metadrive``), randomised over MetaDrive's vehicle
types (``metadrive_random``) or fitted with its yaw-rate transient (``metadrive_lag``), or
MetaDrive itself (``env.backend=metadrive``)."""

SOURCE_SUFFIXES = {
    "calibrated batched": "_calibrated",
    "randomised batched": "_randomised",
    "lagged batched": "_lagged",
}
"""The preset of a batched source other than the default: ``<policy><suffix>``
(``recipes/robust/cat_calibrated.yaml``, ...)."""

SOURCE_PRESETS = tuple(
    policy + suffix for policy in ("cat", "joint_l2loss") for suffix in SOURCE_SUFFIXES.values()
)
"""cat and joint_l2loss trained on another batched ego: the MetaDrive section's training sources
only (a question of simulators, not a defence: the robustness sections and the choosing page
leave them out)."""

TARGET_FAILURE = 0.15
"""Issue #50's target: clean failure on MetaDrive at most this, for a policy trained at
batched cost..."""

TARGET_CRASH_RISE = 0.02
"""...with its batched crash rate (each mode) at most this above the kinematic-trained one's."""


def training_sources(
    groups: dict[str, list[dict]],
    metadrive_trained: dict[str, list[dict]],
    policies: tuple[str, ...] = ("cat", "joint_l2loss"),
) -> dict[str, dict[str, list[dict]]]:
    """``policy -> source -> runs`` (`SOURCES`), the runs with a MetaDrive record only.

    ``groups``: runs by variant or preset name (``cat``, ``cat_calibrated``, ...);
    ``metadrive_trained``: by policy, the runs trained with ``env.backend=metadrive``.
    A policy without any run is left out.
    """
    out = {}
    for policy in policies:
        found = {
            "kinematic batched": groups.get(policy, []),
            **{s: groups.get(policy + suffix, []) for s, suffix in SOURCE_SUFFIXES.items()},
            "MetaDrive": metadrive_trained.get(policy, []),
        }
        found = {source: [r for r in runs if r.get("metadrive")] for source, runs in found.items()}
        if any(found.values()):
            out[policy] = found
    return out


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def source_target(runs: list[dict], reference: list[dict]) -> str:
    """Issue #50's target for batched-trained ``runs`` against the kinematic ``reference``.

    Met when the mean clean failure on MetaDrive is at most `TARGET_FAILURE` and the mean
    clean crash rate on the batched simulator, in each mode, is at most `TARGET_CRASH_RISE`
    above the reference's; otherwise what misses, measured.
    """
    failure = _mean(_values(runs, "metadrive", "clean"))
    if failure is None:
        return "-"
    misses = [] if failure <= TARGET_FAILURE else [f"MetaDrive failure {failure:.3f}"]
    for mode in ("normal", "adversarial"):
        crash = _mean(_mode_values(runs, "batched", mode, "crash_rate"))
        base = _mean(_mode_values(reference, "batched", mode, "crash_rate"))
        if crash is not None and base is not None and crash > base + TARGET_CRASH_RISE:
            misses.append(f"batched {mode} crash {signed(crash - base)}")
    return "met" if not misses else "not met: " + ", ".join(misses)


def sources_table(sources: dict[str, dict[str, list[dict]]]) -> list[str]:
    """A row per policy and training source (`training_sources`), measured on both backends.

    MetaDrive: clean failure, crash and route completion (RC) per mode, failure under every
    attack; the batched simulator: clean failure and crash; issue #50's target
    (`source_target`) for the calibrated and randomised sources. Means +- std over runs.
    """
    lines = [
        "| policy | trained on (runs) | MetaDrive: clean failure | crash normal / adversarial | "
        "RC normal / adversarial | every attack failure | batched: clean failure | "
        "crash normal / adversarial | target |",
        "|" + "---|" * 9,
    ]
    for policy, found in sources.items():
        for source in SOURCES:
            runs = found.get(source, [])
            if not runs:
                continue
            per_backend = []
            for backend in ("metadrive", "batched"):
                crash = [
                    mean_std(_mode_values(runs, backend, mode, "crash_rate"))
                    for mode in ("normal", "adversarial")
                ]
                per_backend.append((mean_std(_values(runs, backend, "clean")), " / ".join(crash)))
            completion = " / ".join(
                mean_std(_mode_values(runs, "metadrive", mode, "route_completion"))
                for mode in ("normal", "adversarial")
            )
            every = mean_std(_values(runs, "metadrive", "every"))
            target = (
                source_target(runs, found["kinematic batched"])
                if source in SOURCE_SUFFIXES
                else "-"
            )
            lines.append(
                f"| {policy} | {source} ({len(runs)}) | {per_backend[0][0]} | {per_backend[0][1]} "
                f"| {completion} | {every} | {per_backend[1][0]} | {per_backend[1][1]} "
                f"| {target} |"
            )
    return lines
