import json
from dataclasses import asdict

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import Actor, ValueOperator
from torchrl.objectives import TD3Loss

from torchrl_frm.attacks import PolicyProbe
from torchrl_frm.attacks.learned import adversary_perturbation
from torchrl_frm.attacks.trainer import (
    WARM_START_SCALE,
    AdversarySettings,
    Victim,
    adversary_action_spec,
    evaluate_adversary,
    make_adversary_env,
    make_adversary_networks,
    make_adversary_td3,
    train_adversary,
)
from torchrl_frm.audit import push_directions
from torchrl_frm.envs import OBS_DIM, TEST_IDS, IDMLaneKeeper, cat_evaluation, make_driving_env

from linear import td3_linear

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
def test_keep_best_keeps_the_strongest_point_of_a_warm_started_learning_curve(monkeypatch):
    from dataclasses import replace

    from torchrl_frm.attacks import trainer as module

    snapshots, scripted = [], iter([0.4, 0.9, 0.2, 0.5])  # frames 0 (the push), 800, 1600; final

    def fake_evaluation(victim, settings, actor, realiser):
        snapshots.append({k: v.clone() for k, v in actor.state_dict().items()})
        rate = next(scripted)
        return {"normal/failure_rate": rate, "adversarial/failure_rate": rate}

    monkeypatch.setattr(module, "evaluate_adversary", fake_evaluation)
    best = replace(TINY, keep="best", frames=1600, eval_interval=800, warm_start=(-1.0, 0.0))
    actor, record = module.train_adversary(scripted_victim(), best, progress=False)
    assert [point["frames"] for point in record["history"]] == [0, 800, 1600]
    assert record["history"][0]["updates"] == 0 and best.name.endswith("_warm180deg_best_seed0")
    last_weight = [k for k in snapshots[0] if k.endswith("weight")][-1]
    assert not snapshots[0][last_weight].any()  # it started as the constant push
    saved = actor.state_dict()
    assert record["kept_frames"] == 800
    assert all(torch.equal(saved[k], snapshots[1][k]) for k in saved)
    for other in (snapshots[0], snapshots[2]):  # it trained on, from the push
        assert not all(torch.equal(saved[k], other[k]) for k in saved)
    assert all(torch.equal(saved[k], snapshots[3][k]) for k in saved)  # measured as kept


def test_two_adversaries_of_one_seed_keep_two_audit_cells():
    assert AdversarySettings(seed=1).label == "learned direction seed 1"  # as committed
    wide = AdversarySettings(parametrisation="perturbation", exploration_noise=0.5)
    assert wide.label == "learned perturbation seed 0 noise 0.5"
    assert AdversarySettings(keep="best").label == "learned direction seed 0 best"


@pytest.mark.parametrize(
    "kwargs",
    [
        {"warm_start": (1.0, 0.0), "parametrisation": "perturbation"},
        {"warm_start": (1.0, 0.0, 0.0)},
        {"warm_start": (0.0, 0.0)},
        {"warm_start": (float("nan"), 1.0)},
    ],
)
def test_a_warm_start_must_be_a_direction_of_the_victims_action(kwargs):
    with pytest.raises(ValueError, match="warm_start must be a non-zero finite direction"):
        AdversarySettings(**kwargs)


def test_a_warm_started_adversary_is_named_by_its_push_and_survives_its_json_record():
    settings = AdversarySettings(warm_start=push_directions()["180deg"], keep="best", seed=1)
    assert settings.name == "direction_victim_eps0.05_warm180deg_best_seed1"
    assert settings.label == "learned direction seed 1 warm 180deg best"
    assert AdversarySettings(warm_start=[0.3, -0.3]).warm_angle == "315deg"
    again = AdversarySettings(**json.loads(json.dumps(asdict(settings))))
    assert again == settings and hash(again) == hash(settings)


@pytest.mark.parametrize("angle", ["0deg", "135deg", "270deg"])
def test_a_warm_started_adversary_realises_its_fixed_push_in_every_state(angle):
    # mu(f) = W f: the push along d moves the features to eps * sign(W^T d), in every state
    direction = torch.tensor(push_directions()[angle])
    settings = AdversarySettings(warm_start=direction.tolist())
    torch.manual_seed(0)
    actor, loss, _ = make_adversary_td3(adversary_action_spec(settings), settings)
    states = TensorDict(observation=torch.randn(16, OBS_DIM), batch_size=[16])
    action = actor(states)["action"]
    largest = direction.abs().max()  # the push, scaled: the directed objective ignores length
    torch.testing.assert_close(action, (WARM_START_SCALE / largest * direction).expand(16, 2))
    targets = loss.target_actor_network_params.flatten_keys()
    assert all(
        torch.equal(v, loss.actor_network_params.flatten_keys()[k]) for k, v in targets.items()
    )
    W = 0.1 * torch.randn(2, OBS_DIM, generator=torch.Generator().manual_seed(1))
    victim = PolicyProbe(td3_linear(W, torch.zeros(OBS_DIM), torch.zeros(2)))
    states["observation"] = states["observation"].clamp(-1, 1)
    realised = adversary_perturbation(
        victim, states, action, "direction", settings.training_realiser()
    )
    torch.testing.assert_close(realised, settings.eps * (direction @ W).sign().expand(16, -1))
