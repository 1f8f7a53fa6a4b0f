"""The study's results page from the committed records: Tables I and II, Figs 2 and 3, claims.

    python recipes/report.py [--study results/study] [--out docs/results.md]

Reads ``<study>/<variant>_seed<k>/record.json`` and ``robustness.json`` (``recipes/measure.py``)
and, when present, the eps sweep's ``<study>/sweep/*/record.json`` (and ``robustness.json``, from
``python recipes/measure.py results/study/sweep/*/``); trains nothing. Writes the Markdown page and
its PNGs (``docs/figures/study_*.png``). Deterministic: the same records give the same page byte
for byte (fixed bootstrap seed, no timestamps).

Statistics: per run, the closed-loop figure is the mean of its last 5 evaluations
(``record.json``'s ``final``); across seeds, mean +- sample std. A claim's verdict comes from a
percentile bootstrap (10,000 resamples of the seeds of each variant, independently) of the
statistic the claim is about: *held* when the 95% interval lies on the claimed side of its
threshold, *not held* when it lies on the other side, *inconclusive* otherwise or when fewer than
2 seeds of a variant exist. Beyond the paper: the critics' calibration (value bias), the eps
sweep against its training eps, and Spearman's rank correlation of each run's crash rate with its
speed, value bias and gradient norm (a bootstrap over runs).
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from pathlib import Path

import numpy as np
import plot as curves_plot

from cli import ArgumentParser

VARIANTS = ("cat", "actor", "critic", "joint")
FRM = ("actor", "critic", "joint")
COLORS = {"actor": "C0", "cat": "C1", "critic": "C2", "joint": "C3"}  # as Fig. 2 (plot.py)
EXTRA_COLORS = ("C4", "C5", "C6", "C7", "C8", "C9", "black", "sienna", "teal")  # the presets
MODES = ("normal", "adversarial")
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
BLOCKS = (
    "ego",
    "navigation",
    "side_detector",
    "lane_detector",
    "lidar",
    "nearest_vehicles",
    "road_position",
)  # torchrl_frm.envs.observation.OBSERVATION_LAYOUT, in order
COMPLETION, ROUTE_LEFT, SPEED_NEEDED = 6, 8, 14  # navigation entries 0, 2 and 8 (driving.md)
NAVIGATION = slice(6, 16)  # OBSERVATION_LAYOUT["navigation"]
ROBUST_DIR = Path(__file__).resolve().parent / "robust"
EVAL_EPS = 0.05  # Table II's attack (measure.py --eps)
RESAMPLES = 10_000
MARGIN = 0.04  # the paper's "within about +-0.04 of CAT", in crash rate and RC
SEED = 0
ROOT = Path(__file__).resolve().parents[1]


def run_files(folder: Path, record: dict) -> dict:
    """``{"record", "robustness"}`` of a run folder (``robustness`` None if not measured)."""
    robustness = folder / "robustness.json"
    return {
        "record": record,
        "robustness": json.loads(robustness.read_text()) if robustness.exists() else None,
    }


def value_bias_of(run: dict) -> dict | None:
    """The run's ``value_bias`` section, or None (not measured, or measured before it existed)."""
    return (run["robustness"] or {}).get("value_bias")


def load_study(study: Path, variants: tuple[str, ...] = VARIANTS) -> dict[str, list[dict]]:
    """``variant -> [run]`` with each run's ``record`` and (if measured) ``robustness``."""
    runs: dict[str, list[dict]] = defaultdict(list)
    for folder in sorted(study.glob("*_seed*")):
        match = re.fullmatch(r"(\w+?)_seed(\d+)", folder.name)
        if not match or match.group(1) not in variants:
            continue
        record_path = folder / "record.json"
        if not record_path.is_file():
            continue
        record = json.loads(record_path.read_text())
        if not record.get("finished"):
            continue
        runs[match.group(1)].append({"seed": int(match.group(2)), **run_files(folder, record)})
    for variant in runs:
        runs[variant].sort(key=lambda run: run["seed"])
    return dict(runs)


def closed_loop(run: dict, mode: str, metric: str) -> float:
    """A run's final figure (mean of its last evaluations)."""
    return float(run["record"]["final"][f"{mode}/{metric}"])


def table2_value(run: dict, metric: str) -> float | None:
    """A run's Table II value, or None when it was not measured."""
    robustness = run["robustness"]
    return None if robustness is None else float(robustness["table2"][metric])


def mean_std(values: list[float]) -> str:
    """``mean +- sample std`` (``-`` without values, no std with one)."""
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.3f} (1 seed)"
    return f"{np.mean(values):.3f} +- {np.std(values, ddof=1):.3f}"


def bootstrap(samples: dict[str, list[float]], statistic, rng: np.random.Generator) -> np.ndarray:
    """``RESAMPLES`` values of ``statistic({variant: resampled mean})``, seeds drawn per variant."""
    means = {}
    for name, values in samples.items():
        values = np.asarray(values, dtype=float)
        picks = rng.integers(0, len(values), size=(RESAMPLES, len(values)))
        means[name] = values[picks].mean(1)
    return statistic(means)


def interval(draws: np.ndarray) -> tuple[float, float]:
    """The percentile 95% interval."""
    low, high = np.percentile(draws, [2.5, 97.5])
    return float(low), float(high)


def verdict_above(low: float, high: float, threshold: float) -> str:
    """The claim "the statistic exceeds ``threshold``"."""
    if low > threshold:
        return "held"
    if high < threshold:
        return "not held"
    return "inconclusive"


def lowest_of_all(samples: dict[str, list[float]], variant: str, rng: np.random.Generator) -> str:
    """The claim "``variant`` has the lowest mean" of all ``samples``.

    Held when every other variant's 95% CI of (other - variant) lies above 0, not held when one
    lies below 0, inconclusive otherwise.
    """
    intervals = [
        interval(bootstrap(samples, lambda m, o=other: m[o] - m[variant], rng))
        for other in samples
        if other != variant
    ]
    if all(low > 0 for low, _ in intervals):
        return "held"
    return "not held" if any(high < 0 for _, high in intervals) else "inconclusive"


def enough(samples: dict[str, list[float]]) -> bool:
    """At least two seeds of every variant involved."""
    return all(len(values) >= 2 for values in samples.values())


def claims(runs: dict[str, list[dict]]) -> list[dict]:
    """Each of the paper's claims with the paper's figure, ours, the test and the verdict."""
    rng = np.random.default_rng(SEED)

    def t2(variant: str, metric: str) -> list[float]:
        values = [table2_value(run, metric) for run in runs.get(variant, [])]
        return [v for v in values if v is not None]

    def cl(variant: str, mode: str, metric: str) -> list[float]:
        return [closed_loop(run, mode, metric) for run in runs.get(variant, [])]

    out = []

    def add(claim: str, paper: str, ours: str, test: str, verdict: str) -> None:
        out.append({"claim": claim, "paper": paper, "ours": ours, "test": test, "verdict": verdict})

    # 1: critic FRM cuts value deviation > 6x (mean and q95)
    parts = []
    for metric in ("value_deviation_mean", "value_deviation_q95"):
        samples = {"cat": t2("cat", metric), "critic": t2("critic", metric)}
        if not enough(samples):
            parts.append(("-", "inconclusive"))
            continue
        draws = bootstrap(samples, lambda m: m["cat"] / m["critic"], rng)
        low, high = interval(draws)
        ratio = np.mean(samples["cat"]) / np.mean(samples["critic"])
        parts.append((f"{ratio:.2f}x [{low:.2f}, {high:.2f}]", verdict_above(low, high, 6.0)))
    verdicts = {v for _, v in parts}
    add(
        "1. critic FRM cuts value deviation > 6x (mean and q95)",
        "6.4x / 4.5x",
        f"mean {parts[0][0]}, q95 {parts[1][0]}",
        "95% CI of cat / critic above 6 for both",
        "held"
        if verdicts == {"held"}
        else "not held"
        if "not held" in verdicts
        else "inconclusive",
    )
    # 2: critic FRM has the lowest gradient norm
    samples = {v: t2(v, "grad_norm_mean") for v in VARIANTS}
    if enough(samples):
        verdict = lowest_of_all(samples, "critic", rng)
        ratio = np.mean(samples["cat"]) / np.mean(samples["critic"])
        ours = f"cat / critic {ratio:.2f}x"
    else:
        verdict, ours = "inconclusive", "-"
    add(
        "2. critic FRM gives the largest cut in gradient norm",
        "4.7x, lowest",
        ours,
        "95% CI of (other - critic) above 0 for cat, actor and joint",
        verdict,
    )
    # 3: joint FRM cuts policy KL > 75% and has the lowest KL
    samples = {v: t2(v, "policy_kl_mean") for v in VARIANTS}
    if enough(samples):
        low, high = interval(bootstrap(samples, lambda m: 1 - m["joint"] / m["cat"], rng))
        cut = verdict_above(low, high, 0.75)
        lowest = lowest_of_all(samples, "joint", rng)
        verdict = (
            "held"
            if cut == lowest == "held"
            else "not held"
            if "not held" in (cut, lowest)
            else "inconclusive"
        )
        point = 1 - np.mean(samples["joint"]) / np.mean(samples["cat"])
        ours = f"cut {point:.0%} [{low:.0%}, {high:.0%}]"
    else:
        verdict, ours = "inconclusive", "-"
    add(
        "3. joint FRM cuts policy KL > 75% and has the lowest KL",
        "-79%, lowest",
        ours,
        "95% CI of 1 - joint / cat above 0.75, and of (other - joint) above 0 for every other",
        verdict,
    )
    # 4: actor FRM raises policy KL
    samples = {"cat": t2("cat", "policy_kl_mean"), "actor": t2("actor", "policy_kl_mean")}
    if enough(samples):
        low, high = interval(bootstrap(samples, lambda m: m["actor"] - m["cat"], rng))
        verdict = verdict_above(low, high, 0.0)
        ours = (
            f"{np.mean(samples['actor']) - np.mean(samples['cat']):+.3f} [{low:+.3f}, {high:+.3f}]"
        )
    else:
        verdict, ours = "inconclusive", "-"
    add("4. actor FRM raises policy KL", "+3.54", ours, "95% CI of actor - cat above 0", verdict)
    # 5: no FRM variant lowers crash rates clearly (all within +-0.04 of cat)
    rows, states, better = [], [], []
    for variant in FRM:
        for mode in MODES:
            samples = {
                "cat": cl("cat", mode, "crash_rate"),
                variant: cl(variant, mode, "crash_rate"),
            }
            if not enough(samples):
                states.append("unclear")
                better.append((f"{variant} crash {mode}", "unclear"))
                continue
            low, high = interval(bootstrap(samples, lambda m, v=variant: m[v] - m["cat"], rng))
            rows.append(f"{variant} {mode[:3]} [{low:+.3f}, {high:+.3f}]")
            states.append(
                "lower"
                if high < -MARGIN
                else "higher"
                if low > MARGIN
                else "within"
                if -MARGIN <= low and high <= MARGIN
                else "unclear"
            )
            state = "yes" if high < -MARGIN else "no" if low > -MARGIN else "unclear"
            better.append((f"{variant} crash {mode}", state))
    verdict = (
        "held"
        if states and all(s == "within" for s in states)
        else "not held"
        if {"lower", "higher"} & set(states)
        else "inconclusive"
    )
    add(
        "5. no FRM variant lowers crash rates clearly (all within +-0.04 of cat)",
        "-0.025 to +0.041",
        "; ".join(rows) or "-",
        "95% CI of (variant - cat) inside [-0.04, 0.04] for every variant and mode; "
        "not held if one lies wholly below -0.04 or above +0.04",
        verdict,
    )
    # 6: every FRM variant lowers route completion; actor the most, joint the least
    drops, states = {}, []
    for variant in FRM:
        samples = {
            "cat": cl("cat", "normal", "route_completion"),
            variant: cl(variant, "normal", "route_completion"),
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
        rc = {v: cl(v, "normal", "route_completion") for v in FRM}
        pairs = [  # the claimed order, as "first - second < 0" in RC change
            interval(bootstrap(rc, lambda m, a=a, b=b: m[a] - m[b], rng))
            for a, b in (("actor", "critic"), ("critic", "joint"))
        ]
        reversed_ = interval(bootstrap(rc, lambda m: m["actor"] - m["joint"], rng))
        if all(high < 0 for _, high in pairs):
            order = "held"
        elif reversed_[0] > 0 or any(low > 0 for low, _ in pairs):
            order = "not held"
    states.append(order)
    verdict = (
        "held"
        if all(s == "held" for s in states)
        else "not held"
        if "not held" in states
        else "inconclusive"
    )
    add(
        "6. every FRM variant lowers route completion; actor the most, joint the least",
        "-0.287 / -0.103 / -0.081 (normal)",
        "; ".join(f"{v} {d:+.3f} [{lo:+.3f}, {hi:+.3f}]" for v, (d, lo, hi) in drops.items())
        or "-",
        "95% CI of (variant - cat) normal RC below 0 for each, and of actor - critic and "
        "critic - joint below 0 (the order); not held if one lies above 0, or actor - joint does",
        verdict,
    )
    # 7: the thesis: the robustness of 1-2 comes without better closed-loop behaviour
    first = [c["verdict"] for c in out[:2]]
    if first != ["held", "held"]:
        verdict = "inconclusive"  # its premise (1-2) is not established
    elif any(state == "yes" for _, state in better):
        verdict = "not held"
    else:
        verdict = "held" if all(state == "no" for _, state in better) else "inconclusive"
    clearly = [label for label, state in better if state == "yes"]
    undecided = [label for label, state in better if state == "unclear"]
    add(
        "7. better value robustness (1-2) does not bring better closed-loop behaviour",
        "yes",
        f"claims 1-2: {', '.join(first)}; clearly better than cat: "
        f"{', '.join(clearly) or 'none'}; undecided: {', '.join(undecided) or 'none'}",
        "with 1 and 2 held: held when no FRM variant is clearly better than cat (95% CI of its "
        "crash change above -0.04 in both modes and of its normal RC change below +0.04), not "
        "held when one is (crash CI wholly below -0.04 or RC CI wholly above +0.04)",
        verdict,
    )
    return out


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
                    cell += f" ({np.mean(values) - base:+.3f})"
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


def q_growth(runs: dict[str, list[dict]], out: Path) -> Path | None:
    """The critic's Q at the actor's action over training (``-train/loss_actor``) per variant."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    drawn = False
    for variant in VARIANTS:
        group = [run["record"]["history"] for run in runs.get(variant, [])]
        group = [[row for row in history if "train/loss_actor" in row] for history in group]
        group = [history for history in group if history]
        if not group:
            continue
        length = min(len(history) for history in group)
        frames = [row["frames"] for row in group[0][:length]]
        values = np.array([[-row["train/loss_actor"] for row in h[:length]] for h in group])
        mean, std = values.mean(0), values.std(0)
        (line,) = ax.plot(frames, mean, color=COLORS[variant], label=f"{variant} ({len(group)})")
        ax.fill_between(frames, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set(xlabel="frames", ylabel="-(actor loss) = Q(f, pi(f))", title="Q in training batches")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120, metadata={"Software": None})
    plt.close(fig)
    return out


def fig3(runs: dict[str, list[dict]], out: Path) -> Path | None:
    """Fig. 3a (action deviation vs eps) and 3b (closed-loop route completion drop vs eps)."""
    import matplotlib.pyplot as plt

    measured = {
        v: [run["robustness"] for run in runs.get(v, []) if run["robustness"]] for v in VARIANTS
    }
    if not any(measured.values()):
        return None
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for variant, group in measured.items():
        if not group:
            continue
        for ax, key, metric in (
            (axes[0], "action_deviation", "action_deviation_mean"),
            (axes[1], "closed_loop", "route_completion_drop"),
        ):
            eps = [row["eps"] for row in group[0][key]]
            values = np.array([[row[metric] for row in run[key]] for run in group])
            mean, std = values.mean(0), values.std(0)
            (line,) = ax.plot(
                eps, mean, marker="o", color=COLORS[variant], label=f"{variant} ({len(group)})"
            )
            ax.fill_between(eps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    axes[0].set(xlabel="eps", ylabel="mean |mu(f+delta) - mu(f)|", title="3a: action deviation")
    axes[1].set(xlabel="eps", ylabel="route completion drop", title="3b: closed loop, normal")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("critic-targeted attack; band: mean +- std over seeds")
    fig.tight_layout()
    fig.savefig(out, dpi=120, metadata={"Software": None})
    plt.close(fig)
    return out


def load_sweep(study: Path, runs: dict[str, list[dict]]) -> dict[float, list[dict]]:
    """``eps -> [run]`` of joint runs, the sweep's (``<study>/sweep/``) and the grid's.

    Each run is ``{"record", "robustness"}`` as in :func:`load_study` (``robustness`` is None
    for a run ``measure.py`` has not measured).
    """
    by_eps: dict[float, list[dict]] = defaultdict(list)
    for path in sorted((study / "sweep").glob("*/record.json")):
        record = json.loads(path.read_text())
        if record.get("finished") and record["config"]["loss"]["variant"] == "joint":
            by_eps[float(record["config"]["loss"]["eps"])].append(run_files(path.parent, record))
    for run in runs.get("joint", []):
        by_eps[float(run["record"]["config"]["loss"]["eps"])].append(run)
    return dict(sorted(by_eps.items()))


def run_factor(run: dict, metric: str) -> float:
    """A run's ``mode/metric`` (record), ``value_bias_mean`` (calibration) or Table II metric."""
    if metric == "value_bias_mean":
        return float(value_bias_of(run)[metric])
    if "/" in metric:
        return float(run["record"]["final"][metric])
    return float(table2_value(run, metric))


def sweep_values(runs: list[dict], metric: str) -> list[float]:
    """One sweep metric (see :func:`run_factor`) over runs, measured ones only for the critic's."""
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


SWEEP_PANELS = (
    ("crash rate", ("normal/crash_rate", "adversarial/crash_rate")),
    ("route completion", ("normal/route_completion", "adversarial/route_completion")),
    ("value deviation (attack eps 0.05)", ("value_deviation_mean",)),
    ("value bias (Q - return earned)", ("value_bias_mean",)),
)


def sweep_section(by_eps: dict[float, list[dict]], out: Path, page: Path) -> list[str]:
    """Joint FRM against its training eps: closed loop, value deviation and value bias."""
    import matplotlib.pyplot as plt

    if len(by_eps) < 2:
        return []
    metrics = [metric for _, group in SWEEP_PANELS for metric in group]
    lines = [
        "## The eps sweep (joint FRM)",
        "",
        "Value deviation is Table II's (evaluation attack at eps 0.05 on the shared states) and "
        "value bias is the critic's Q minus the discounted return its policy earns (the "
        "calibration table's mean); both over the runs `measure.py` has measured (their count "
        "after the closed-loop seeds). The sweep tests the calibration section's account: the",
        "pull L = K alpha |grad_f Q|_1 grows with K alpha = 3 eps / 5, so if the account is",
        "right the value bias grows with the training eps.",
        "",
        "| eps | PGD step | seeds (measured) | crash normal | crash adversarial | RC normal "
        "| RC adversarial | value deviation | value bias |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    eps = list(by_eps)
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for ax, (title, group) in zip(axes.flat, SWEEP_PANELS, strict=True):
        for metric in group:
            values = [sweep_values(by_eps[e], metric) for e in eps]
            xs = [e for e, v in zip(eps, values, strict=True) if v]
            kept = [v for v in values if v]
            if not kept:
                continue
            mean = np.array([np.mean(v) for v in kept])
            std = np.array([np.std(v, ddof=1) if len(v) > 1 else 0.0 for v in kept])
            label = metric.split("/")[0] if "/" in metric else None
            (line,) = ax.plot(xs, mean, marker="o", label=label)
            ax.fill_between(xs, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        ax.set(xlabel="training eps", title=title)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("joint FRM, PGD step eps / 5 (0.05: the grid); band: mean +- std over seeds")
    fig.tight_layout()
    fig.savefig(out, dpi=120, metadata={"Software": None})
    plt.close(fig)
    for e, group in by_eps.items():
        cells = [mean_std(sweep_values(group, metric)) for metric in metrics]
        measured = len(sweep_values(group, "value_deviation_mean"))
        pgd_steps = sorted({pgd_step(run["record"]["config"]) for run in group})
        steps = ", ".join(f"{x:g}" for x in pgd_steps)
        lines.append(f"| {e:g} | {steps} | {len(group)} ({measured}) | " + " | ".join(cells) + " |")
    return [*lines, "", f"![eps sweep]({_relative(out, page)})", ""]


CRASH_FACTORS = (
    ("normal/mean_speed", "mean speed, normal traffic (m/s)"),
    ("value_bias_mean", "value bias (Q - return earned)"),
    ("grad_norm_mean", "gradient norm of Q in the features (Table II)"),
)
SWEEP_MARKERS = {0.02: "v", 0.05: "o", 0.1: "^"}  # training eps of a run (the grid's: 0.05)


def average_ranks(values: np.ndarray) -> np.ndarray:
    """Ranks (0-based) along the last axis, ties sharing their mean rank."""
    below = (values[..., None, :] < values[..., :, None]).sum(-1)
    at_most = (values[..., None, :] <= values[..., :, None]).sum(-1)
    return (below + at_most - 1) / 2


def rank_correlation(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Spearman's rho along the last axis (nan where one side is constant)."""
    rx, ry = average_ranks(x), average_ranks(y)
    rx, ry = rx - rx.mean(-1, keepdims=True), ry - ry.mean(-1, keepdims=True)
    scale = np.sqrt((rx**2).sum(-1) * (ry**2).sum(-1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return (rx * ry).sum(-1) / scale


def correlation_cell(x: list[float], y: list[float], rng: np.random.Generator) -> str:
    """``rho [low, high]``: Spearman's rho and a percentile bootstrap over runs."""
    x_arr, y_arr = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if len(x_arr) < 3:
        return "-"
    picks = rng.integers(0, len(x_arr), size=(RESAMPLES, len(x_arr)))
    draws = rank_correlation(x_arr[picks], y_arr[picks])
    low, high = np.nanpercentile(draws, [2.5, 97.5])
    return f"{float(rank_correlation(x_arr, y_arr)):+.2f} [{low:+.2f}, {high:+.2f}]"


def crash_section(runs: list[dict], out: Path, page: Path) -> list[str]:
    """What normal-traffic crash rate goes with, over the measured runs of grid and sweep."""
    import matplotlib.pyplot as plt

    runs = [run for run in runs if value_bias_of(run) is not None]
    if len(runs) < 3:
        return []
    side = [r for r in runs if r["record"]["config"]["loss"]["variant"] in ("critic", "joint")]
    rng = np.random.default_rng(SEED)
    lines = [
        "## What goes with crashing (not in the paper)",
        "",
        "Spearman's rank correlation between a run's normal-traffic crash rate and three of its",
        "figures, over the measured runs of the grid and the eps sweep, with a 95% bootstrap",
        "interval over runs. The calibration account predicts that among critic-side runs",
        "(critic and joint, any eps) crash rate rises with value bias; a critic that is flat in",
        "the features (a small gradient norm) would predict that it falls as the gradient norm",
        "grows.",
        "",
        f"| figure | all runs ({len(runs)}) | critic-side runs ({len(side)}) |",
        "|---|---|---|",
    ]
    for metric, title in CRASH_FACTORS:
        cells = [
            correlation_cell(
                [run_factor(run, metric) for run in group],
                [closed_loop(run, "normal", "crash_rate") for run in group],
                rng,
            )
            for group in (runs, side)
        ]
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    fig, axes = plt.subplots(1, len(CRASH_FACTORS), figsize=(13, 4), sharey=True)
    for ax, (metric, title) in zip(axes, CRASH_FACTORS, strict=True):
        for run in runs:
            loss = run["record"]["config"]["loss"]
            ax.scatter(
                run_factor(run, metric),
                closed_loop(run, "normal", "crash_rate"),
                color=COLORS[loss["variant"]],
                marker=SWEEP_MARKERS.get(float(loss["eps"]), "s"),
                alpha=0.8,
            )
        ax.set(xlabel=title)
        ax.grid(alpha=0.3)
    axes[0].set(ylabel="crash rate, normal traffic")
    handles = [
        plt.Line2D([], [], color=COLORS[v], marker="o", linestyle="", label=v) for v in VARIANTS
    ] + [
        plt.Line2D([], [], color="gray", marker=m, linestyle="", label=f"train eps {e:g}")
        for e, m in SWEEP_MARKERS.items()
    ]
    axes[-1].legend(handles=handles, fontsize=8)
    fig.suptitle("one point per run (mean of its last 5 evaluations; its critic's figures)")
    fig.tight_layout()
    fig.savefig(out, dpi=120, metadata={"Software": None})
    plt.close(fig)
    return [*lines, "", f"![crash factors]({_relative(out, page)})", ""]


def profile_of(run: dict) -> dict | None:
    """The run's ``gradient_profile`` and ``calibration`` sections merged, or None."""
    robustness = run["robustness"] or {}
    if "gradient_profile" not in robustness or "calibration" not in robustness:
        return None
    return {**robustness["gradient_profile"], **robustness["calibration"]}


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


def gradient_section(groups: dict[str, list[dict]], out: Path, page: Path) -> list[str]:
    """Per variant: mean |dQ/df| per observation block, dead features, Q against the bound."""
    import matplotlib.pyplot as plt

    profiles = {
        name: [p for p in (profile_of(run) for run in group) if p is not None]
        for name, group in groups.items()
    }
    profiles = {name: group for name, group in profiles.items() if group}
    if not profiles:
        return []
    header = " | ".join(name for name, _ in PROFILE_COLUMNS)
    lines = [
        f"| variant | runs | {header} |",
        "|---|---|" + "---|" * len(PROFILE_COLUMNS),
    ]
    for name, group in profiles.items():
        cells = [f"{np.mean([column(p) for p in group]):.3g}" for _, column in PROFILE_COLUMNS]
        lines.append(f"| {name} | {len(group)} | " + " | ".join(cells) + " |")
    fig, ax = plt.subplots(figsize=(11, 4))
    width = 0.8 / len(profiles)
    for i, (name, group) in enumerate(profiles.items()):
        values = np.array([[p["blocks"][b] for b in BLOCKS] for p in group])
        xs = np.arange(len(BLOCKS)) + (i - (len(profiles) - 1) / 2) * width
        extra = sum(n not in COLORS for n in list(profiles)[:i])
        color = COLORS.get(name, EXTRA_COLORS[extra % len(EXTRA_COLORS)])
        ax.bar(xs, values.mean(0), width, yerr=values.std(0), label=name, capsize=2, color=color)
    ax.set_xticks(np.arange(len(BLOCKS)), BLOCKS, fontsize=8)
    ax.set(yscale="log", ylabel="mean |dQ/df| (head 0)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7, ncol=2)
    fig.suptitle("the critic's gradient profile on the shared states; bars: mean +- std over runs")
    fig.tight_layout()
    fig.savefig(out, dpi=120, metadata={"Software": None})
    plt.close(fig)
    return [*lines, "", f"![gradient profile]({_relative(out, page)})", ""]


def deviation_budget(groups: dict[str, list[dict]]) -> list[str]:
    """Why value deviation and calibration pull apart: value deviation per unit of |grad Q|_1.

    Over every run with both a gradient profile and Table II, the value deviation (attack on
    every feature) is close to a fixed multiple of the critic's summed mean |dQ/df|; the target
    (value deviation at most cat's / 3) then caps that sum, and the sentence compares the cap
    with what cat's calibrated critic spends on the navigation block alone.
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
        return []
    ratios = np.array([vd / sum(p["per_feature"]) for vd, p in pairs])
    k = float(np.median(ratios))
    budget = np.mean(cat_vd) / 3 / k
    navigation = np.mean([sum(p["per_feature"][NAVIGATION]) for p in cat])
    route_left = np.mean([p["per_feature"][ROUTE_LEFT] for p in cat])
    target = np.mean(cat_vd) / 3
    spent = (
        f"more than the whole allowance, {navigation:.0f},"
        if navigation > budget
        else f"{navigation:.0f} of it"
    )
    return [
        f"What the first criterion asks for. Across the {len(pairs)} runs above with both",
        f"measurements, value deviation is {k:.3f} times the critic's sum of mean |dQ/df|",
        f"(median ratio; range {ratios.min():.3f}-{ratios.max():.3f}), i.e. about",
        f"{k / EVAL_EPS:.1f} eps |grad_f Q|_1 at the attack's eps {EVAL_EPS:g}. The target (value",
        f"deviation at most {target:.2f}) then allows a sum of about {budget:.0f}, and a critic",
        f"that reads the horizon as cat's calibrated critic does spends {spent} on the",
        f"navigation block alone (route left: {route_left:.0f}). Under the all-feature attack a",
        "critic meets the first criterion only by reading the horizon less than calibration",
        "needs, or perception far less than cat does; the restricted attack above measures",
        "the second way.",
        "",
    ]


def robust_presets(folder: Path = ROBUST_DIR) -> tuple[str, ...]:
    """The robust-FRM presets (``recipes/robust/<name>.yaml``), the variants beyond the paper."""
    return tuple(sorted(path.stem for path in folder.glob("*.yaml")))


def describe(config: dict) -> str:
    """A run's FRM settings in a few words, from its saved config."""
    loss = config["loss"]
    side = {"cat": "no FRM", "actor": "actor side", "critic": "critic side", "joint": "both sides"}
    parts = [side[loss["variant"]]]
    if loss["variant"] != "cat":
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
    return "; ".join(parts)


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


def beyond_section(
    runs: dict[str, list[dict]], beyond: dict[str, list[dict]], out: Path, page: Path
) -> list[str]:
    """Variants beyond the paper (the robust presets) against the study's cat and critic."""
    if not beyond:
        return []
    rng = np.random.default_rng(SEED)
    groups = {"cat": runs.get("cat", []), "critic": runs.get("critic", []), **beyond}
    header = " | ".join(title for title, _ in BEYOND_COLUMNS)
    lines = [
        "## Beyond the paper: robust critics",
        "",
        "Variants of `recipes/robust/` (`python recipes/study.py --variants <preset>`), each on",
        "the driver profile at its full budget, measured by `measure.py` like the grid, against",
        "the study's cat and critic cells. Closed loop as Table I; value deviation, policy KL and",
        "gradient norm as Table II (attack on every feature); value bias as the calibration",
        "table. Means +- sample std over seeds.",
        "",
        "| variant | settings | seeds |",
        "|---|---|---|",
    ]
    for name, group in groups.items():
        if group:
            lines.append(f"| {name} | {describe(group[0]['record']['config'])} | {len(group)} |")
    lines += ["", f"| variant | {header} |", "|---|" + "---|" * len(BEYOND_COLUMNS)]
    for name, group in groups.items():
        cells = [mean_std(sweep_values(group, metric)) for _, metric in BEYOND_COLUMNS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    masked = {
        name: [
            r["robustness"]["table2_perception"]
            for r in group
            if r["robustness"] and "table2_perception" in r["robustness"]
        ]
        for name, group in groups.items()
    }
    masked = {name: rows for name, rows in masked.items() if rows}
    if masked:
        lines += [
            "",
            "Table II with the attack restricted to the perception blocks (side detector, lane",
            "lines, lidar, nearest vehicles: what the masked presets train against):",
            "",
            "| variant | runs | value deviation | q95 | policy KL |",
            "|---|---|---|---|---|",
        ]
        for name, rows in masked.items():
            cells = [
                mean_std([row[m] for row in rows])
                for m in ("value_deviation_mean", "value_deviation_q95", "policy_kl_mean")
            ]
            lines.append(f"| {name} | {len(rows)} | " + " | ".join(cells) + " |")
    candidates = {  # a preset without FRM (cat_l2loss) is a baseline, not a candidate
        name: group
        for name, group in beyond.items()
        if group[0]["record"]["config"]["loss"]["variant"] != "cat"
    }
    return [
        *lines,
        *baseline_lines(groups, candidates),
        *target_lines(candidates, runs.get("cat", []), rng),
        *same_loss_target_lines(groups, candidates, rng),
        "The gradient profile of the new critics:",
        "",
        *gradient_section(groups, out, page),
        *deviation_budget(groups),
    ]


def td_loss(group: list[dict]) -> str:
    """The TD loss a group of runs trained with (``smooth_l1`` for records without the key)."""
    return group[0]["record"]["config"]["loss"].get("loss_function", "smooth_l1")


def cat_baselines(groups: dict[str, list[dict]]) -> dict[str, str]:
    """``{TD loss: name}`` of the groups of cat runs (no FRM), one per TD loss."""
    return {
        td_loss(group): name
        for name, group in groups.items()
        if group and group[0]["record"]["config"]["loss"]["variant"] == "cat"
    }


def baseline_lines(groups: dict[str, list[dict]], candidates: dict[str, list[dict]]) -> list[str]:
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
                cells.append(f"{np.mean(mine) / np.mean(theirs):.2f}x")
            else:
                cells.append(f"{np.mean(mine) - np.mean(theirs):+.3f}")
        rows.append(f"| {name} | {base} | {len(group)} | " + " | ".join(cells) + " |")
    if not rows:
        return []
    return [
        "",
        "Against cat trained with the same TD loss (the variant's mean over the baseline's; the",
        "l2 TD loss changes cat itself):",
        "",
        "| variant | baseline | seeds | value deviation | policy KL | crash normal | crash "
        "adversarial | RC normal |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
    ]


def target_lines(
    candidates: dict[str, list[dict]], cat: list[dict], rng: np.random.Generator
) -> list[str]:
    """The target table of the candidate variants and the recommendation it supports."""
    if not candidates:
        return []
    lines = [
        "",
        "The target for a recommended variant (mean over seeds, 100 test scenes), each criterion",
        "with the page's bootstrap rule against cat:",
        "",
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
        cells = [f"{v} ({point:.3f})" for v, point in verdicts]
        lines.append(
            f"| {name} | " + " | ".join(cells) + f" | {held[name]} ({by_mean[name]} by the mean) |"
        )
    winners = [name for name, count in held.items() if count == len(TARGETS)]
    best = max(candidates, key=lambda n: (held[n], by_mean[n], len(candidates[n]), n))
    seeds = len(candidates[best])
    return [
        *lines,
        "",
        "Each cell: the verdict, and in brackets the statistic at the means (value deviation: the",
        "ratio to cat's; crash rates and RC: the difference to cat's; value bias: its size).",
        "",
        "Recommendation: "
        + (
            f"{', '.join(winners)} meets every criterion."
            if winners
            else f"no variant meets the target yet; closest: {best} ({held[best]} of "
            f"{len(TARGETS)} criteria held, {by_mean[best]} met by the mean, "
            f"{seeds} seed{'s' if seeds != 1 else ''}). What stops it: "
            + short_of(verdicts_of[best])
            + "."
        ),
        "",
    ]


def same_loss_target_lines(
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
        cells = [f"{v} ({point:.3f})" for v, point in verdicts]
        rows.append(f"| {name} | {base} | " + " | ".join(cells) + f" | {held} |")
    if not rows:
        return []
    return [
        "The same target against the cat trained with the variant's own TD loss:",
        "",
        "| variant | baseline | " + " | ".join(title for title, *_ in TARGETS) + " | held |",
        "|---|---|" + "---|" * (len(TARGETS) + 1),
        *rows,
        "",
    ]


def short_of(verdicts: list[tuple[str, float]]) -> str:
    """The criteria a variant does not hold, each with its verdict and statistic at the means."""
    missed = []
    for (verdict, point), (title, _, _, side, bound) in zip(verdicts, TARGETS, strict=True):
        if verdict != "held":
            by_mean = ", met by the mean" if met_by_mean(point, side, bound) else ""
            missed.append(f"{title} is {verdict} ({point:.3f}{by_mean})")
    return "; ".join(missed)


def overestimation_section(runs: dict[str, list[dict]], out: Path, page: Path) -> list[str]:
    """Why the critic side overestimates: the gradient profile and the achievable bound."""
    table = gradient_section({v: runs.get(v, []) for v in VARIANTS}, out, page)
    if not table:
        return []
    return [
        "## Why the critic side overestimates (not in the paper)",
        "",
        "On the shared states, each critic's mean |dQ/df| (head 0, at the states' actions) per",
        "observation block, on three navigation entries (the fraction of the route completed,",
        "the metres of route left / 400, and the speed still needed to arrive in time), and",
        "the count of dead features (mean |dQ/df| < 0.05, of 101); then",
        "min(Q1, Q2) against the most that can still be earned from the state (0.1 per metre",
        "of route left, the arrival bonus, and at most 20 m of overshoot in the last 0.5 s",
        "step: `measure.achievable_bound`): the slope of Q in the metres of route left across",
        "the states (the bound's is 0.1; discounting makes a calibrated critic's smaller), the",
        "fraction of states where Q exceeds the bound, and the mean of Q minus the bound.",
        "",
        *table,
        "An account that fits these figures, in two steps that compound. (1) A lasso on the",
        "inputs. With sign steps from zero the worst-case TD loss is to first order",
        "l(|Q - y| + L), L = K alpha |grad_f Q|_1 = 0.03 |grad_f Q|_1; with the recipe's TD loss,",
        "TorchRL's default `smooth_l1` (Huber), that is the clean loss plus L wherever",
        "|Q - y| + L > 1, an l1 penalty on the critic's input gradient (exact for a linear",
        "critic: `test_worst_case_smooth_l1_loss_is_a_lasso_on_the_input_gradient`). Like a",
        "lasso it zeroes whole features and keeps one of a correlated set: the critic side",
        "reads progress as the fraction of the route completed and drops the metres left and",
        "the speed still needed (columns above): its Q grows",
        "by 0.01-0.04 per metre of route left where cat's grows by 0.06, and it reads",
        "the perception blocks 1.5-6x less than cat. (2) A median fit of aliased states. States",
        "that differ in what lies ahead (the route's length, the traffic) now look alike to the",
        "critic, so their targets differ, with the terminal ones (arrival, crash, time-out) in",
        "the tails; the Huber fit is l1 beyond its knee (residuals of several units are common",
        "at a Q scale of 25-50), so it fits something near their median, which ignores rare",
        "terminal outcomes, and the bootstrap r + gamma Q carries the excess towards",
        "r / (1 - gamma) (closed forms with the l2 TD loss:",
        "`test_critic_side_fits_between_mean_and_median_of_skewed_targets`,",
        "`test_critic_side_bias_is_amplified_by_the_bootstrap`). Step (2) alone, the page's",
        "first account, cannot put Q above the achievable bound when every state is seen",
        "apart: a state's targets are then nearly deterministic and their median is their",
        "mean. It predicts that a critic kept from pruning the horizon features (a",
        "perception-only mask), a regulariser that pulls Q towards no target (`smooth`) and a",
        "TD loss that fits means (`l2`, CAT's) each cut the overestimation; the screening",
        "below tests the three.",
        "",
    ]


def render(
    runs: dict[str, list[dict]],
    figures: Path,
    page: Path,
    study: Path,
    beyond: dict[str, list[dict]] | None = None,
) -> str:
    """The Markdown page; writes the figures next to it (``beyond``: the robust presets' runs)."""
    figures.mkdir(parents=True, exist_ok=True)
    records = [run["record"] for group in runs.values() for run in group]
    lines = [
        "# Results: the paper's study on this benchmark",
        "",
        "Generated by `python recipes/report.py` from the records in `results/study/`; do not",
        "edit by hand. TD3 x {cat, actor, critic, joint} FRM (eps 0.05, PGD step 0.01, 3 steps)",
        "on the `driver` profile (`recipes/profile/driver.yaml`). Our benchmark differs from",
        "the paper's (highway scenes, our reward and Q scale): compare signs, ratios and",
        "orderings, not absolute values. Closed-loop figures: mean of each run's last 5",
        "evaluations on the",
        "100 test scenes; across seeds, mean +- sample std.",
        "",
        "## Table I: closed loop (change against cat in brackets)",
        "",
        *table1(runs),
        "",
        "## Table II: robustness at eps 0.05 (shared states, evaluation attack)",
        "",
        *table2(runs),
        "",
        "## Critic calibration (not in the paper)",
        "",
        "Each run's critic (head 0) on its own policy's clean episodes, one per test scene in",
        "normal traffic (`torchrl_frm.metrics.value_bias`): Q at the action taken, the discounted",
        "return-to-go actually earned, their difference (value bias: positive = overestimation)",
        "and the one-step TD residual Q - (r + gamma Q(s', mu(s'))), mean and median. A critic",
        "fit to the mean of its targets has a mean residual near 0.",
        "",
        *calibration_table(runs),
        "",
        *overestimation_section(runs, figures / "study_gradient_profile.png", page),
    ]
    growth = q_growth(runs, figures / "study_q_growth.png")
    if growth is not None:
        lines += [
            "Q at the actor's action in the training batches, as the actor loss logs it (for the",
            "actor-side variants at the actor-side perturbed features, so a little lower):",
            "",
            f"![Q in training]({_relative(growth, page)})",
            "",
        ]
    if records:
        fig2 = curves_plot.plot(records, figures / "study_fig2.png")
        lines += ["## Fig. 2: learning curves", "", f"![Fig. 2]({_relative(fig2, page)})", ""]
    fig3_path = fig3(runs, figures / "study_fig3.png")
    if fig3_path is not None:
        lines += [
            "## Fig. 3: attacks against eps",
            "",
            f"![Fig. 3]({_relative(fig3_path, page)})",
            "",
        ]
    by_eps = load_sweep(study, runs)
    lines += sweep_section(by_eps, figures / "study_eps_sweep.png", page)
    grid_and_sweep = [run for v in VARIANTS if v != "joint" for run in runs.get(v, [])]
    grid_and_sweep += [run for group in by_eps.values() for run in group]
    lines += crash_section(grid_and_sweep, figures / "study_crash_factors.png", page)
    lines += [
        "## The paper's claims",
        "",
        "| claim | paper | ours | test | verdict |",
        "|---|---|---|---|---|",
        *[
            f"| {c['claim']} | {c['paper']} | {c['ours']} | {c['test']} | **{c['verdict']}** |"
            for c in claims(runs)
        ],
        "",
        "Runs per variant: "
        + ", ".join(f"{v} {len(runs.get(v, []))}" for v in VARIANTS)
        + " (the grid is 5 seeds each; a verdict needs at least 2).",
        "",
        *beyond_section(runs, beyond or {}, figures / "study_beyond_profile.png", page),
    ]
    return "\n".join(lines)


def _relative(path: Path, page: Path) -> str:
    return str(path.resolve().relative_to(page.resolve().parent))


def main(argv: list[str] | None = None) -> Path:
    """Parse the command line and write the page."""
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", type=Path, default=ROOT / "results" / "study")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results.md")
    args = parser.parse_args(argv)
    if not args.study.is_dir():
        parser.error(f"no study folder at {args.study}")
    runs = load_study(args.study)
    beyond = load_study(args.study, robust_presets())
    page = args.out
    page.parent.mkdir(parents=True, exist_ok=True)
    page.write_text(render(runs, page.parent / "figures", page, args.study, beyond))
    print(f"wrote {page}")
    return page


if __name__ == "__main__":
    main()
