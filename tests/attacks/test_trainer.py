import pytest
import torch
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import Actor, ValueOperator
from torchrl.objectives import TD3Loss

from torchrl_frm.attacks import PolicyProbe
from torchrl_frm.attacks.trainer import (
    AdversarySettings,
    Victim,
    evaluate_adversary,
    make_adversary_env,
    make_adversary_networks,
    train_adversary,
)
from torchrl_frm.envs import OBS_DIM, TEST_IDS, IDMLaneKeeper, cat_evaluation, make_driving_env

TINY = AdversarySettings(
    eps=0.02,
    frames=2400,
    num_envs=20,
    frames_per_batch=80,
    init_random_frames=400,
    updates_per_batch=8,
    eval_interval=1200,
    eval_scenes=20,
    train_pgd_steps=5,
    eval_pgd_steps=5,
    eval_restarts=0,
)


def scripted_victim() -> Victim:
    """The IDM lane keeper as a TD3 policy (an identity layer gives TD3Loss its parameters)."""
    identity = nn.Linear(2, 2)
    nn.init.eye_(identity.weight)
    nn.init.zeros_(identity.bias)
    spec = Bounded(-torch.ones(2), torch.ones(2), (2,))
    actor = Actor(nn.Sequential(IDMLaneKeeper(), identity), in_keys=["observation"], spec=spec)
    qvalue = ValueOperator(nn.Linear(OBS_DIM + 2, 1), in_keys=["observation", "action"])
    return Victim(PolicyProbe(TD3Loss(actor, qvalue, action_spec=spec, num_qvalue_nets=1)))


def failure(summary: dict) -> float:
    return (summary["normal/failure_rate"] + summary["adversarial/failure_rate"]) / 2


@pytest.mark.slow
def test_a_tiny_adversary_trained_against_a_scripted_victim_raises_its_failure_rate():
    victim = scripted_victim()
    scenes = list(TEST_IDS)[: TINY.eval_scenes]
    env = make_driving_env("batched", len(scenes), scenario_ids=scenes, terminate_on_crash=True)
    clean = failure(cat_evaluation(env, IDMLaneKeeper().as_policy(), scenes).summary())
    torch.manual_seed(TINY.seed)
    untrained, _ = make_adversary_networks(
        make_adversary_env(
            victim,
            TINY,
            num_envs=1,
            scenario_ids=scenes,
            realiser=TINY.evaluation_realiser(),
            adversarial_probability=0.0,
        ).action_spec_unbatched
    )
    before = failure(evaluate_adversary(victim, TINY, untrained, TINY.evaluation_realiser()))
    trained, record = train_adversary(victim, TINY, progress=False)
    after = failure(record["final"])
    # an untrained direction net is already a near-constant push (0.88 here, against 0.30
    # clean); training finds a stronger one (0.95)
    assert after > clean + 0.2 and after > before
    assert [p["frames"] for p in record["history"]] == [1200, 2400]
    assert record["kept_frames"] == 2400
    torch.manual_seed(TINY.seed)  # the final measurement is that of the returned actor
    assert evaluate_adversary(victim, TINY, trained, TINY.evaluation_realiser()) == record["final"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"eps": 0.0}, "eps must be > 0"),
        ({"frames": 10, "frames_per_batch": 80}, "frames >= frames_per_batch"),
        ({"eval_scenes": 0}, "eval_scenes must be in"),
        ({"exploration_noise": -0.1}, "exploration_noise must be >= 0"),
        ({"keep": "first"}, "keep must be one of"),
    ],
)
def test_bad_adversary_settings_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AdversarySettings(**kwargs)


def test_an_adversarys_folder_names_a_non_default_exploration_noise():
    assert AdversarySettings(seed=1).name == "direction_victim_eps0.05_seed1"  # as committed
    wide = AdversarySettings(parametrisation="perturbation", exploration_noise=0.5)
    assert wide.name == "perturbation_victim_eps0.05_noise0.5_seed0"


@pytest.mark.slow
def test_keep_best_keeps_the_weights_of_the_strongest_point_of_the_learning_curve(monkeypatch):
    from dataclasses import replace

    from torchrl_frm.attacks import trainer as module

    snapshots, scripted = [], iter([0.9, 0.2, 0.5])  # the curve's two points, then the final

    def fake_evaluation(victim, settings, actor, realiser):
        snapshots.append({k: v.clone() for k, v in actor.state_dict().items()})
        rate = next(scripted)
        return {"normal/failure_rate": rate, "adversarial/failure_rate": rate}

    monkeypatch.setattr(module, "evaluate_adversary", fake_evaluation)
    best = replace(TINY, keep="best", frames=1600, eval_interval=800)
    actor, record = module.train_adversary(scripted_victim(), best, progress=False)
    saved = actor.state_dict()
    assert record["kept_frames"] == 800 and best.name.endswith("_best_seed0")
    assert all(torch.equal(saved[k], snapshots[0][k]) for k in saved)
    assert not all(torch.equal(saved[k], snapshots[1][k]) for k in saved)  # it trained on
    assert all(torch.equal(saved[k], snapshots[2][k]) for k in saved)  # measured as kept


def test_two_adversaries_of_one_seed_keep_two_audit_cells():
    assert AdversarySettings(seed=1).label == "learned direction seed 1"  # as committed
    wide = AdversarySettings(parametrisation="perturbation", exploration_noise=0.5)
    assert wide.label == "learned perturbation seed 0 noise 0.5"
    assert AdversarySettings(keep="best").label == "learned direction seed 0 best"
