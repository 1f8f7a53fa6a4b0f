"""Grids on the engine (`frm_recipes.grid`): its overhead per cell, and 2 x 1 against 1 x 2 threads.

Whether two 1-thread runs at once beat one 2-thread run, and what Hydra's launchers cost.

    python benchmarks/parallel_runs.py [--frames 30000] [--cells 8] [--rounds 3] [overrides ...]
    python benchmarks/parallel_runs.py --skip-training      # the overhead only (a minute)

*Overhead*: ``--cells`` cells that start Python, import torch and exit, 2 at a time, through a
plain subprocess pool (the loop the study runner had before the engine: ``Popen`` and a poll
every 2 s; and the same loop polling every 0.05 s) and through the engine's ``joblib`` and
``submitit_local`` launchers; the median wall seconds of ``--rounds`` rounds each, and the
engine's extra seconds per cell over the pools.

*Training*: ``recipes/cat_frm.py`` on the same short config through the engine, first one run
with ``threads=2`` alone, then two runs (seeds 0 and 1) with one thread each side by side; the
updates per second of the machine (both runs' updates over the wall time of the pair).

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from frm_recipes import grid
from frm_recipes.runs import load_record

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "cat_frm.py"
IMPORT_TORCH = "import torch\n"
JOBS = 2


def pool(commands: list[list[str]], jobs: int, poll_s: float) -> None:
    """The pre-engine runner: ``jobs`` subprocesses at a time, checked every ``poll_s``."""
    pending, running = list(commands), []
    while pending or running:
        while pending and len(running) < jobs:
            running.append(subprocess.Popen(pending.pop(0)))
        time.sleep(poll_s)
        running = [process for process in running if process.poll() is None]


def overhead(cells: int, rounds: int) -> dict:
    """Median wall seconds of ``cells`` torch-importing cells per runner; the engine's extra."""
    with tempfile.TemporaryDirectory() as tmp:
        script = Path(tmp) / "cell.py"
        script.write_text(IMPORT_TORCH)
        commands = [[sys.executable, str(script)]] * cells
        runners = {
            "pool_poll_2s": lambda: pool(commands, JOBS, 2.0),
            "pool_poll_0.05s": lambda: pool(commands, JOBS, 0.05),
        }
        for launcher in ("joblib", "submitit_local"):
            runners[launcher] = lambda launcher=launcher: _launch(
                [grid.Cell(f"c{k}", [str(script)]) for k in range(cells)], Path(tmp), launcher
            )
        walls: dict[str, list[float]] = {name: [] for name in runners}
        for _ in range(rounds):  # interleaved, so that drift of the machine hits every runner
            for name, runner in runners.items():
                start = time.perf_counter()
                runner()
                walls[name].append(time.perf_counter() - start)
    median = {name: round(statistics.median(values), 3) for name, values in walls.items()}
    extra = {
        f"{launcher}_over_{reference}_s_per_cell": round(
            (median[launcher] - median[reference]) / cells, 3
        )
        for launcher in ("joblib", "submitit_local")
        for reference in ("pool_poll_2s", "pool_poll_0.05s")
    }
    return {"cells": cells, "jobs": JOBS, "rounds": rounds, "median_wall_s": median, **extra}


def _launch(cells: list[grid.Cell], folder: Path, launcher: str) -> None:
    states = grid.launch(cells, folder, launcher=launcher, jobs=JOBS, echo=False)
    failed = [name for name, state in states.items() if state["state"] != "done"]
    if failed:
        raise RuntimeError(f"cells failed on {launcher}: {failed}")


def training(out: Path, seeds: list[int], threads: int, overrides: list[str]) -> dict:
    """Recipe runs of ``seeds`` at once through the engine, ``threads`` each: wall and updates."""
    cells = [
        grid.Cell(
            f"seed{seed}_threads{threads}",
            [
                str(RECIPE),
                f"threads={threads}",
                f"seed={seed}",
                f"output.dir={out}",
                f"output.name=seed{seed}_threads{threads}",
                "logger.backend=none",
                *overrides,
            ],
        )
        for seed in seeds
    ]
    start = time.perf_counter()
    states = grid.launch(cells, out, jobs=len(seeds), threads=threads, echo=False)
    wall = time.perf_counter() - start
    failed = {
        name: state.get("error") for name, state in states.items() if state["state"] != "done"
    }
    if failed:
        raise RuntimeError(f"runs failed: {failed}")
    updates = sum(load_record(out / cell.name)["final"]["updates"] for cell in cells)
    return {
        "runs": len(seeds),
        "threads_per_run": threads,
        "wall_s": round(wall, 1),
        "updates": updates,
        "updates_per_s": round(updates / wall, 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30000)
    parser.add_argument("--profile", default="driver")
    parser.add_argument("--cells", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--skip-training", action="store_true")
    parser.add_argument("overrides", nargs="*", help="more recipe overrides")
    args = parser.parse_args()
    report = {
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "overhead": overhead(args.cells, args.rounds),
    }
    if not args.skip_training:
        overrides = [
            f"profile={args.profile}",
            f"collector.total_frames={args.frames}",
            f"eval.interval_frames={args.frames}",
            *args.overrides,
        ]
        with tempfile.TemporaryDirectory() as tmp:
            single = training(Path(tmp), [0], 2, overrides)
            pair = training(Path(tmp), [0, 1], 1, overrides)
        report["training"] = {
            "overrides": overrides,
            "single_two_threads": single,
            "pair_one_thread_each": pair,
            "pair_over_single": round(pair["updates_per_s"] / single["updates_per_s"], 3),
        }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
