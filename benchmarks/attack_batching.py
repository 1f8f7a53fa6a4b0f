"""Wall time of CAT's protocol under attack: every eps in one batched rollout against one per eps.

A saved run's policy (``recipes/study/measure_attacks.py``'s measurement, one attack) drives the
first ``--scenes`` test scenes at every eps of ``--eps`` with the evaluation PGD, either as one
rollout per eps (``scenes`` envs each, how the measurement ran before) or as one rollout of
``scenes x len(eps)`` envs with per-row radii (how it runs now). The two are interleaved round by
round; prints JSON with the median seconds of each and their ratio, the machine and threads, and
the failure rates of both (equal in distribution, not draw for draw: the random starts differ).

    python benchmarks/attack_batching.py [--run results/study/cat_seed0] [--scenes 20]
        [--eps 0.01 0.02 0.05 0.1] [--attack action] [--rounds 3] [--threads 2]
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import platform
import statistics
import time
from pathlib import Path

import torch

from frm_recipes.factories import make_scene_env
from frm_recipes.runs import load_run
from torchrl_frm.envs import TEST_IDS
from torchrl_frm.envs.evaluation import cat_evaluation
from torchrl_frm.metrics import AttackedPolicy, PolicyProbe
from torchrl_frm.pgd import PGDConfig

ROOT = Path(__file__).resolve().parents[1]


def per_eps(cfg: dict, probe: PolicyProbe, attack: str, eps: list[float], ids: list[int]):
    """One rollout per eps; returns the mean failure rate (both modes) per eps."""
    env = make_scene_env(cfg, num_envs=len(ids))
    rates = []
    for value in eps:
        policy = AttackedPolicy(probe, PGDConfig.evaluation(value), attack)
        summary = cat_evaluation(env, policy, ids).summary()
        rates.append((summary["normal/failure_rate"] + summary["adversarial/failure_rate"]) / 2)
    return rates


@functools.cache
def load_measure_attacks():
    """``recipes/study/measure_attacks.py`` as a module, loaded once (no round times it)."""
    path = ROOT / "recipes" / "study" / "measure_attacks.py"
    spec = importlib.util.spec_from_file_location("measure_attacks", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def batched(run: Path, probe: PolicyProbe, attack: str, eps: list[float], ids: list[int]):
    """Every eps in one rollout (the measurement's `attack_rollout`); mean failure rate per eps."""
    config = PGDConfig.evaluation(max(eps))
    summaries = load_measure_attacks().attack_rollout(run, probe, None, attack, eps, ids, config)
    return [
        (s["normal/failure_rate"] + s["adversarial/failure_rate"]) / 2 for s in summaries.values()
    ]


def main() -> None:
    """Time both ways, interleaved, and print the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, default=ROOT / "results" / "study" / "cat_seed0")
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--eps", nargs="+", type=float, default=[0.01, 0.02, 0.05, 0.1])
    parser.add_argument("--attack", default="action", choices=["action", "critic", "random"])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if not 1 <= args.scenes <= 100 or args.rounds < 1 or any(e <= 0 for e in args.eps):
        parser.error("--scenes must be in [1, 100], --rounds >= 1 and every --eps > 0")
    torch.set_num_threads(args.threads)
    cfg, _, loss, _ = load_run(args.run)
    probe, ids = PolicyProbe(loss), list(TEST_IDS)[: args.scenes]
    load_measure_attacks()
    times = {"per_eps": [], "batched": []}
    rates = {}
    for _ in range(args.rounds):
        for name, way in (("per_eps", per_eps), ("batched", batched)):
            torch.manual_seed(0)
            start = time.perf_counter()
            source = cfg if way is per_eps else args.run
            rates[name] = way(source, probe, args.attack, args.eps, ids)
            times[name].append(time.perf_counter() - start)
    median = {name: statistics.median(values) for name, values in times.items()}
    print(
        json.dumps(
            {
                "machine": f"{platform.machine()} {platform.processor()}".strip(),
                "threads": args.threads,
                "run": str(args.run),
                "attack": args.attack,
                "eps": args.eps,
                "scenes": args.scenes,
                "rounds": args.rounds,
                "median_seconds": median,
                "speedup_batched": median["per_eps"] / median["batched"],
                "failure_rate_last_round": rates,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
