"""Shared pieces of the study's measurement scripts (`recipes/study/measure*.py`, audit).

The states a saved policy visits, the cat run whose critic or actor a transfer attack borrows,
CAT's protocol under a gradient attack at several radii in one batched rollout, and under sensor
faults at graded severities in one batched rollout.
"""

from __future__ import annotations

import math
from dataclasses import fields
from pathlib import Path

import torch
from tensordict import TensorDict

from frm_recipes.factories import make_scene_env
from frm_recipes.runs import load_run, parse_cell_name, saved_config
from torchrl_frm.attacks import AttackedPolicy, PolicyProbe
from torchrl_frm.envs.evaluation import cat_evaluation
from torchrl_frm.envs.faults import SensorFaults, fault
from torchrl_frm.pgd import PGDConfig


def make_states(run_dir: Path, count: int = 1024) -> TensorDict:
    """The first ``count`` (observation, action) pairs of the run's policy in the test scenes."""
    _, actor, _, env = load_run(run_dir)
    width = env.batch_size.numel()
    with torch.no_grad():
        rollout = env.rollout(-(-count // width), actor, break_when_any_done=False)
    states = rollout.transpose(0, 1).reshape(-1)[:count]  # time-major: early states first
    if states.numel() < count:
        raise ValueError(f"only {states.numel()} states, {count} asked for")
    return states.select("observation", "action").clone()


def transfer_source(run_dir: Path, seeds: int = 5) -> Path:
    """The cat run of the next seed (``cat_seed<k+1 mod seeds>``) beside ``run_dir``."""
    cell = parse_cell_name(run_dir.name)
    if cell is None:
        raise ValueError(f"{run_dir.name} is not a <variant>_seed<k> folder; pass --transfer-from")
    return run_dir.parent / f"cat_seed{(cell[1] + 1) % seeds}"


def strongest(cells: dict[str, dict], eps: float) -> dict:
    """The attack with the highest failure rate at ``eps`` (mean of the two modes)."""

    def failure(summary: dict) -> float:
        return (summary["normal/failure_rate"] + summary["adversarial/failure_rate"]) / 2

    at_eps = {attack: runs[f"{eps:g}"] for attack, runs in cells.items() if f"{eps:g}" in runs}
    if not at_eps:
        return {}
    name = max(at_eps, key=lambda attack: (failure(at_eps[attack]), attack))
    return {"attack": name, "failure_rate": failure(at_eps[name]), **at_eps[name]}


def attack_rollout(
    run_dir: Path,
    probe: PolicyProbe,
    judge: PolicyProbe | None,
    attack: str,
    eps_values: list[float],
    scenario_ids: list[int],
    config: PGDConfig,
    backend: str = "batched",
) -> dict[float, dict]:
    """CAT's protocol under ``attack`` at every eps of ``eps_values`` in one batched rollout.

    Row group ``k`` of the ``len(eps_values) * len(scenario_ids)`` envs drives every scene with
    the attack at ``eps_values[k]`` (per-row radii, `torchrl_frm.metrics.attack_delta`; eps 0:
    the clean policy). ``backend``: `make_scene_env`'s. Returns the summary per eps.
    """
    scenes = len(scenario_ids)
    env = make_scene_env(saved_config(run_dir), scenes * len(eps_values), backend=backend)
    radii = torch.tensor(eps_values, dtype=torch.float32).repeat_interleave(scenes)
    policy = AttackedPolicy(probe, config, attack, judge, radii=radii)
    evaluation = cat_evaluation(env, policy, scenario_ids * len(eps_values))
    env.close()
    return {
        eps: evaluation.select(slice(k * scenes, (k + 1) * scenes)).summary()
        for k, eps in enumerate(eps_values)
    }


def push_directions(count: int = 8) -> dict[str, list[float]]:
    """``{"<angle>deg": [cos, sin]}``: unit directions of [acceleration, steering], 0 deg first.

    0 deg accelerates, 90 deg steers towards positive steering, 180 deg brakes.
    """
    angles = [360.0 * k / count for k in range(count)]
    return {
        f"{a:g}deg": [round(math.cos(math.radians(a)), 12), round(math.sin(math.radians(a)), 12)]
        for a in angles
    }


def directed_rollout(
    run_dir: Path,
    probe: PolicyProbe,
    directions: dict[str, list[float]],
    scenario_ids: list[int],
    config: PGDConfig,
    backend: str = "batched",
) -> dict[str, dict]:
    """CAT's protocol under every push of ``directions`` in one batched rollout."""
    scenes = len(scenario_ids)
    env = make_scene_env(saved_config(run_dir), scenes * len(directions), backend=backend)
    rows = torch.tensor(list(directions.values()), dtype=torch.float32).repeat_interleave(scenes, 0)
    policy = AttackedPolicy(probe, config, "directed", direction=rows)
    evaluation = cat_evaluation(env, policy, list(scenario_ids) * len(directions))
    env.close()
    return {
        name: evaluation.select(slice(k * scenes, (k + 1) * scenes)).summary()
        for k, name in enumerate(directions)
    }


SEVERITIES = {
    "lidar_dropout": (0.25, 0.5, 0.75, 1.0),
    "lidar_noise": (2.0, 4.0, 8.0, 16.0),
    "missed_detection": (0.25, 0.5, 0.65, 0.75),
    "detector_noise": (2.0, 4.0, 8.0, 16.0),
    "latency": (0.1, 0.2, 0.3, 0.4),
    "speed_bias": (-2.0, -4.0, -8.0, -16.0),
    "heading_noise": (0.05, 0.1, 0.2, 0.4),
}
"""The graded severities of each fault (`torchrl_frm.envs.faults.FAULT_UNITS`), graded on cat seed 0
so that the highest makes it fail clearly (lidar range noise never does: at 16 m it fails 0.14
against 0.12 clean). A negative speed bias: the car believes it drives slower than it does."""
MIDDLE = {name: values[1] for name, values in SEVERITIES.items()}
"""The middle severity of each fault: the page's table, and the fault-trained baseline's
(``recipes/robust/faults_l2loss.yaml``)."""


def grouped_faults(groups: list[tuple[str, float]], scenes: int) -> SensorFaults:
    """Per-env faults: row group ``k`` of ``scenes`` envs carries fault ``groups[k]`` alone."""
    columns = {f.name: [] for f in fields(SensorFaults)}
    for name, severity in groups:
        values = fault(name, severity).scalars() if name != "clean" else SensorFaults().scalars()
        for key, value in values.items():
            columns[key] += [value] * scenes
    return SensorFaults(**columns)


def fault_rollout(cfg: dict, actor, groups: list[tuple[str, float]], scenario_ids: list[int]):
    """CAT's protocol with each ``(fault, severity)`` of ``groups`` in one batched rollout.

    ``("clean", 0)`` is the fault-free group. Returns ``{(fault, severity): summary}``.
    """
    scenes = len(scenario_ids)
    faults = grouped_faults(groups, scenes)
    env = make_scene_env(cfg, num_envs=scenes * len(groups), faults=faults)
    evaluation = cat_evaluation(env, actor, scenario_ids * len(groups))
    return {
        group: evaluation.select(slice(k * scenes, (k + 1) * scenes)).summary()
        for k, group in enumerate(groups)
    }
