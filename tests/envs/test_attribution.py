"""Crash attribution: kinds from the collision geometry, deterministic replays, counterfactuals."""

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_frm.envs import IDMLaneKeeper, cat_evaluation, make_driving_env
from torchrl_frm.envs.attribution import MANEUVERS, crash_attribution

IDS = list(range(400, 420))


class HeldAcceleration(nn.Module):
    """Lane keeping (the IDM keeper's steering) with a fixed acceleration action."""

    def __init__(self, acceleration: float) -> None:
        super().__init__()
        self.keeper, self.acceleration = IDMLaneKeeper(), acceleration

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        steering = self.keeper(observation)[..., 1]
        return torch.stack([torch.full_like(steering, self.acceleration), steering], -1)


def attribute(acceleration: float):
    policy = TensorDictModule(
        HeldAcceleration(acceleration), in_keys=["observation"], out_keys=["action"]
    )
    env = make_driving_env("batched", len(IDS), scenario_ids=IDS, terminate_on_crash=True)
    evaluation = cat_evaluation(env, policy, IDS)
    return evaluation, crash_attribution(env, policy, evaluation)


@pytest.fixture(scope="module")
def full_throttle():
    return attribute(1.0)


@pytest.mark.slow
def test_replays_reproduce_every_crash(full_throttle):
    evaluation, report = full_throttle
    for outcomes, attributed in (
        (evaluation.normal, report.normal),
        (evaluation.adversarial, report.adversarial),
    ):
        assert len(attributed.crashes) == int(outcomes.crashed.sum())
        assert attributed.replay_mismatches == 0
        steps = outcomes.ego_valid[outcomes.crashed, 0].sum(-1) - 1
        assert [c.step for c in attributed.crashes] == steps.tolist()


def test_a_flat_out_ego_drives_into_the_car_ahead_and_braking_would_avoid_it(full_throttle):
    _, report = full_throttle
    crashes = report.normal.crashes
    front = [c for c in crashes if c.kind == "front"]
    assert len(front) >= len(crashes) / 2
    assert all(abs(c.bearing_deg) < 30 for c in front)
    escapes = [c.escape for c in front if c.avoidable]
    assert escapes and all(e in MANEUVERS for e in escapes)
    assert sum(e.startswith("brake") for e in escapes) >= len(escapes) / 2
    summary = report.summary()
    assert summary["normal/crashes/total"] == len(crashes)
    unavoidable = sum(not c.avoidable for c in crashes)
    assert summary["normal/crashes/unavoidable_share"] == pytest.approx(unavoidable / len(crashes))


@pytest.mark.slow
def test_an_ego_that_stops_is_hit_never_drives_into_anyone():
    _, report = attribute(-1.0)
    crashes = report.normal.crashes
    assert crashes and all(c.kind in ("rear", "side") for c in crashes)
    assert all(c.avoidable and not c.escape.startswith("brake") for c in crashes)


def test_attribution_needs_the_batched_backend(full_throttle):
    evaluation, _ = full_throttle
    with pytest.raises(TypeError, match="BatchedDrivingEnv"):
        crash_attribution(object(), None, evaluation)
