"""Where a training run's time goes: the recipe's own loop, per part, per variant.

Runs ``recipes/cat_frm.py``'s ``main`` (its ``make_*`` pieces, ``UpdateStep`` and loop, not a
copy) for ``--frames`` frames per variant, with the training env's ``_step`` / ``_reset``
wrapped in TorchRL ``timeit`` timers, and reads the loop's own timers. In the same process it
times ``benchmarks/frm_update.py``'s step of the same variant, so ``loop_over_step`` (loop
seconds per update over step seconds) compares figures measured side by side. ``--env-sweep``
measures the batched env's frames/s against the number of envs with the recipe's exploration
policy, resets and adversary.

    python benchmarks/training_loop.py [--frames 5000] [--warmup 1000] [--variants td3_cat ...]
        [--compile] [--env-sweep 16 32 80 160] [--step-rounds 20]

Prints one JSON object: per variant ``"<algorithm>_<variant>"`` the ``parts_s`` (seconds per
part; ``collect_other`` is the collector's own work and the policy, the rest of ``collect``
after env steps and resets), ``frames_per_s``, ``updates_per_s``, ``loop_s_per_update``,
``step_s`` and ``loop_over_step``; and ``env_sweep``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import logging
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from torchrl._utils import timeit

from frm_recipes import config, factories
from frm_recipes.runs import load_record

ROOT = Path(__file__).resolve().parents[1]

VARIANTS = ("td3_cat", "td3_actor", "td3_critic", "td3_joint", "sac_joint")
PARTS = (
    "env/step",
    "env/reset",
    "collect",
    "buffer/extend",
    "buffer/sample",
    "update/loss",
    "update/target",
    "eval",
    "checkpoint",
    "logging",
)
MEAN_ADVERSARIAL_PROBABILITY = 0.675  # CAT's schedule min(1.8 t / T, 0.9) averaged over a run


def load_script(path: Path):
    """A script (``recipes/cat_frm.py``, ``benchmarks/frm_update.py``) as a module."""
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_recipe():
    """``recipes/cat_frm.py`` as a module."""
    return load_script(ROOT / "recipes" / "cat_frm.py")


def timed_env(make_env):
    """``make_env`` whose envs time their ``_step`` and ``_reset`` under ``env/*``."""

    def make(cfg, device):
        env = make_env(cfg, device)
        step, reset = env._step, env._reset

        def _step(tensordict):
            with timeit("env/step"):
                return step(tensordict)

        def _reset(tensordict=None, **kwargs):
            with timeit("env/reset"):
                return reset(tensordict, **kwargs)

        env._step, env._reset = _step, _reset
        return env

    return make


def run_variant(recipe, name: str, args, out_dir: Path) -> dict:
    """One recipe run of ``name``; its parts, rates and updates."""
    algorithm, variant = name.split("_")
    overrides = [
        f"loss.algorithm={algorithm}",
        f"loss.variant={variant}",
        f"env.num_envs={args.num_envs}",
        f"collector.total_frames={args.frames}",
        f"collector.init_random_frames={args.warmup}",
        f"eval.interval_frames={args.frames}",
        f"output.checkpoint_interval_frames={args.frames // 2}",
        f"output.dir={out_dir}",
        f"compile.compile={str(args.compile).lower()}",
    ]
    start = time.perf_counter()
    with contextlib.redirect_stdout(sys.stderr):  # stdout carries the JSON report alone
        run_dir = recipe.main(overrides)
    wall = time.perf_counter() - start
    parts = timeit.todict(percall=False)
    record = load_record(run_dir)
    updates, loop_s = record["final"]["updates"], record["wall_s"]
    parts_s = {part: round(parts.get(part, 0.0), 3) for part in PARTS}
    parts_s["collect_other"] = round(
        parts_s["collect"] - parts_s["env/step"] - parts_s["env/reset"], 3
    )
    return {
        "frames": args.frames,
        "updates": updates,
        "wall_s": round(wall, 2),
        "loop_s": round(loop_s, 2),
        "parts_s": parts_s,
        "frames_per_s": round(args.frames / loop_s, 1),
        "updates_per_s": round(updates / loop_s, 2),
        "loop_s_per_update": loop_s / updates,
        "update_s_per_update": (parts_s["update/loss"] + parts_s["update/target"]) / updates,
    }


def step_seconds(name: str, rounds: int, compile_step: bool) -> float:
    """Median seconds of ``frm_update.py``'s step of the variant (``name``)."""
    algorithm, variant = name.split("_")
    side = {"cat": None, "actor": "actor", "critic": "critic", "joint": "both"}[variant]
    mode = "compiled" if compile_step else "fused"
    frm_update = load_script(ROOT / "benchmarks" / "frm_update.py")
    step = frm_update.make_step(algorithm, side, torch.device("cpu"), mode)
    batches = [frm_update.make_batch(torch.device("cpu")) for _ in range(4)]
    times = []
    for i in range(5 + rounds):
        batch = batches[i % 4].clone()
        start = time.perf_counter()
        step(batch)
        if i >= 5:
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def env_sweep(sizes: list[int], frames: int) -> dict:
    """Frames/s of the batched env with the recipe's policy and resets, per number of envs."""
    device = torch.device("cpu")
    out = {}
    for num_envs in sizes:
        cfg = config.load_config(
            [
                f"env.num_envs={num_envs}",
                f"collector.total_frames={frames}",
                "collector.init_random_frames=0",
            ]
        )
        env = timed_env(factories.make_env)(cfg, device)
        env.set_adversarial_probability(MEAN_ADVERSARIAL_PROBABILITY)
        actor, _ = factories.make_networks(cfg, env, device)
        policy = factories.make_exploration_policy(cfg, actor, env, device)
        collector = factories.make_collector(cfg, env, policy, 0, device)
        timeit.erase()
        start, collected = time.perf_counter(), 0
        with timeit("collect"):
            for batch in collector:
                collected += batch.numel()
        wall = time.perf_counter() - start
        collector.shutdown()
        parts = timeit.todict(percall=False)
        out[str(num_envs)] = {
            "frames_per_s": round(collected / wall, 1),
            "env_step_s": round(parts["env/step"], 3),
            "env_reset_s": round(parts.get("env/reset", 0.0), 3),
            "reset_share": round(parts.get("env/reset", 0.0) / wall, 3),
            "other_s": round(wall - parts["env/step"] - parts.get("env/reset", 0.0), 3),
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--frames", type=int, default=5000)
    parser.add_argument("--warmup", type=int, default=1000)
    parser.add_argument("--num-envs", type=int, default=None, help="default: the recipe's")
    parser.add_argument("--compile", action="store_true", help="compile.compile=true")
    parser.add_argument("--step-rounds", type=int, default=20)
    parser.add_argument("--env-sweep", nargs="*", type=int, default=[])
    parser.add_argument("--env-sweep-frames", type=int, default=3200)
    args = parser.parse_args()
    if args.num_envs is None:
        args.num_envs = config.load_config([])["env"]["num_envs"]
    os.environ.setdefault("WANDB_MODE", "offline")
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    recipe = load_recipe()
    recipe.make_env = timed_env(recipe.make_env)
    report = {
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "torch_threads": torch.get_num_threads(),
        "compile": args.compile,
        "num_envs": args.num_envs,
        "variants": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.variants:
            result = run_variant(recipe, name, args, Path(tmp))
            step = step_seconds(name, args.step_rounds, args.compile)
            result["step_s"] = step
            result["loop_over_step"] = round(result["loop_s_per_update"] / step, 3)
            result["update_over_step"] = round(result["update_s_per_update"] / step, 3)
            report["variants"][name] = result
            print(f"{name}: {json.dumps(result)}", file=sys.stderr)
    if args.env_sweep:
        report["env_sweep"] = env_sweep(args.env_sweep, args.env_sweep_frames)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
