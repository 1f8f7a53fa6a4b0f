"""Two recipe runs at once with one thread each, or one run with two threads: which is faster.

Runs ``recipes/cat_frm.py`` as subprocesses on the same short config: first one run with
``threads=2`` alone, then two runs (seeds 0 and 1) with ``threads=1`` side by side, and compares
the updates per second of the machine (both runs' updates over the wall time of the pair).

    python benchmarks/parallel_runs.py [--frames 30000] [--profile driver] [overrides ...]

Prints one JSON object: per arrangement the wall seconds, updates and updates/s, and
``pair_over_single`` (updates/s of the pair over that of the single run).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "cat_frm.py"


def launch(out: Path, seed: int, threads: int, overrides: list[str]) -> subprocess.Popen:
    """Start one recipe run in the background."""
    command = [
        sys.executable,
        str(RECIPE),
        f"threads={threads}",
        f"seed={seed}",
        f"output.dir={out}",
        f"output.name=seed{seed}_threads{threads}",
        "logger.backend=none",
        *overrides,
    ]
    return subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def arrangement(out: Path, seeds: list[int], threads: int, overrides: list[str]) -> dict:
    """Run ``seeds`` at once with ``threads`` each; wall time and updates of all of them."""
    start = time.perf_counter()
    runs = [launch(out, seed, threads, overrides) for seed in seeds]
    for run in runs:
        _, err = run.communicate()
        if run.returncode != 0:
            raise RuntimeError(f"a run failed: {err.strip().splitlines()[-1:]}")
    wall = time.perf_counter() - start
    updates = sum(
        json.loads((out / f"seed{s}_threads{threads}" / "record.json").read_text())["final"][
            "updates"
        ]
        for s in seeds
    )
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
    parser.add_argument("overrides", nargs="*", help="more recipe overrides")
    args = parser.parse_args()
    overrides = [
        f"profile={args.profile}",
        f"collector.total_frames={args.frames}",
        f"eval.interval_frames={args.frames}",
        *args.overrides,
    ]
    with tempfile.TemporaryDirectory() as tmp:
        single = arrangement(Path(tmp), [0], 2, overrides)
        pair = arrangement(Path(tmp), [0, 1], 1, overrides)
    report = {
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "overrides": overrides,
        "single_two_threads": single,
        "pair_one_thread_each": pair,
        "pair_over_single": round(pair["updates_per_s"] / single["updates_per_s"], 3),
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
