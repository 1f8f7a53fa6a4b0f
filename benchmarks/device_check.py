"""One command that checks and measures the GPU path on the machine it runs on: JSON on stdout.

    python benchmarks/device_check.py                     # the first GPU, full sizes (< 10 min)
    python benchmarks/device_check.py --device cpu --quick  # small sizes; the test suite runs it

Checks, each reported with ``ok`` (and ``error`` when it raised; one failure does not stop the
others):

- ``recipe_tests``: the recipe's slow end-to-end tests (every variant's tiny run, kill and
  resume), with ``env.device=auto`` (their default), so on a GPU machine they train on it.
  ``--quick`` skips them (the suite runs them anyway).
- ``update``: ``benchmarks/frm_update.py`` on the device: milliseconds per update of TD3Loss and
  every FRM side, fused (and compiled, without ``--quick``, and on a GPU compiled with CUDA graphs,
  ``reduce-overhead``), with the ratios to TD3Loss (``--quick``: one round, no warm-up).
- ``env``: frames/s of the batched simulator at N = 80, 1024 and 4096 (``--quick``: 16, 64)
  with the IDM keeper, and its host syncs per step (``benchmarks/device_syncs.py``).
- ``cat_protocol``: CAT's protocol for the IDM keeper on the CPU and on the device: the crash
  rates and route completions must agree within ``--tolerance`` (float rounding can flip a
  near-miss, so not bit for bit).
- ``repeatability``: two tiny recipe runs of one seed on the device end with the same metrics
  and the same policy parameters (6400 frames; ``--quick``: 320, 160 of them with updates).
- ``training_loop``: frames/s and updates/s of a short recipe run on the device.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import logging
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import torch

from frm_recipes.runs import load_record, safe_load
from torchrl_frm.envs import TEST_IDS, make_driving_env
from torchrl_frm.envs.batched import BatchedDrivingEnv
from torchrl_frm.envs.evaluation import cat_evaluation
from torchrl_frm.envs.scripted import IDMLaneKeeper

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "env.num_envs=8",
    "collector.total_frames=640",
    "collector.init_random_frames=160",
    "collector.frames_per_batch=80",
    "optim.updates_per_batch=2",
    "eval.interval_frames=320",
    "eval.num_scenarios=4",
    "eval.robustness_batch=16",
    "output.checkpoint_interval_frames=160",
    "logger.backend=none",
    "compile.compile=false",  # compiling takes longer than a tiny run; the update tests compile
]  # as tests/recipes/test_cat_frm.py


def _module(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def recipe_tests(device: torch.device, quick: bool) -> dict:
    """The slow recipe tests, on whatever device ``env.device=auto`` picks."""
    if quick:
        return {"ok": True, "skipped": "--quick (the test suite runs them)"}
    selection = "tiny_run_of_each_variant or kill_and_resume"
    start = time.perf_counter()
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-m",
            "slow",
            "-k",
            selection,
            "tests/recipes/test_cat_frm.py",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    )
    lines = done.stdout.strip().splitlines()
    return {
        "ok": done.returncode == 0,
        "summary": lines[-1] if lines else done.stderr[-500:],
        "seconds": round(time.perf_counter() - start, 1),
        "auto_device": "cuda" if torch.cuda.is_available() else "cpu",
    }


def update_cost(device: torch.device, quick: bool) -> dict:
    """``frm_update.py`` on ``device``: ms per update and the FRM ratios.

    Without ``--quick`` also every variant compiled (the PGD and the backward in one graph) and,
    on a GPU, compiled with CUDA graphs (``reduce-overhead``): ``cuda_graphs`` holds that run.
    """
    report = _frm_update(device, quick, ["fused"] if quick else ["fused", "compiled"])
    if not quick and device.type == "cuda":
        report["cuda_graphs"] = _frm_update(device, quick, ["compiled"], "reduce-overhead")
    return {"ok": True, **report}


def _frm_update(
    device: torch.device, quick: bool, modes: list[str], compile_mode: str | None = None
) -> dict:
    command = [
        sys.executable,
        str(ROOT / "benchmarks" / "frm_update.py"),
        "--device",
        str(device),
        "--rounds",
        "1" if quick else "20",
        "--warmup",
        "0" if quick else "5",
        "--modes",
        *modes,
    ]
    if compile_mode is not None:
        command += ["--compile-mode", compile_mode]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, check=True)
    return json.loads(done.stdout[done.stdout.index("{") :])


def env_speed(device: torch.device, quick: bool) -> dict:
    """Frames/s of the batched simulator per N, and host syncs per step."""
    keeper = IDMLaneKeeper().as_policy()
    sizes = [16, 64] if quick else [80, 1024, 4096]
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    rows = {}
    for n in sizes:
        env = BatchedDrivingEnv(n, adversarial_probability=0.5, device=device)
        steps = 5 if quick else 40
        with torch.no_grad():
            env.rollout(2, keeper, break_when_any_done=False)
            rates = []
            for _ in range(2 if quick else 3):
                sync()
                start = time.perf_counter()
                env.rollout(steps, keeper, break_when_any_done=False)
                sync()
                rates.append(n * steps / (time.perf_counter() - start))
        rows[f"N={n}"] = {"frames_per_s": round(statistics.median(rates), 1)}
    syncs = _module(ROOT / "benchmarks" / "device_syncs.py", "device_syncs")
    for n in sizes[:1]:
        rows[f"N={n}"]["syncs_per_step"] = syncs.env_counts(n, 5, device)["step"]["syncs"]
    return {"ok": True, **rows}


def cat_protocol(device: torch.device, quick: bool, tolerance: float) -> dict:
    """CAT's protocol for the IDM keeper on the CPU and on ``device``; they must agree."""
    scenes = list(TEST_IDS)[: 8 if quick else 100]
    out = {}
    for where in ("cpu", str(device)):
        env = make_driving_env(
            "batched",
            len(scenes),
            scenario_ids=scenes,
            scenario_order="cycle",
            terminate_on_crash=True,
            device=where,
        )
        start = time.perf_counter()
        summary = cat_evaluation(env, IDMLaneKeeper().as_policy(), scenes).summary()
        out[where] = {k: round(v, 4) for k, v in summary.items()}
        out[where]["seconds"] = round(time.perf_counter() - start, 1)
    keys = [k for k in out["cpu"] if k.endswith(("crash_rate", "route_completion"))]
    gap = max(abs(out["cpu"][k] - out[str(device)][k]) for k in keys)
    return {"ok": gap <= tolerance, "largest_gap": gap, "tolerance": tolerance, **out}


def repeatability_and_loop(device: torch.device, quick: bool) -> tuple[dict, dict]:
    """Two tiny recipe runs of one seed: same metrics and policy; their frames/s and updates/s."""
    recipe = _module(ROOT / "recipes" / "cat_frm.py", "cat_frm")
    budget = (
        ["collector.total_frames=320", "eval.interval_frames=320"]
        if quick
        else ["collector.total_frames=6400", "eval.interval_frames=3200"]
    )
    records, policies = [], []
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(sys.stderr):
        for k in range(2):
            run = recipe.main(
                [*TINY, *budget, f"env.device={device}", f"output.dir={tmp}/{k}", "seed=3"]
            )
            records.append(load_record(run))
            policies.append(safe_load(run / "policy.pt"))
    final = [{k: v for k, v in r["final"].items() if not k.startswith("time")} for r in records]
    same_policy = all(torch.equal(policies[0][k], policies[1][k]) for k in policies[0])
    repeat = {
        "ok": final[0] == final[1] and same_policy,
        "same_policy": same_policy,
        "final": final[0],
    }
    record = records[0]
    frames = record["config"]["collector"]["total_frames"]
    updates = record["history"][-1]["train/updates"]
    loop = {
        "ok": True,
        "frames": frames,
        "wall_s": round(record["wall_s"], 1),
        "frames_per_s": round(frames / record["wall_s"], 1),
        "updates_per_s": round(updates / record["wall_s"], 1),
    }
    return repeat, loop


def guarded(fn, *args) -> dict | tuple:
    """Run a check; a failure becomes ``{"ok": False, "error": ...}``."""
    try:
        return fn(*args)
    except Exception as error:  # a check that raises is reported, not fatal
        return {
            "ok": False,
            "error": f"{type(error).__name__}: {error}",
            "where": traceback.format_exc(limit=3),
        }


def main(argv: list[str] | None = None) -> dict:
    """Run every check and print the JSON report (also returned)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--quick", action="store_true", help="small sizes, no recipe tests")
    parser.add_argument("--tolerance", type=float, default=0.02)
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    args = parser.parse_args(argv)
    try:
        device = torch.device(args.device)
    except RuntimeError as error:
        parser.error(str(error))
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: no GPU is available")
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its INFO lines go to stdout
    start = time.perf_counter()
    report = {
        "machine": f"{platform.machine()}, {platform.python_version()}, torch {torch.__version__}",
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "quick": args.quick,
        "recipe_tests": guarded(recipe_tests, device, args.quick),
        "update": guarded(update_cost, device, args.quick),
        "env": guarded(env_speed, device, args.quick),
        "cat_protocol": guarded(cat_protocol, device, args.quick, args.tolerance),
    }
    both = guarded(repeatability_and_loop, device, args.quick)
    report["repeatability"], report["training_loop"] = (
        both
        if isinstance(both, tuple)
        else (
            both,
            both,
        )
    )
    report["ok"] = all(
        value["ok"] for value in report.values() if isinstance(value, dict) and "ok" in value
    )
    report["seconds"] = round(time.perf_counter() - start, 1)
    _module(ROOT / "benchmarks" / "device_syncs.py", "device_syncs").print_report(report, args.out)
    return report


if __name__ == "__main__":
    sys.exit(0 if main()["ok"] else 1)
