"""The page's figures, matplotlib PNGs from the loaded study (no timestamps: same bytes each run).

Each function draws one figure to ``out`` and returns its path, or None when nothing is there
to draw.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from frm_recipes.report.loading import (
    BLOCKS,
    VARIANTS,
    attack_eps,
    closed_loop,
    run_factor,
    sweep_values,
    under_attack,
)

COLORS = {"actor": "C0", "cat": "C1", "critic": "C2", "joint": "C3"}  # as Fig. 2 (curves.py)
EXTRA_COLORS = ("C4", "C5", "C6", "C7", "C8", "C9", "black", "sienna", "teal")  # the presets
SWEEP_PANELS = (
    ("crash rate", ("normal/crash_rate", "adversarial/crash_rate")),
    ("route completion", ("normal/route_completion", "adversarial/route_completion")),
    ("value deviation (attack eps 0.05)", ("value_deviation_mean",)),
    ("value bias (Q - return earned)", ("value_bias_mean",)),
)
CRASH_FACTORS = (
    ("normal/mean_speed", "mean speed, normal traffic (m/s)"),
    ("value_bias_mean", "value bias (Q - return earned)"),
    ("grad_norm_mean", "gradient norm of Q in the features (Table II)"),
)
SWEEP_MARKERS = {0.02: "v", 0.05: "o", 0.1: "^"}  # training eps of a run (the grid's: 0.05)


def _save(fig, out: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(out, dpi=120, metadata={"Software": None})
    plt.close(fig)
    return out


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


def sweep_figure(by_eps: dict[float, list[dict]], out: Path) -> Path:
    """Joint FRM against its training eps: one panel per `SWEEP_PANELS` entry."""
    import matplotlib.pyplot as plt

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
    return _save(fig, out)


def crash_figure(runs: list[dict], out: Path) -> Path:
    """Normal-traffic crash rate against each of `CRASH_FACTORS`, one point per run."""
    import matplotlib.pyplot as plt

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
    return _save(fig, out)


def gradient_figure(profiles: dict[str, list[dict]], out: Path) -> Path:
    """Mean |dQ/df| per observation block, one bar per group (mean +- std over its runs)."""
    import matplotlib.pyplot as plt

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
    return _save(fig, out)


ATTACK_PANELS = (
    ("failure rate", "failure_rate"),
    ("crash rate", "crash_rate"),
    ("route completion", "route_completion"),
)


def attack_figure(groups: dict[str, list[dict]], out: Path) -> Path | None:
    """Failure, crash rate and route completion under the strongest attack against eps.

    One row per traffic mode, one band (mean +- std over the group's measured runs) per group;
    eps 0 is the clean run. None when no run has an attack record.
    """
    import matplotlib.pyplot as plt

    measured = {name: [run for run in group if attack_eps(run)] for name, group in groups.items()}
    measured = {name: group for name, group in measured.items() if group}
    if not measured:
        return None
    fig, axes = plt.subplots(2, len(ATTACK_PANELS), figsize=(13, 7), sharex=True)
    for i, (name, group) in enumerate(measured.items()):
        eps = [e for e in attack_eps(group[0]) if all(e in attack_eps(r) for r in group)]
        extra = sum(n not in COLORS for n in list(measured)[:i])
        color = COLORS.get(name, EXTRA_COLORS[extra % len(EXTRA_COLORS)])
        for row, mode in enumerate(("normal", "adversarial")):
            for ax, (_, metric) in zip(axes[row], ATTACK_PANELS, strict=True):
                values = np.array(
                    [[under_attack(r, e, f"{mode}/{metric}") for e in eps] for r in group]
                )
                mean, std = values.mean(0), values.std(0)
                label = f"{name} ({len(group)})" if row == 0 else None
                ax.plot(eps, mean, marker="o", color=color, label=label)
                ax.fill_between(eps, mean - std, mean + std, color=color, alpha=0.15)
    for row, mode in enumerate(("normal", "adversarial")):
        for ax, (title, _) in zip(axes[row], ATTACK_PANELS, strict=True):
            ax.set(title=f"{title}, {mode} traffic", xlabel="eps" if row else None)
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("the strongest of the attacks at each eps (per run); band: mean +- std over runs")
    return _save(fig, out)


def adversary_figure(groups: dict[str, list[dict]], out: Path) -> Path | None:
    """Learned adversaries' learning curves: failure on the test scenes against frames.

    One line per victim run (colour: its variant), the mean of both traffic modes, PA-AD's
    training realiser; dashed: the failure rate of the training episodes. None without any.
    """
    import matplotlib.pyplot as plt

    curves = [
        (name, run, adversary)
        for name, group in groups.items()
        for run in group
        for adversary in run.get("adversaries") or []
    ]
    if not curves:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    names = list(dict.fromkeys(name for name, _, _ in curves))
    for name, _, adversary in curves:
        extra = sum(n not in COLORS for n in names[: names.index(name)])
        color = COLORS.get(name, EXTRA_COLORS[extra % len(EXTRA_COLORS)])
        history = adversary["history"]
        frames = [h["frames"] for h in history]
        test = [
            (h["eval/normal/failure_rate"] + h["eval/adversarial/failure_rate"]) / 2
            for h in history
        ]
        axes[0].plot(frames, test, color=color, alpha=0.8)
        axes[1].plot(frames, [h["train/failure_rate"] for h in history], color=color, ls="--")
    for name in names:
        extra = sum(n not in COLORS for n in names[: names.index(name)])
        axes[0].plot(
            [], [], color=COLORS.get(name, EXTRA_COLORS[extra % len(EXTRA_COLORS)]), label=name
        )
    axes[0].set(
        title="test scenes (CAT's protocol)", xlabel="adversary frames", ylabel="failure rate"
    )
    axes[1].set(title="training episodes since the last point", xlabel="adversary frames")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("learned adversaries (PA-AD, eps 0.05): one line per victim run")
    return _save(fig, out)


def strongest_figure(groups: dict[str, list[dict]], out: Path) -> Path | None:
    """Per variant, the strongest attack of each family and of all, by unsafe and failure rate.

    Bars: mean over the runs with an audit; whiskers: std. None without any audit.
    """
    import matplotlib.pyplot as plt

    from frm_recipes.report.audit import FAMILIES, clean_cell, mode_mean, strongest

    if not groups:
        return None
    bars = ("clean", *FAMILIES, "strongest")
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5), sharey=True)
    width = 0.8 / len(bars)
    for ax, metric, key in zip(
        axes, ("unsafe", "failure"), ("unsafe_rate", "failure_rate"), strict=True
    ):
        for b, bar in enumerate(bars):
            means, stds = [], []
            for group in groups.values():
                if bar == "clean":
                    values = [mode_mean(c, key) for r in group if (c := clean_cell(r))]
                else:
                    family = None if bar == "strongest" else bar
                    values = [s[1] for r in group if (s := strongest(r, metric, family))]
                means.append(np.mean(values) if values else np.nan)
                stds.append(np.std(values) if values else 0.0)
            x = np.arange(len(groups)) + (b - (len(bars) - 1) / 2) * width
            ax.bar(x, means, width, yerr=stds, label=bar, color=f"C{b}", capsize=2)
        ax.set_xticks(np.arange(len(groups)), list(groups), rotation=30, ha="right")
        ax.set(title=f"{metric} rate (mean of both modes)", ylim=(0, 1.05))
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=8, ncol=2)
    fig.suptitle("eps 0.05: the strongest attack of each family per run, by each metric")
    return _save(fig, out)


def burst_figure(groups: dict[str, list[dict]], out: Path) -> Path | None:
    """Unsafe rate against the number of attacked steps (from step 10), MAD and the worst push.

    One line per variant (mean over its runs with a ``burst`` audit section); None without any.
    """
    import matplotlib.pyplot as plt

    from frm_recipes.report.audit import mode_mean

    measured = {
        n: [r["audit"]["burst"] for r in g if "burst" in r["audit"]] for n, g in groups.items()
    }
    measured = {n: b for n, b in measured.items() if b}
    if not measured:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    names = list(measured)
    for name, bursts in measured.items():
        extra = sum(n not in COLORS for n in names[: names.index(name)])
        color = COLORS.get(name, EXTRA_COLORS[extra % len(EXTRA_COLORS)])
        lengths = list(bursts[0]["MAD"])
        for ax, attack in zip(axes, ("MAD", "push"), strict=True):
            cells = [b["MAD"] if attack == "MAD" else b[f"push {b['push']}"] for b in bursts]
            mean = [np.mean([mode_mean(c[k], "unsafe_rate") for c in cells]) for k in lengths]
            ax.plot(
                range(len(lengths)), mean, marker="o", color=color, label=f"{name} ({len(cells)})"
            )
            ax.set_xticks(range(len(lengths)), ["all" if int(k) >= 1000 else k for k in lengths])
    for ax, attack in zip(axes, ("MAD", "the run's most unsafe push"), strict=True):
        ax.set(title=attack, xlabel="attacked steps from step 10", ylim=(0, 1.02))
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("unsafe rate (mean of both modes)")
    axes[0].legend(fontsize=8)
    fig.suptitle("do attacked steps add up? eps 0.05, attack on steps 10 to 10 + k - 1 only")
    return _save(fig, out)


def fault_figure(groups: dict[str, list[dict]], out: Path) -> Path | None:
    """Failure rate against severity, one panel per sensor fault, one line per variant.

    Mean of both traffic modes, mean over the group's runs with a fault record (band: std);
    severity 0 is the clean policy. None without any fault record.
    """
    import matplotlib.pyplot as plt

    from frm_recipes.report.faults import fault_value
    from torchrl_frm.audit import SEVERITIES
    from torchrl_frm.envs.faults import FAULT_UNITS

    if not groups:
        return None
    fig, axes = plt.subplots(2, 4, figsize=(15, 7), sharey=True)
    for i, (name, group) in enumerate(groups.items()):
        extra = sum(n not in COLORS for n in list(groups)[:i])
        color = COLORS.get(name, EXTRA_COLORS[extra % len(EXTRA_COLORS)])
        for ax, (fault, severities) in zip(axes.flat, SEVERITIES.items(), strict=False):
            x = [0.0, *(abs(s) for s in severities)]
            rows = [[fault_value(r, fault, s) for s in (0.0, *severities)] for r in group]
            rows = [row for row in rows if None not in row]
            if not rows:
                continue
            values = np.array(rows)
            mean, std = values.mean(0), values.std(0)
            ax.plot(x, mean, marker="o", color=color, label=f"{name} ({len(rows)})")
            ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.12)
    for ax, (fault, severities) in zip(axes.flat, SEVERITIES.items(), strict=False):
        label = f"severity ({FAULT_UNITS[fault]})"
        if severities[0] < 0:
            label = f"|severity| ({FAULT_UNITS[fault]}; the severities are negative)"
        ax.set(title=fault, xlabel=label, ylim=(0, 1.02))
        ax.grid(alpha=0.3)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    axes.flat[-1].axis("off")
    axes.flat[-1].legend(handles, labels, fontsize=8, loc="center")
    axes[0, 0].set_ylabel("failure rate (both modes)")
    axes[1, 0].set_ylabel("failure rate (both modes)")
    fig.suptitle("CAT's protocol under sensor faults, 100 test scenes; band: std over runs")
    return _save(fig, out)


def transfer_figure(groups: dict[str, list[dict]], out: Path) -> Path | None:
    """Failure rate per group on both backends, clean and under each attack (mean; bar: std).

    One panel per condition (clean, MAD, strongest push, learned adversary, every attack); in
    each, per group, the batched simulator's bar beside MetaDrive's. None without a record.
    """
    import matplotlib.pyplot as plt

    from frm_recipes.report.transfer import ATTACK_NAMES, ATTACKS, BACKENDS, cell

    if not groups:
        return None
    conditions = ("clean", *ATTACKS)
    fig, axes = plt.subplots(1, len(conditions), figsize=(3.2 * len(conditions), 3.8), sharey=True)
    width = 0.38
    for ax, condition in zip(axes, conditions, strict=True):
        for k, backend in enumerate(BACKENDS):
            means, stds = [], []
            for group in groups.values():
                values = [v for r in group if (v := cell(r, backend, condition)) is not None]
                means.append(np.mean(values) if values else np.nan)
                stds.append(np.std(values) if values else 0.0)
            x = np.arange(len(groups)) + (k - 0.5) * width
            ax.bar(x, means, width, yerr=stds, capsize=3, color=f"C{k}", label=backend)
        ax.set_xticks(np.arange(len(groups)), list(groups), rotation=20, fontsize=8)
        ax.set(title=ATTACK_NAMES.get(condition, condition), ylim=(0, 1.02))
        ax.grid(alpha=0.3, axis="y")
    axes[0].set_ylabel("failure rate (both modes)")
    axes[0].legend(fontsize=8)
    fig.suptitle("the same policies on the batched simulator and on MetaDrive, eps 0.05")
    return _save(fig, out)
