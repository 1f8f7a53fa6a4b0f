"""Driving envs: frames/s per backend, a batched frame's parts, the adversary's cost, crash rates.

Prints one JSON object. Frames are decision steps (0.5 s of driving each). All timings of one
run come from the same process on the same machine; medians over repeats.

    python benchmarks/driving_envs.py            # full run (about 6 min on 2 cores)
    python benchmarks/driving_envs.py --quick    # fewer scenarios and frames
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import time
from dataclasses import fields, replace

import numpy as np
import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_frm.envs import traffic
from torchrl_frm.envs.adversary import MEMORY_SIZE, SIM_DT, CATAdversary
from torchrl_frm.envs.batched import BatchedDrivingEnv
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


def collector_frames_per_second(env, keeper, frames: int, buffer=None) -> float:
    """Frames/s of a torchrl Collector over ``env`` after one warm-up batch.

    With ``buffer``, every batch also extends that replay buffer.
    """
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
        if buffer is not None:
            buffer.extend(batch.reshape(-1))
    elapsed = time.perf_counter() - start
    collector.shutdown()
    return seen / elapsed


def batched_frames_per_second(num_envs: int, keeper, steps: int, repeats: int) -> tuple[float, int]:
    """Median frames/s of ``BatchedDrivingEnv(num_envs)`` stepping with auto-resets.

    Also returns the bytes of its per-env state (traffic, episode bookkeeping, adversary plan).
    """
    env = BatchedDrivingEnv(num_envs, adversarial_probability=0.5)
    policy = keeper.as_policy()
    with torch.no_grad():
        env.rollout(2, policy, break_when_any_done=False)  # warm-up
        rates = []
        for _ in range(repeats):
            start = time.perf_counter()
            env.rollout(steps, policy, break_when_any_done=False)
            rates.append(num_envs * steps / (time.perf_counter() - start))
    state_bytes = sum(
        getattr(obj, f.name).nbytes for obj in (env.traffic, env.episode) for f in fields(obj)
    )
    return statistics.median(rates), state_bytes // num_envs


VIEW_OPS = {
    "aten::" + name
    for name in (
        "select slice unsqueeze squeeze expand expand_as view view_as as_strided unbind alias t "
        "transpose permute reshape _reshape_alias flatten detach lift_fresh empty empty_like "
        "empty_strided result_type item _local_scalar_dense resolve_conj resolve_neg contiguous "
        "broadcast_tensors"
    ).split()
}


def frame_breakdown(num_envs: int, keeper, repeats: int) -> dict:
    """Median milliseconds of each part of one simulation frame, and its tensor-op count.

    Parts run on copies of the same mid-episode traffic (after 20 decision steps).
    """
    env = BatchedDrivingEnv(num_envs, adversarial_probability=0.5)
    with torch.no_grad():
        env.rollout(20, keeper.as_policy(), break_when_any_done=False)
    scene = env.traffic
    active = scene.is_idm & scene.present & ~scene.crashed
    table = traffic.lane_neighbours(scene)
    accel = traffic.idm_acceleration(scene.state, scene.target_speed, *_leaders(table, scene))
    parts = {
        "frame": lambda t: traffic.simulate_frame(t, SIM_DT),
        "decisions (act)": lambda t: traffic.act(t),
        "lane_neighbours": traffic.lane_neighbours,
        "mobil": lambda t: traffic.change_lane_policy(t, active, table, accel),
        "motion (move)": lambda t: traffic.move(t, SIM_DT),
        "collisions (collide)": lambda t: traffic.collide(t, SIM_DT),
        "collision_precheck": lambda t: traffic.precheck_pairs(t, SIM_DT),
    }
    times = {name: [] for name in parts}
    for _ in range(repeats):
        for name, part in parts.items():
            copy = replace(scene)
            start = time.perf_counter()
            part(copy)
            times[name].append(time.perf_counter() - start)
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for _ in range(10):
            traffic.simulate_frame(replace(scene), SIM_DT)
    top = [
        e
        for e in prof.events()
        if e.name.startswith("aten::")
        and (e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::"))
    ]
    return {
        "num_envs": num_envs,
        "ms_median": {name: round(1e3 * statistics.median(t), 3) for name, t in times.items()},
        "tensor_ops_per_frame": sum(e.name not in VIEW_OPS for e in top) / 10,
        "view_ops_per_frame": sum(e.name in VIEW_OPS for e in top) / 10,
    }


def _leaders(table, scene) -> tuple[torch.Tensor, torch.Tensor]:
    front, has_front = table.ahead(scene.lane)
    return traffic.take(scene.state, front), has_front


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
    single = make_driving_env("highway")
    torchrl_fps = collector_frames_per_second(single, keeper, frames)
    parallel = make_driving_env("highway", num_envs=2)
    parallel_fps = collector_frames_per_second(parallel, keeper, frames)
    parallel.close(raise_if_closed=False)

    batched = {}
    for num_envs in (1, 16, 256, 1024):
        steps = 10 if args.quick else max(10, min(60, 6000 // num_envs))
        fps, per_env_bytes = batched_frames_per_second(num_envs, keeper, steps, repeats=3)
        batched[f"N={num_envs}"] = {
            "frames_per_s": round(fps, 1),
            "over_highway_single_process": round(fps / gym_fps, 1),
            "state_bytes_per_env": per_env_bytes,
        }
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(200_000))
    collector_256 = collector_frames_per_second(
        make_driving_env("batched", num_envs=256), keeper, 256 * (20 if args.quick else 60), buffer
    )

    breakdown = frame_breakdown(256, keeper, repeats=20 if args.quick else 200)

    protocol = {}
    for backend in ("highway", "batched"):
        width = 1 if backend == "highway" else 100
        env = make_driving_env(backend, num_envs=width, terminate_on_crash=True)
        start = time.perf_counter()
        summary = cat_evaluation(env, keeper.as_policy(), test_ids).summary()
        protocol[backend] = {key: round(value, 3) for key, value in summary.items()}
        protocol[backend]["seconds"] = round(time.perf_counter() - start, 1)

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
        "batched": batched,
        "batched_collector_N=256_into_replay_buffer": {
            "frames_per_s": round(collector_256, 1),
            "over_highway_single_process": round(collector_256 / gym_fps, 1),
            "buffer_frames": len(buffer),
        },
        "target_N=256_over_highway_single_process": 300,
        "batched_frame_breakdown": breakdown,
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "adversary": {
            "generation_ms_median": round(1e3 * median_generation, 2),
            "generation_ms_p90": round(1e3 * float(np.quantile(generation, 0.9)), 2),
            "episode_simulation_ms_median": round(1e3 * median_episode, 1),
            "generation_over_episode": round(median_generation / median_episode, 4),
            "target_generation_over_episode": 0.10,
        },
        "scripted_ego_cat_protocol": {"scenarios": len(test_ids), **protocol},
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
