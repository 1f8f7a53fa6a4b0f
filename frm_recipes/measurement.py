"""Shared pieces of the study's measurement scripts (`recipes/study/measure*.py`, audit).

The states a saved policy visits, the cat run whose critic or actor a transfer attack borrows,
and the library's rollouts (`torchrl_frm.audit.families`) in a saved run's scene envs.
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDict

from frm_recipes.factories import make_scene_env
from frm_recipes.runs import load_run, parse_cell_name, saved_config
from torchrl_frm.attacks import PolicyProbe
from torchrl_frm.audit import families, strongest_attack
from torchrl_frm.audit.families import SceneEnv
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
    """The attack with the highest failure rate at ``eps`` (mean of the two modes).

    Ties: `torchrl_frm.audit.strongest_attack`'s rule (the other metrics, then the name).
    """
    at_eps = {attack: runs[f"{eps:g}"] for attack, runs in cells.items() if f"{eps:g}" in runs}
    if not at_eps:
        return {}
    name, failure = strongest_attack(at_eps, "failure")
    return {"attack": name, "failure_rate": failure, **at_eps[name]}


def scene_envs(cfg: dict, backend: str = "batched") -> SceneEnv:
    """``make_env(num_envs, faults)`` of a saved run's test scenes (`make_scene_env`)."""
    return lambda num_envs, faults=None: make_scene_env(
        cfg, num_envs, faults=faults, backend=backend
    )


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
    """`torchrl_frm.audit.families.attack_rollout` in the run's scene envs on ``backend``."""
    make_env = scene_envs(saved_config(run_dir), backend)
    return families.attack_rollout(make_env, probe, judge, attack, eps_values, scenario_ids, config)


def directed_rollout(
    run_dir: Path,
    probe: PolicyProbe,
    directions: dict[str, list[float]],
    scenario_ids: list[int],
    config: PGDConfig,
    backend: str = "batched",
) -> dict[str, dict]:
    """`torchrl_frm.audit.families.directed_rollout` in the run's scene envs on ``backend``."""
    make_env = scene_envs(saved_config(run_dir), backend)
    return families.directed_rollout(make_env, probe, directions, scenario_ids, config)


def fault_rollout(cfg: dict, actor, groups: list[tuple[str, float]], scenario_ids: list[int]):
    """`torchrl_frm.audit.families.fault_rollout` in the scene envs of a run's config ``cfg``."""
    return families.fault_rollout(scene_envs(cfg), actor, groups, scenario_ids)
