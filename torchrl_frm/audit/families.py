"""CAT's protocol under each family of attack, and under sensor faults, in batched rollouts.

Every function takes ``make_env(num_envs, faults)``: the scene env to drive in (one env per
scene and group; `torchrl_frm.audit.AuditConfig.make_env`, or a recipe's from its config), and
returns CAT-protocol summaries (`torchrl_frm.envs.evaluation.CATEvaluation.summary`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import fields

import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import EnvBase

from torchrl_frm.attacks import AttackedPolicy, FeatureAdversaryEnv, PolicyProbe
from torchrl_frm.attacks.trainer import AdversarySettings
from torchrl_frm.envs.evaluation import cat_evaluation
from torchrl_frm.envs.faults import SensorFaults, fault
from torchrl_frm.pgd import PGDConfig

SceneEnv = Callable[[int, SensorFaults | None], EnvBase]
"""``make_env(num_envs, faults)``: a batched scene env (CAT's protocol resets each row)."""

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
"""The middle severity of each fault: the audit's default, the results page's table, and the
fault-trained baselines' (``recipes/robust/faults_l2loss.yaml``)."""


def _split(evaluation, groups: Sequence, scenes: int) -> dict:
    return {
        group: evaluation.select(slice(k * scenes, (k + 1) * scenes)).summary()
        for k, group in enumerate(groups)
    }


def attack_rollout(
    make_env: SceneEnv,
    probe: PolicyProbe,
    judge: PolicyProbe | None,
    attack: str,
    eps_values: list[float],
    scenario_ids: list[int],
    config: PGDConfig,
) -> dict[float, dict]:
    """CAT's protocol under a gradient ``attack`` at every eps of ``eps_values`` in one rollout.

    Row group ``k`` of the ``len(eps_values) * len(scenario_ids)`` envs drives every scene with
    the attack at ``eps_values[k]`` (per-row radii; eps 0: the clean policy). ``judge``: the
    other critic of ``"transfer"``. Returns the summary per eps.
    """
    scenes = len(scenario_ids)
    env = make_env(scenes * len(eps_values), None)
    radii = torch.tensor(eps_values, dtype=torch.float32).repeat_interleave(scenes)
    policy = AttackedPolicy(probe, config, attack, judge, radii=radii)
    evaluation = cat_evaluation(env, policy, scenario_ids * len(eps_values))
    env.close()
    return _split(evaluation, eps_values, scenes)


def push_directions(count: int = 8) -> dict[str, list[float]]:
    """``{"<angle>deg": [cos, sin]}``: unit directions of [acceleration, steering], 0 deg first.

    0 deg accelerates, 90 deg steers towards positive steering, 180 deg brakes.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}.")
    angles = [360.0 * k / count for k in range(count)]
    return {
        f"{a:g}deg": [round(math.cos(math.radians(a)), 12), round(math.sin(math.radians(a)), 12)]
        for a in angles
    }


def directed_rollout(
    make_env: SceneEnv,
    probe: PolicyProbe,
    directions: dict[str, list[float]],
    scenario_ids: list[int],
    config: PGDConfig,
) -> dict[str, dict]:
    """CAT's protocol under every push of ``directions`` (`push_directions`) in one rollout."""
    scenes = len(scenario_ids)
    env = make_env(scenes * len(directions), None)
    rows = torch.tensor(list(directions.values()), dtype=torch.float32).repeat_interleave(scenes, 0)
    policy = AttackedPolicy(probe, config, "directed", direction=rows)
    evaluation = cat_evaluation(env, policy, list(scenario_ids) * len(directions))
    env.close()
    return _split(evaluation, list(directions), scenes)


def blackbox_rollout(
    make_env: SceneEnv,
    probe: PolicyProbe,
    source: PolicyProbe,
    scenario_ids: list[int],
    config: PGDConfig,
) -> dict:
    """CAT's protocol under MAD computed on ``source``'s policy and applied to ``probe``'s."""
    env = make_env(len(scenario_ids), None)
    policy = AttackedPolicy(probe, config, "blackbox", source=source)
    summary = cat_evaluation(env, policy, list(scenario_ids)).summary()
    env.close()
    return summary


def learned_rollout(
    make_env: SceneEnv,
    probe: PolicyProbe,
    adversary: TensorDictModule,
    settings: AdversarySettings,
    scenario_ids: list[int],
) -> dict:
    """CAT's protocol with a learned ``adversary`` (of ``settings``) attacking ``probe``.

    Its actions are realised by the evaluation PGD (`AdversarySettings.evaluation_realiser`).
    """
    env = make_env(len(scenario_ids), None)
    attacked = FeatureAdversaryEnv(
        env,
        probe,
        settings.eps,
        parametrisation=settings.parametrisation,
        norm=settings.norm,
        reward=settings.reward,
        realiser=settings.evaluation_realiser(),
    )
    summary = cat_evaluation(attacked, adversary, list(scenario_ids)).summary()
    env.close()
    return summary


def grouped_faults(groups: list[tuple[str, float]], scenes: int) -> SensorFaults:
    """Per-env faults: row group ``k`` of ``scenes`` envs carries fault ``groups[k]`` alone.

    ``("clean", 0)``: no fault.
    """
    columns = {f.name: [] for f in fields(SensorFaults)}
    for name, severity in groups:
        values = fault(name, severity).scalars() if name != "clean" else SensorFaults().scalars()
        for key, value in values.items():
            columns[key] += [value] * scenes
    return SensorFaults(**columns)


def fault_rollout(
    make_env: SceneEnv,
    actor: TensorDictModule,
    groups: list[tuple[str, float]],
    scenario_ids: list[int],
) -> dict[tuple[str, float], dict]:
    """CAT's protocol with each ``(fault, severity)`` of ``groups`` in one batched rollout.

    ``("clean", 0)`` is the fault-free group. Returns ``{(fault, severity): summary}``.
    """
    scenes = len(scenario_ids)
    env = make_env(scenes * len(groups), grouped_faults(groups, scenes))
    evaluation = cat_evaluation(env, actor, scenario_ids * len(groups))
    env.close()
    return _split(evaluation, groups, scenes)
