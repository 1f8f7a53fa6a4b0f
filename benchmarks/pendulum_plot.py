"""Draw ``benchmarks/pendulum_td3.py``'s summary: return and critic probes against frames.

    python benchmarks/pendulum_plot.py [--summary results/pendulum/summary.json]
        [--out docs/figures/pendulum_td3.png]

Writes the PNG (mean +- std over seeds per config: evaluation return, Q bias, |dQ/ds|_1 and the
action gap) and prints a Markdown table of the final returns and the late critic probes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

PANELS = (
    ("return", "evaluation return"),
    ("q_bias", "Q bias: Q(s,a) - return-to-go"),
    ("grad_l1", "|dQ/ds|_1 at (s, pi(s))"),
    ("action_gap", "action gap: Q(s,pi(s)) - Q(s,random)"),
)


def plot(summary: dict, out: Path) -> None:
    """Four panels, one line (mean) and band (std) per config."""
    fig, axes = plt.subplots(1, len(PANELS), figsize=(4.2 * len(PANELS), 3.6))
    for config, entry in summary["configs"].items():
        frames = [f / 1000 for f in entry["frames"]]
        for axis, (key, title) in zip(axes, PANELS, strict=True):
            mean, std = entry[key]["mean"], entry[key]["std"]
            (line,) = axis.plot(frames, mean, label=config)
            low = [m - s for m, s in zip(mean, std, strict=True)]
            high = [m + s for m, s in zip(mean, std, strict=True)]
            axis.fill_between(frames, low, high, color=line.get_color(), alpha=0.15)
            axis.set_title(title, fontsize=10)
            axis.set_xlabel("frames [k]")
    axes[2].set_yscale("log")
    axes[0].legend(fontsize=8, title="frm side @ eps", title_fontsize=8)
    seeds = len(next(iter(summary["configs"].values()))["seeds"])
    settings = (
        f", {summary['activation']} layers, noise unit {summary['noise_unit']:g}"
        if "activation" in summary
        else ""
    )
    fig.suptitle(
        f"TD3 / FRMTD3Loss on Pendulum-v1, mean +- std over {seeds} seeds{settings}", fontsize=11
    )
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def table(summary: dict) -> str:
    """Markdown: final return, frames to -200 per seed, critic probes at the last evaluation.

    The final return is the mean of the last 3 evaluations.
    """
    rows = [
        "| config | final return | per seed | frames to >= -200 | Q bias | abs(dQ/ds)_1 "
        "| action gap | wall s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for config, entry in summary["configs"].items():
        final = entry["final_return"]
        seeds = ", ".join(f"{v:.0f}" for v in final["per_seed"])
        solved = ", ".join(
            "never" if f is None else f"{f / 1000:g}k" for f in entry["frames_to_solve"]["per_seed"]
        )
        probes = [
            f"{entry[key]['mean'][-1]:.1f} +- {entry[key]['std'][-1]:.1f}"
            for key in ("q_bias", "grad_l1", "action_gap")
        ]
        rows.append(
            f"| {config} | {final['mean']:.0f} +- {final['std']:.0f} | {seeds} | {solved} | "
            + " | ".join(probes)
            + f" | {entry['wall_s_median']:.0f} |"
        )
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--summary", type=Path, default=Path("results/pendulum/summary.json"))
    parser.add_argument("--out", type=Path, default=Path("docs/figures/pendulum_td3.png"))
    args = parser.parse_args()
    summary = json.loads(args.summary.read_text())
    plot(summary, args.out)
    print(table(summary))
    print(f"\nfigure: {args.out}")


if __name__ == "__main__":
    main()
