"""Learning curves of recipe runs from their records (``recipes/plot.py``, the results page).

One panel per metric and traffic mode, against frames; runs are grouped by their label (a
config key, default the loss variant) into a mean +- std band over seeds. The random policy and
the scripted IDM keeper (``record.json``'s ``baselines``) are dashed reference lines.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from frm_recipes.runs import RECORD, load_record  # noqa: E402

PANELS = [
    ("normal/crash_rate", "crash rate, normal"),
    ("adversarial/crash_rate", "crash rate, adversarial"),
    ("normal/route_completion", "route completion, normal"),
    ("adversarial/route_completion", "route completion, adversarial"),
]
REFERENCES = {"random": ("random policy", "tab:gray"), "idm": ("IDM keeper", "tab:green")}


def load_records(run_dirs: list[str]) -> list[dict]:
    """``record.json`` of each folder; ``ValueError`` naming a folder without one."""
    records = []
    for run in run_dirs:
        record = load_record(Path(run))
        if not record["history"]:
            raise ValueError(f"{Path(run) / RECORD} has no evaluations yet")
        records.append(record)
    return records


def label_of(record: dict, key: str) -> str:
    """The value of a dotted config key (``loss.variant``) as the run's group label."""
    value = record["config"]
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            raise ValueError(f"--label-key {key!r} is not a config key")
        value = value[part]
    return str(value)


def curves(records: list[dict], metric: str, prefix: str) -> tuple[np.ndarray, np.ndarray]:
    """``(frames [T], values [runs, T])`` on the evaluations every run has (the shortest run)."""
    length = min(len(r["history"]) for r in records)
    if any(prefix + metric not in r["history"][0] for r in records):
        raise ValueError(f"a record has no {prefix + metric!r} (SAC runs have no target actor)")
    frames = np.array([row["frames"] for row in records[0]["history"][:length]], dtype=float)
    values = np.array([[row[prefix + metric] for row in r["history"][:length]] for r in records])
    return frames, values


def plot(
    records: list[dict], out: Path, label_key: str = "loss.variant", policy: str = "online"
) -> Path:
    """Write the 2x2 figure to ``out`` (PNG); returns ``out``."""
    prefix = "eval/" if policy == "online" else "eval_target/"
    groups: dict[str, list[dict]] = defaultdict(list)
    for record in records:
        groups[label_of(record, label_key)].append(record)
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    for ax, (metric, title) in zip(axes.flat, PANELS, strict=True):
        for label, group in groups.items():
            frames, values = curves(group, metric, prefix)
            mean, std = values.mean(0), values.std(0)
            (line,) = ax.plot(frames, mean, label=f"{label} ({len(group)} runs)")
            ax.fill_between(frames, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        for name, (text, color) in REFERENCES.items():
            found = [r["baselines"][name][metric] for r in records if name in r["baselines"]]
            if found:
                ax.axhline(float(np.mean(found)), ls="--", color=color, lw=1, label=text)
        ax.set_title(title)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("frames")
    axes[0, 0].legend(fontsize=8, loc="best")
    fig.suptitle(f"test scenes, {policy} actor, deterministic; band: mean +- std over runs")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120, metadata={"Software": None})
    plt.close(fig)
    return out
