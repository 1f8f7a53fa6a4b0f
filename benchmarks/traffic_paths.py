"""The batched simulator's two paths on this machine: compacted (CPU default) and dense (GPU).

Median milliseconds of each part of one simulation frame (``simulate_frame``, ``act``, ``move``,
``collide``) on copies of the same mid-episode traffic (after 20 decision steps of the IDM keeper,
half the envs adversarial), the paths interleaved repeat by repeat so that machine noise hits both
alike; ratios are dense over compacted. ``--baseline`` adds a third column, the compacted path of
another checkout's ``torchrl_frm/envs/traffic.py`` (before/after a change). One torch thread.
Prints JSON.

    python benchmarks/traffic_paths.py [--sizes 16 256] [--repeats 60]
        [--baseline ../other/torchrl_frm/envs/traffic.py]
        [--out results/benchmarks/traffic_paths.json]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import statistics
import time
from dataclasses import fields, replace
from pathlib import Path

import torch

from torchrl_frm.envs import traffic
from torchrl_frm.envs.adversary import SIM_DT
from torchrl_frm.envs.batched import BatchedDrivingEnv
from torchrl_frm.envs.scripted import IDMLaneKeeper


def load_traffic(path: Path):
    """Another checkout's ``traffic`` module, imported under its own name."""
    spec = importlib.util.spec_from_file_location("baseline_traffic", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def parts(module, dense: bool | None) -> dict:
    """The frame's parts of ``module``; ``dense=None``: a module without the dense path."""
    flag = {} if dense is None else {"dense": dense}
    return {
        "frame": lambda t: module.simulate_frame(t, SIM_DT, **flag),
        "act": lambda t: module.act(t, **flag),
        "move": lambda t: module.move(t, SIM_DT),
        "collide": lambda t: module.collide(t, SIM_DT, **flag),
    }


def measure(num_envs: int, repeats: int, baseline=None) -> dict:
    """Median ms per part and path at ``num_envs``, and the dense / compacted ratios."""
    env = BatchedDrivingEnv(num_envs, adversarial_probability=0.5)
    with torch.no_grad():
        env.rollout(20, IDMLaneKeeper().as_policy(), break_when_any_done=False)
    scene = env.traffic
    paths = {"compacted": (parts(traffic, False), scene), "dense": (parts(traffic, True), scene)}
    if baseline is not None:
        copy = baseline.Traffic(**{f.name: getattr(scene, f.name) for f in fields(scene)})
        paths["baseline"] = (parts(baseline, None), copy)
    times = {path: {part: [] for part in parts(traffic, False)} for path in paths}
    for _ in range(repeats):
        for part in times["compacted"]:
            for path, (functions, state) in paths.items():
                copy = replace(state)
                start = time.perf_counter()
                functions[part](copy)
                times[path][part].append(time.perf_counter() - start)
    ms = {
        path: {part: round(statistics.median(t) * 1e3, 3) for part, t in by_part.items()}
        for path, by_part in times.items()
    }
    out = {"num_envs": num_envs, "ms_median": ms}
    out["dense_over_compacted"] = {
        part: round(ms["dense"][part] / ms["compacted"][part], 2) for part in ms["dense"]
    }
    if baseline is not None:
        out["compacted_over_baseline"] = {
            part: round(ms["compacted"][part] / ms["baseline"][part], 2) for part in ms["dense"]
        }
    return out


def main(argv: list[str] | None = None) -> dict:
    """Measure and print the JSON (also returned)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[16, 256])
    parser.add_argument("--repeats", type=int, default=60)
    parser.add_argument("--baseline", type=Path, help="another checkout's traffic.py")
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    args = parser.parse_args(argv)
    if min(args.sizes) < 1 or args.repeats < 1:
        parser.error("--sizes and --repeats must be >= 1")
    if args.baseline is not None and not args.baseline.is_file():
        parser.error(f"--baseline {args.baseline} is not a file")
    torch.set_num_threads(1)
    baseline = None if args.baseline is None else load_traffic(args.baseline)
    report = {
        "machine": f"{platform.machine()}, {torch.get_num_threads()} torch thread",
        "torch": torch.__version__,
        "sizes": [measure(n, args.repeats, baseline) for n in args.sizes],
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return report


if __name__ == "__main__":
    main()
