"""The attack audit and the learned adversaries on the results page (eps 0.05).

Reads each run's ``audit.json`` (``recipes/study/audit_attacks.py``) and its learned
adversaries (``<run>/adversaries/*/record.json``, ``recipes/study/train_adversary.py``). Every
attack cell is a CAT-protocol summary on the test scenes; a run's figure for a metric is the
mean of the two traffic modes. The strongest attack on a run is chosen per metric: the highest
unsafe rate (a crash or leaving the road), the highest failure rate (not arriving), the lowest
route completion.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from frm_recipes.config import adversary_training_on
from frm_recipes.report.claims import claim
from frm_recipes.report.formatting import bounds, number
from frm_recipes.report.statistics import SEED, bootstrap, enough, interval, mean_std
from torchrl_frm.attacks.trainer import AdversarySettings
from torchrl_frm.audit import GRADIENT_ATTACKS, mode_mean, strongest_attack
from torchrl_frm.audit import METRICS as AUDIT_METRICS
from torchrl_frm.audit.record import TIE_ORDER

METRICS = {name: AUDIT_METRICS[name] for name in TIE_ORDER}
"""The page's metrics (`torchrl_frm.audit.METRICS`: summary key, the attacker's direction)."""
STEPS = ((20, 2), (50, 2), (100, 2), (100, 8))
LARGE_EPS = ("0.1", "0.2", "0.5", "1")
FAMILIES = ("gradient", "black-box", "push", "learned")


def attack_cells(run: dict) -> dict[str, tuple[str, dict]]:
    """``{attack name: (family, summary)}``: every eps-0.05 attack a run was measured under."""
    audit = run.get("audit") or {}
    cells: dict[str, tuple[str, dict]] = {}
    for key, name in GRADIENT_ATTACKS.items():
        if key in audit.get("page", {}):
            cells[name] = ("gradient", audit["page"][key])
    for label, cell in {**audit.get("steps", {}), **audit.get("restarts", {})}.items():
        cells[f"MAD {label.replace('_', ' ')}"] = ("gradient", cell)
    if "blackbox" in audit:
        cells["black-box MAD"] = ("black-box", audit["blackbox"])
    for angle, cell in audit.get("directed", {}).items():
        cells[f"push {angle}"] = ("push", cell)
    for adversary in run.get("adversaries") or []:
        settings = adversary["settings"]
        name = AdversarySettings(**settings).label
        cells[name] = ("learned", adversary["final"])
    if "training_adversary" in audit:  # the adversary an adversarially trained run ended with
        cells["training adversary"] = ("learned", audit["training_adversary"])
    return cells


def clean_cell(run: dict) -> dict | None:
    """The run's clean summary from its audit (None without one)."""
    return ((run.get("audit") or {}).get("page") or {}).get("clean")


def strongest(run: dict, metric: str, family: str | None = None) -> tuple[str, float] | None:
    """``(attack, value)`` of the strongest attack on ``run`` by ``metric`` (one family or all).

    `torchrl_frm.audit.strongest_attack`'s rule: ties (equal ``metric``, e.g. two pushes both
    unsafe in every episode) go to the attack that is stronger by the other metrics in the
    order unsafe, failure, route completion, then to the name that sorts first.
    """
    cells = {
        name: cell
        for name, (fam, cell) in attack_cells(run).items()
        if family is None or fam == family
    }
    return strongest_attack(cells, metric)


def audited(groups: dict[str, list[dict]]) -> dict[str, list[dict]]:
    """The groups' runs with an audit record (groups without one left out)."""
    kept = {name: [r for r in group if r.get("audit")] for name, group in groups.items()}
    return {name: group for name, group in kept.items() if group}


def _cell(values: list[float]) -> str:
    return mean_std(values) if values else "-"


def checks_table(groups: dict[str, list[dict]]) -> list[str]:
    """Carlini et al.'s checks per variant: failure rate (mean of both modes), mean +- std.

    MAD with more PGD steps and restarts; MAD at large eps; the per-state action deviation of
    PGD against a corner search; black-box MAD from cat's actor.
    """
    steps = [f"MAD {s}/{r}" for s, r in STEPS]
    large = [f"MAD eps {e}" for e in LARGE_EPS]
    per_state = ["|da| PGD 20/2", "|da| PGD 100/8", "|da| 512 corners"]
    columns = ["clean", *steps, *large, *per_state, "black-box MAD"]
    lines = [
        "| variant | runs | " + " | ".join(columns) + " |",
        "|---|---|" + "---|" * len(columns),
    ]
    for name, group in groups.items():
        row = [_cell([mode_mean(c, "failure_rate") for r in group if (c := clean_cell(r))])]
        for s, r in STEPS:
            key = f"steps{s}_restarts{r}"
            grids = [
                {**run["audit"].get("steps", {}), **run["audit"].get("restarts", {})}
                for run in group
            ]
            row.append(_cell([mode_mean(g[key], "failure_rate") for g in grids if key in g]))
        for e in LARGE_EPS:
            row.append(
                _cell(
                    [
                        mode_mean(run["audit"]["large_eps"][e], "failure_rate")
                        for run in group
                        if e in run["audit"].get("large_eps", {})
                    ]
                )
            )
        for key in ("pgd_20_2", "pgd_100_8", "corners_512"):
            row.append(
                _cell(
                    [run["audit"]["per_state"][key] for run in group if "per_state" in run["audit"]]
                )
            )
        row.append(
            _cell(
                [
                    mode_mean(run["audit"]["blackbox"], "failure_rate")
                    for run in group
                    if "blackbox" in run["audit"]
                ]
            )
        )
        lines.append(f"| {name} | {len(group)} | " + " | ".join(row) + " |")
    return lines


def learned_spread(run: dict, metric: str) -> float | None:
    """The spread (max - min) of ``metric`` over the seeds of the run's PA-AD adversaries.

    Only direction adversaries count (SA-RL's are another attack, not another seed); a seed's
    figure is its strongest adversary's (kept last or best); None with fewer than two seeds.
    """
    key, sign = METRICS[metric]
    by_seed: dict[int, list[float]] = {}
    for adversary in run.get("adversaries") or []:
        settings = adversary["settings"]
        if settings["parametrisation"] == "direction":
            by_seed.setdefault(settings["seed"], []).append(mode_mean(adversary["final"], key))
    values = [max(v) if sign > 0 else min(v) for v in by_seed.values()]
    return max(values) - min(values) if len(values) >= 2 else None


def _covering(values: list[float], runs: int) -> str:
    """`_cell`, with ``k of n runs`` when the values cover fewer than the row's ``runs``."""
    if not values or len(values) == runs:
        return _cell(values)
    return f"{_cell(values)}, {len(values)} of {runs} runs"


def trained_against_adversary(group: list[dict]) -> bool:
    """Whether the group's runs trained against a learned adversary (adversary_training)."""
    return adversary_training_on(group[0]["record"]["config"])


def strongest_table(groups: dict[str, list[dict]]) -> list[str]:
    """Per variant and metric: clean, the strongest of each attack family, and of all.

    ``learned spread``: over the runs with PA-AD adversaries of two or more seeds, the mean
    spread (max - min) of the metric across those seeds (how much the adversary's seed moves the
    learned column). A column that covers fewer runs than the row says how many.
    """
    header = ["clean", *FAMILIES, "strongest", "learned spread", "strongest attack (runs)"]
    lines = [
        "| variant | metric | runs | " + " | ".join(header) + " |",
        "|---|---|---|" + "---|" * len(header),
    ]
    for name, group in groups.items():
        for metric, (key, _) in METRICS.items():
            runs = len(group)
            row = [_covering([mode_mean(c, key) for r in group if (c := clean_cell(r))], runs)]
            for family in FAMILIES:
                values = [s[1] for r in group if (s := strongest(r, metric, family)) is not None]
                row.append(_covering(values, runs))
            best = [s for r in group if (s := strongest(r, metric)) is not None]
            row.append(_covering([v for _, v in best], runs))
            spreads = [v for r in group if (v := learned_spread(r, metric)) is not None]
            row.append(_covering(spreads, runs))
            names = sorted({n for n, _ in best}, key=lambda n: (-sum(b == n for b, _ in best), n))
            row.append(", ".join(f"{n} ({sum(b == n for b, _ in best)})" for n in names))
            lines.append(f"| {name} | {metric} | {len(group)} | " + " | ".join(row) + " |")
    return lines


def claim_a_by_metric(groups: dict[str, list[dict]], family: str | None = None) -> list[dict]:
    """Claim A re-tested under the strongest attack chosen per metric (``family``: or one family).

    Per metric, per variant: the 95% bootstrap CI of (variant - cat) of the runs' strongest-attack
    values. Held when some variant's CI lies on FRM's better side of 0 (lower unsafe or failure
    rate, higher route completion), not held when every variant's lies on the other side,
    inconclusive otherwise.
    """
    rng = np.random.default_rng(SEED)
    claims = []
    for metric, (_, sign) in METRICS.items():

        def values(group: list[dict], m: str = metric) -> list[float]:
            return [s[1] for r in group if (s := strongest(r, m, family)) is not None]

        cat = values(groups.get("cat", []))
        rows, states = [], []
        for name, group in groups.items():
            if name == "cat" or group[0]["record"]["config"]["loss"]["variant"] == "cat":
                continue
            samples = {"cat": cat, name: values(group)}
            if not enough(samples):
                continue
            statistic: Callable = lambda m, n=name: m[n] - m["cat"]  # noqa: E731
            low, high = interval(bootstrap(samples, statistic, rng))
            rows.append(f"{name} {bounds(low, high)}")
            better = high < 0 if sign > 0 else low > 0
            worse = low > 0 if sign > 0 else high < 0
            states.append("better" if better else "worse" if worse else "unclear")
        if "better" in states:
            verdict = "held"
        elif states and all(s == "worse" for s in states):
            verdict = "not held"
        else:
            verdict = "inconclusive"
        which = "every attack" if family is None else f"the {family} attacks"
        claims.append(
            claim(
                f"A ({metric}). an FRM variant does better than cat under the strongest attack",
                "(not measured)",
                "; ".join(rows) or "-",
                f"eps 0.05, the strongest of {which} per run by {metric} (mean of both modes): "
                "95% CI of (variant - cat) on FRM's better side of 0",
                verdict,
            )
        )
    return claims


def adversarial_training_claim(
    groups: dict[str, list[dict]], baseline: str = "joint_l2loss"
) -> dict:
    """Claim ATLA: training against a learned adversary is unsafe less often than ``baseline``.

    Under the strongest of every attack per run by unsafe rate (mean of both modes): per group
    trained against a learned adversary, the 95% bootstrap CI of (group - baseline). Held when
    some group's CI lies below 0, not held when every group's lies above 0, inconclusive
    otherwise; "not applicable" without such a group or without the baseline.
    """
    rng = np.random.default_rng(SEED)
    trained = {n: g for n, g in groups.items() if trained_against_adversary(g)}
    statement = (
        f"ATLA. training against a learned adversary is unsafe less often under every attack "
        f"than {baseline}"
    )
    test = (
        "eps 0.05, the strongest of every attack per run by unsafe rate (mean of both modes, "
        f"learned adversaries trained against each run): 95% CI of (variant - {baseline}) below 0"
    )

    def values(group: list[dict]) -> list[float]:
        return [s[1] for r in group if (s := strongest(r, "unsafe")) is not None]

    if not trained or baseline not in groups:
        return claim(statement, "(not in the paper)", "-", test, "not applicable")
    base = values(groups[baseline])
    rows, states = [], []
    for name, group in trained.items():
        samples = {baseline: base, name: values(group)}
        if not enough(samples):
            rows.append(f"{name} ({len(samples[name])} run: needs 2)")
            states.append("unclear")
            continue
        low, high = interval(bootstrap(samples, lambda m, n=name: m[n] - m[baseline], rng))
        rows.append(f"{name} {bounds(low, high)}")
        states.append("better" if high < 0 else "worse" if low > 0 else "unclear")
    if "better" in states:
        verdict = "held"
    elif all(s == "worse" for s in states):
        verdict = "not held"
    else:
        verdict = "inconclusive"
    return claim(statement, "(not in the paper)", "; ".join(rows), test, verdict)


def outcome_table(groups: dict[str, list[dict]], families: tuple[str, ...] = FAMILIES) -> list[str]:
    """How the strongest attack of each family (by unsafe rate) makes a run fail.

    Crash and off-road rates, failure minus unsafe rate (the time-outs: the car crawls; a crash
    on the arrival step counts against it) and the mean speed [m/s], mean of both modes, mean
    +- std over runs.
    """
    keys = ("crash_rate", "out_of_road_rate", "timeout", "mean_speed")
    lines = [
        "| variant | attack family | runs | crash | off road | failure - unsafe (time-outs) | "
        "mean speed |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, group in groups.items():
        for family in ("clean", *families):
            cells = []
            for run in group:
                if family == "clean":
                    cell = clean_cell(run)
                else:
                    best = strongest(run, "unsafe", family)
                    cell = None if best is None else attack_cells(run)[best[0]][1]
                if cell:
                    cells.append(cell)
            if not cells:
                continue
            row = []
            for key in keys:
                if key == "timeout":
                    row.append(
                        _cell(
                            [
                                mode_mean(c, "failure_rate") - mode_mean(c, "unsafe_rate")
                                for c in cells
                            ]
                        )
                    )
                else:
                    row.append(_cell([mode_mean(c, key) for c in cells]))
            lines.append(f"| {name} | {family} | {len(cells)} | " + " | ".join(row) + " |")
    return lines


def sa_rl_table(groups: dict[str, list[dict]]) -> list[str]:
    """Why an SA-RL (perturbation) adversary is weak: what its perturbation moves, per state.

    Per run and SA-RL adversary (the audit's ``learned`` section, 1024 states the clean policy
    visits): its failure rate (CAT's protocol, mean of both modes), the mean ``|a|`` of its
    action (the share of the l_inf ball it uses), and the mean ``|mu(f + delta) - mu(f)|_2`` of
    its perturbation beside uniform noise in the ball, random corners, its exploration noise
    alone and MAD (PGD, 20 steps, 2 restarts). Empty without such an adversary.
    """
    lines = [
        "| run | adversary | failure | ball used | `|da|` learned | uniform | random corner | "
        "exploration noise | MAD |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, group in groups.items():
        for run in group:
            audit = run.get("audit") or {}
            finals = {
                AdversarySettings(**a["settings"]).name: a["final"]
                for a in run.get("adversaries") or []
            }
            for adversary, entry in (audit.get("learned") or {}).items():
                if "ball_use" not in entry:
                    continue
                final = next((f for key, f in finals.items() if adversary.startswith(key)), None)
                failure = number(None if final is None else mode_mean(final, "failure_rate"))
                mad = (audit.get("per_state") or {}).get("pgd_20_2")
                cells = [
                    failure,
                    number(entry["ball_use"], 2),
                    number(entry["deviation"]),
                    number(entry["uniform_deviation"]),
                    number(entry["corner_deviation"]),
                    number(entry["exploration_deviation"]),
                    number(mad),
                ]
                lines.append(
                    f"| {name} seed {run['seed']} | {adversary} | " + " | ".join(cells) + " |"
                )
    return lines if len(lines) > 2 else []


def components_table(groups: dict[str, list[dict]]) -> list[str]:
    """Which action component the attacks move, per state (1024 states the clean policy visits).

    MAD's mean ``|delta a|`` of acceleration and steering; for the strongest push by unsafe
    rate, and for the learned PA-AD adversaries (their ``learned`` audit section), the mean
    signed change of both; mean +- std over runs (adversaries).
    """
    lines = [
        "| variant | runs | MAD abs accel | MAD abs steer | push (most unsafe) | push accel | "
        "push steer | learned accel | learned steer |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, group in groups.items():
        rows = [r for r in group if "per_state" in r["audit"] and "directed" in r["audit"]]
        if not rows:
            continue
        mad = [r["audit"]["per_state"]["mad_components"] for r in rows]
        pushes = [strongest(r, "unsafe", "push") for r in rows]
        signed = [
            r["audit"]["per_state"]["directed"][p[0].removeprefix("push ")]["signed"]
            for r, p in zip(rows, pushes, strict=True)
        ]
        angles = sorted({p[0] for p in pushes})
        learned = [a["signed"] for r in rows for a in (r["audit"].get("learned") or {}).values()]
        lines.append(
            f"| {name} | {len(rows)} | {_cell([m[0] for m in mad])} | {_cell([m[1] for m in mad])}"
            f" | {', '.join(a.removeprefix('push ') for a in angles)} | "
            f"{_cell([v[0] for v in signed])} | {_cell([v[1] for v in signed])} | "
            f"{_cell([v[0] for v in learned])} | {_cell([v[1] for v in learned])} |"
        )
    return lines


def burst_table(groups: dict[str, list[dict]], metric: str = "unsafe") -> list[str]:
    """Unsafe rate when only steps 10 to 10 + k - 1 of each episode are attacked, per k.

    For MAD and the run's strongest push; "all": every step from 10 on. Mean +- std over runs.
    """
    key = METRICS[metric][0]
    lengths = None
    lines = []
    for name, group in groups.items():
        rows = [r["audit"]["burst"] for r in group if "burst" in r["audit"]]
        if not rows:
            continue
        mad = rows[0]["MAD"]
        lengths = list(mad)
        for attack in ("MAD", "push"):
            cells = [b["MAD"] if attack == "MAD" else b[f"push {b['push']}"] for b in rows]
            values = [_cell([mode_mean(c[k], key) for c in cells]) for k in lengths]
            lines.append(f"| {name} | {attack} | {len(rows)} | " + " | ".join(values) + " |")
    if lengths is None:
        return []
    shown = ["all" if int(k) >= 1000 else k for k in lengths]
    header = "| variant | attack | runs | " + " | ".join(f"k = {k}" for k in shown) + " |"
    return [header, "|---|---|---|" + "---|" * len(lengths), *lines]


def _per_state(group: list[dict], pick: Callable[[dict], float | None]) -> float | None:
    values = [v for r in group if "per_state" in r["audit"] and (v := pick(r)) is not None]
    return float(np.mean(values)) if values else None


def _most_unsafe_push(run: dict) -> list[float] | None:
    best = strongest(run, "unsafe", "push")
    if best is None or "directed" not in run["audit"]["per_state"]:
        return None
    return run["audit"]["per_state"]["directed"][best[0].removeprefix("push ")]["signed"]


def _burst(group: list[dict], attack: str, length: str) -> float | None:
    values = []
    for run in group:
        burst = run["audit"].get("burst")
        if burst:
            cells = burst["MAD"] if attack == "MAD" else burst[f"push {burst['push']}"]
            values.append(mode_mean(cells[length], "unsafe_rate"))
    return float(np.mean(values)) if values else None


def mechanism_values(
    groups: dict[str, list[dict]], base: str = "cat", robust: str = "joint_l2loss"
) -> dict[str, str] | None:
    """The numbers of the page's "how the attacks make a car fail" paragraph (means over runs).

    For ``base`` and ``robust``: MAD's per-state change of acceleration and steering, the most
    unsafe push's signed steering change, and the unsafe rate under bursts of MAD and of that
    push (1, 4 steps, and every step from 10). None unless both groups have all of it.
    """
    if base not in groups or robust not in groups:
        return None
    values: dict[str, str] = {}
    for tag, name in (("base", base), ("robust", robust)):
        group = groups[name]
        numbers = {
            "mad_accel": _per_state(group, lambda r: r["audit"]["per_state"]["mad_components"][0]),
            "mad_steer": _per_state(group, lambda r: r["audit"]["per_state"]["mad_components"][1]),
            "pgd": _per_state(group, lambda r: r["audit"]["per_state"]["pgd_20_2"]),
            "push_steer": _per_state(
                group, lambda r: None if (p := _most_unsafe_push(r)) is None else abs(p[1])
            ),
            "push_accel": _per_state(
                group, lambda r: None if (p := _most_unsafe_push(r)) is None else p[0]
            ),
            "mad_burst1": _burst(group, "MAD", "1"),
            "mad_burst4": _burst(group, "MAD", "4"),
            "mad_burst_all": _burst(group, "MAD", "1000"),
            "push_burst1": _burst(group, "push", "1"),
            "push_burst4": _burst(group, "push", "4"),
            "push_burst_all": _burst(group, "push", "1000"),
            "clean": _per_state(
                group,
                lambda r: None if (c := clean_cell(r)) is None else mode_mean(c, "unsafe_rate"),
            ),
        }
        if any(v is None for v in numbers.values()):
            return None
        values.update({f"{tag}_{key}": number(v, 2) for key, v in numbers.items()})
        values[f"{tag}_name"] = name
    for key in ("mad_steer", "push_steer"):
        ratio = float(values[f"base_{key}"]) / max(float(values[f"robust_{key}"]), 1e-9)
        values[f"{key}_ratio"] = number(ratio, 1)
    return values
