"""Wall time of a policy's sensor-fault measurement: all cells in one rollout, or one per fault.

A saved run's policy drives the first ``--scenes`` test scenes through CAT's protocol under the
seven faults at their four severities (``recipes/study/measure_faults.py``'s grid, 28 cells and
the clean one), either as one rollout per fault (``4 x scenes`` envs each, the clean cells with
the first) or as one rollout of ``29 x scenes`` envs (how the measurement runs). The two are
interleaved round by round; prints JSON with the median seconds of each and their ratio, the
machine and threads, and the mean failure rate of both (equal in distribution, not draw for draw:
the noise draws differ with the batch layout).

    python benchmarks/fault_batching.py [--run results/study/cat_seed0] [--scenes 100]
        [--rounds 3] [--threads 1] [--out results/benchmarks/fault_batching.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch

from frm_recipes.factories import make_scene_env
from frm_recipes.measurement import fault_rollout
from frm_recipes.runs import load_networks, saved_config
from torchrl_frm.audit import SEVERITIES
from torchrl_frm.envs import TEST_IDS

ROOT = Path(__file__).resolve().parents[1]


def mean_failure(summaries: dict) -> float:
    """The failure rate over every cell and both modes."""
    return statistics.fmean(
        (s["normal/failure_rate"] + s["adversarial/failure_rate"]) / 2 for s in summaries.values()
    )


def per_fault(cfg: dict, actor, ids: list[int]) -> dict:
    """One rollout per fault (the clean cell with the first)."""
    out = {}
    for k, (name, severities) in enumerate(SEVERITIES.items()):
        groups = [("clean", 0.0)] * (k == 0) + [(name, s) for s in severities]
        out.update(fault_rollout(cfg, actor, groups, ids))
    return out


def batched(cfg: dict, actor, ids: list[int]) -> dict:
    """Every cell in one rollout."""
    groups = [("clean", 0.0)] + [(n, s) for n, values in SEVERITIES.items() for s in values]
    return fault_rollout(cfg, actor, groups, ids)


def main() -> None:
    """Time both arrangements and print the JSON record."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, default=ROOT / "results" / "study" / "cat_seed0")
    parser.add_argument("--scenes", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = saved_config(args.run)
    actor, _ = load_networks(args.run, cfg, make_scene_env(cfg, num_envs=1), critic=False)
    ids = list(TEST_IDS)[: args.scenes]
    seconds: dict[str, list[float]] = {"per_fault": [], "batched": []}
    failure = {}
    for _ in range(args.rounds):
        for name, arrangement in (("per_fault", per_fault), ("batched", batched)):
            start = time.perf_counter()
            with torch.no_grad():
                summaries = arrangement(cfg, actor, ids)
            seconds[name].append(time.perf_counter() - start)
            failure[name] = mean_failure(summaries)
    median = {name: statistics.median(values) for name, values in seconds.items()}
    record = {
        "machine": platform.machine(),
        "threads": args.threads,
        "run": str(args.run),
        "scenes": args.scenes,
        "cells": 1 + sum(len(v) for v in SEVERITIES.values()),
        "rounds": args.rounds,
        "median_seconds": median,
        "speedup_batched": median["per_fault"] / median["batched"],
        "mean_failure_last_round": failure,
    }
    text = json.dumps(record, indent=2)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
