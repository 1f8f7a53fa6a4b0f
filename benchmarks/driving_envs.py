"""Driving envs: frames/s per backend, a batched frame's parts, the adversary's cost, crash rates.

Also the MetaDrive backend's frames/s (one process, a worker process), the IDM keeper under CAT's
protocol on every backend (MetaDrive with both traffic modes; seconds include making the env) and
the dynamics limits of the kinematic bicycle against MetaDrive's car (without the metadrive
extra those rows are skipped with a one-line note). Prints one JSON object.
Frames are decision steps (0.5 s of driving each). All timings of one run come from the same
process on the same machine; medians over repeats.

    python benchmarks/driving_envs.py            # full run (about 6 min on 2 cores)
    python benchmarks/driving_envs.py --quick    # fewer scenarios and frames
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import resource
import statistics
import sys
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
from torchrl_frm.envs.metadrive.engine import EXTRA_HINT
from torchrl_frm.envs.scenarios import TEST_IDS
from torchrl_frm.envs.scripted import IDMLaneKeeper
from torchrl_frm.envs.specs import ACCELERATION_RANGE, STEERING_RANGE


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


def metadrive_frames_per_second(num_envs: int, keeper, steps: int, parallel: bool) -> float:
    """Frames/s of ``num_envs`` MetaDrive envs (one engine) stepping with auto-resets."""
    env = make_driving_env("metadrive", num_envs, adversarial_probability=0.5, parallel=parallel)
    policy = keeper.as_policy()
    with torch.no_grad():
        env.rollout(2, policy, break_when_any_done=False)  # warm-up
        start = time.perf_counter()
        env.rollout(steps, policy, break_when_any_done=False)
        rate = num_envs * steps / (time.perf_counter() - start)
    env.close()
    return rate


def _kinematic_drive(
    speed: float, action: tuple[float, float], frames: int, ego=None
) -> list[tuple]:
    """highway-env's kinematic bicycle (`traffic.move`, both other backends) from rest pose.

    ``ego``: the batched backend's other ego model (`torchrl_frm.envs.dynamics`) instead.
    """
    zeros = torch.zeros(1, 1, dtype=torch.float64)
    scene = traffic.Traffic(
        state=torch.tensor([[[100.0, 4.0, 0.0, speed]]], dtype=torch.float64),
        action=torch.tensor([[[action[0] * ACCELERATION_RANGE, action[1] * STEERING_RANGE]]]),
        present=torch.ones(1, 1, dtype=torch.bool),
        is_idm=torch.zeros(1, 1, dtype=torch.bool),
        is_replay=torch.zeros(1, 1, dtype=torch.bool),
        crashed=torch.zeros(1, 1, dtype=torch.bool),
        has_impact=torch.zeros(1, 1, dtype=torch.bool),
        impact=torch.zeros(1, 1, 2, dtype=torch.float64),
        target_speed=zeros.clone(),
        lane=torch.ones(1, 1, dtype=torch.int64),
        target_lane=torch.ones(1, 1, dtype=torch.int64),
        timer=zeros.clone(),
        lanes=torch.tensor([3]),
        plan=torch.zeros(1, 2, 4, dtype=torch.float64),
        plan_frame=torch.zeros(1, dtype=torch.int64),
    )
    states = []
    for _ in range(frames):
        command = scene.action.clone()
        traffic.move(scene, SIM_DT, ego)
        scene.action = command
        states.append(tuple(scene.state[0, 0].tolist()))
    return states


def dynamics_limits() -> dict:
    """Yaw rate and acceleration limits at full commands: kinematic bicycle against MetaDrive.

    Each test holds one action from a straight start: full steering (action [0, 1]) at 10 and
    25 m/s for 2 s (the peak yaw rate), full throttle for 1 s from 10 and 20 m/s, full brake
    for 0.5 s from 20 m/s, no pedal for 2 s from 25 m/s (the mean accelerations).
    """
    from torchrl_frm.envs.metadrive import MetaDriveCars

    tests = {
        "yaw_rate_rad_s_steer_full_at_10": (10.0, (0.0, 1.0), 20, "yaw"),
        "yaw_rate_rad_s_steer_full_at_25": (25.0, (0.0, 1.0), 20, "yaw"),
        "accel_m_s2_throttle_full_from_10": (10.0, (1.0, 0.0), 10, "accel"),
        "accel_m_s2_throttle_full_from_20": (20.0, (1.0, 0.0), 10, "accel"),
        "accel_m_s2_brake_full_from_20": (20.0, (-1.0, 0.0), 5, "accel"),
        "accel_m_s2_coast_from_25": (25.0, (0.0, 0.0), 20, "accel"),
    }

    def measure(start_speed, states, kind):
        if kind == "yaw":
            headings = [0.0] + [state[2] for state in states]
            return max(abs(b - a) / SIM_DT for a, b in zip(headings, headings[1:], strict=False))
        return (states[-1][3] - start_speed) / (len(states) * SIM_DT)

    cars = MetaDriveCars(len(tests))
    rows = list(range(len(tests)))
    cars.place(rows, [(100.0, 4.0, 0.0, speed) for speed, *_ in tests.values()])
    commands = [(a * ACCELERATION_RANGE, s * STEERING_RANGE) for _, (a, s), *_ in tests.values()]
    trace = [cars.step(rows, commands) for _ in range(max(t[2] for t in tests.values()))]
    cars.close()
    out = {}
    for row, (name, (speed, action, frames, kind)) in enumerate(tests.items()):
        metadrive = [frame[row] for frame in trace[:frames]]
        out[name] = {
            "kinematic": round(measure(speed, _kinematic_drive(speed, action, frames), kind), 3),
            "metadrive": round(measure(speed, metadrive, kind), 3),
        }
    return out


def metadrive_crash_partners(keeper, test_ids, traffic_mode: str) -> dict:
    """Who the IDM keeper's adversarial crashes on MetaDrive were with, per traffic mode.

    CAT's protocol in this process, then its adversarial pass replayed step by step (the same
    episodes: MetaDrive runs are reproducible) to classify each crash's partner: the opponent,
    or a background vehicle ahead of the ego or behind it (bearing beyond 150 degrees).
    """
    from tensordict import TensorDict

    from torchrl_frm.envs.attribution import collision_partner
    from torchrl_frm.envs.evaluation import MAX_EPISODE_STEPS

    env = make_driving_env(
        "metadrive", len(test_ids), terminate_on_crash=True, traffic=traffic_mode, parallel=False
    )
    policy = keeper.as_policy()
    normal = cat_evaluation(env, policy, test_ids).normal
    ids = torch.tensor(test_ids)
    td = env.reset(
        TensorDict(
            reset_scenario_id=ids.unsqueeze(-1),
            reset_adversarial=torch.ones(len(ids), 1, dtype=torch.int64),
            reset_ego_poses=normal.ego_poses,
            reset_ego_valid=normal.ego_valid,
            batch_size=[len(ids)],
        )
    )
    counts = {"opponent": 0, "background ahead": 0, "background behind": 0}
    done = torch.zeros(len(ids), dtype=torch.bool)
    with torch.no_grad():
        for _ in range(MAX_EPISODE_STEPS):
            before = env.traffic.crashed.clone()
            td = env.step(policy(td))["next"]
            fresh = (env.traffic.crashed[:, 0] & ~before[:, 0] & ~done).nonzero().squeeze(-1)
            if len(fresh):
                local, opponent = collision_partner(env, before, fresh)
                for (dx, dy), is_opponent in zip(local.tolist(), opponent.tolist(), strict=True):
                    behind = abs(np.degrees(np.arctan2(dy, dx))) > 150
                    name = "opponent" if is_opponent else "background behind"
                    counts[name if is_opponent or behind else "background ahead"] += 1
            done |= td["done"].squeeze(-1)
            if done.all():
                break
    env.close()
    return {"adversarial_crashes": sum(counts.values()), **counts}


def _leaders(table, scene) -> tuple[torch.Tensor, torch.Tensor]:
    front, has_front = table.ahead(scene.lane)
    return traffic.take(scene.state, front), has_front


def metadrive_missing() -> str | None:
    """None with the metadrive extra installed, else the one-line note the skipped rows carry."""
    if importlib.util.find_spec("metadrive") is not None:
        return None
    note = f"MetaDrive rows skipped: the metadrive extra is not installed ({EXTRA_HINT})"
    print(note, file=sys.stderr)
    return note


def metadrive_rows(keeper, test_ids, quick: bool, skipped: str | None) -> dict:
    """MetaDrive's frames/s, dynamics limits and crash partners.

    ``{"metadrive": {"skipped": note}}`` when ``skipped`` (`metadrive_missing`): the rows that
    need the extra are left out, the rest of the benchmark runs.
    """
    if skipped is not None:
        return {"metadrive": {"skipped": skipped}}
    speed = {}
    for num_envs in (1, 16, 100):
        steps = 10 if quick else max(10, min(60, 2000 // num_envs))
        speed[f"N={num_envs}"] = {
            "frames_per_s": round(metadrive_frames_per_second(num_envs, keeper, steps, False), 1)
        }
    steps = 10 if quick else 20
    speed["N=100, worker process"] = {
        "frames_per_s": round(metadrive_frames_per_second(100, keeper, steps, True), 1)
    }
    return {
        "metadrive": speed,
        "dynamics_limits": dynamics_limits(),
        "metadrive_adversarial_crash_partners": {
            mode: metadrive_crash_partners(keeper, test_ids, mode)
            for mode in ("reactive", "replay")
        },
    }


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
    skipped = metadrive_missing()

    protocol = {}
    backends = [("highway", "reactive"), ("batched", "reactive")]
    if skipped is None:
        backends += [("metadrive", "reactive"), ("metadrive", "replay")]
    for backend, traffic_mode in backends:
        width = 1 if backend == "highway" else len(test_ids)
        name = backend if backend != "metadrive" else f"metadrive ({traffic_mode} traffic)"
        start = time.perf_counter()
        env = make_driving_env(
            backend, num_envs=width, terminate_on_crash=True, traffic=traffic_mode
        )
        summary = cat_evaluation(env, keeper.as_policy(), test_ids).summary()
        env.close()
        protocol[name] = {key: round(value, 3) for key, value in summary.items()}
        protocol[name]["seconds"] = round(time.perf_counter() - start, 1)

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
        **metadrive_rows(keeper, test_ids, args.quick, skipped),
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
