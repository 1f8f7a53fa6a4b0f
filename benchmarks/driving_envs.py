"""Driving envs: frames/s per backend, the adversary's cost, the scripted ego's crash rates.

Prints one JSON object. Frames are decision steps (0.5 s of driving each). All timings of one
run come from the same process on the same machine; medians over repeats.

    python benchmarks/driving_envs.py            # full run (about 5 min on 2 cores)
    python benchmarks/driving_envs.py --quick    # fewer scenarios and frames
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import numpy as np
import torch
from torchrl.collectors import Collector

from torchrl_frm.envs.adversary import MEMORY_SIZE, CATAdversary
from torchrl_frm.envs.evaluation import cat_evaluation
from torchrl_frm.envs.factory import make_driving_env
from torchrl_frm.envs.highway import CATHighwayEnv
from torchrl_frm.envs.scenarios import TEST_IDS
from torchrl_frm.envs.scripted import IDMLaneKeeper


def gym_frames_per_second(scenario_ids, keeper) -> tuple[float, list[float]]:
    """Single-process highway-env frames/s and per-episode simulation seconds (normal mode)."""
    env = CATHighwayEnv()
    frames, seconds, episode_seconds = 0, 0.0, []
    for scenario_id in scenario_ids:
        obs, _ = env.reset(seed=0, options={"scenario_id": scenario_id, "adversarial": False})
        start, done = time.perf_counter(), False
        while not done:
            with torch.no_grad():
                action = keeper(torch.as_tensor(obs)).numpy()
            obs, _, terminated, truncated, _ = env.step(action)
            frames += 1
            done = terminated or truncated
        episode_seconds.append(time.perf_counter() - start)
        seconds += episode_seconds[-1]
    return frames / seconds, episode_seconds


def adversary_seconds(scenario_ids, repeats: int) -> list[float]:
    """Seconds per adversarial generation (one scenario, a full memory of 5 trajectories)."""
    env = CATHighwayEnv()
    adversary = CATAdversary()
    times = []
    for scenario_id in scenario_ids:
        batch = env.bank.batch([scenario_id], dtype=torch.float64)
        poses, valid = env.memory.get(batch.ids)  # the reference seed
        poses = poses[:, :1].expand(-1, MEMORY_SIZE, -1, -1).double()
        valid = valid[:, :1].expand(-1, MEMORY_SIZE, -1)
        for _ in range(repeats):
            start = time.perf_counter()
            adversary.generate(batch, poses, valid)
            times.append(time.perf_counter() - start)
    return times


def collector_frames_per_second(env, keeper, frames: int) -> float:
    """Frames/s of a torchrl Collector over ``env`` (after one warm-up batch)."""
    width = max(1, env.batch_size.numel())
    per_batch = 20 * width
    collector = Collector(
        env,
        keeper.as_policy(),
        frames_per_batch=per_batch,
        total_frames=frames + per_batch,
        auto_register_policy_transforms=False,
    )
    iterator = iter(collector)
    next(iterator)
    start, seen = time.perf_counter(), 0
    for batch in iterator:
        seen += batch.numel()
    elapsed = time.perf_counter() - start
    collector.shutdown()
    return seen / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    keeper = IDMLaneKeeper()
    n_scen = 10 if args.quick else 30
    frames = 200 if args.quick else 1000
    test_ids = list(TEST_IDS)[:n_scen] if args.quick else list(TEST_IDS)

    gym_fps, episode_seconds = gym_frames_per_second(test_ids[:n_scen], keeper)
    generation = adversary_seconds(test_ids[:n_scen], repeats=5)
    single = make_driving_env()
    torchrl_fps = collector_frames_per_second(single, keeper, frames)
    parallel = make_driving_env(num_envs=2)
    parallel_fps = collector_frames_per_second(parallel, keeper, frames)
    parallel.close(raise_if_closed=False)
    start = time.perf_counter()
    evaluation = cat_evaluation(
        make_driving_env(terminate_on_crash=True), keeper.as_policy(), test_ids
    )
    eval_seconds = time.perf_counter() - start

    median_episode = statistics.median(episode_seconds)
    median_generation = statistics.median(generation)
    report = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}",
        "torch": torch.__version__,
        "highway": {
            "gym_single_process_frames_per_s": round(gym_fps, 1),
            "torchrl_collector_single_frames_per_s": round(torchrl_fps, 1),
            "torchrl_collector_parallel2_frames_per_s": round(parallel_fps, 1),
            "parallel2_over_single": round(parallel_fps / torchrl_fps, 2),
        },
        "adversary": {
            "generation_ms_median": round(1e3 * median_generation, 2),
            "generation_ms_p90": round(1e3 * float(np.quantile(generation, 0.9)), 2),
            "episode_simulation_ms_median": round(1e3 * median_episode, 1),
            "generation_over_episode": round(median_generation / median_episode, 4),
            "target_generation_over_episode": 0.10,
        },
        "scripted_ego_cat_protocol": {
            "scenarios": len(test_ids),
            **{key: round(value, 3) for key, value in evaluation.summary().items()},
            "seconds": round(eval_seconds, 1),
        },
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
