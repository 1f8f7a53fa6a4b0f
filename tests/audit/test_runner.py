"""The audit of a policy built here, outside the recipes: a scripted driver as a TD3 policy."""

import pytest
import torch
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, Actor, ValueOperator
from torchrl.objectives import TD3Loss

from torchrl_frm.attacks import PolicyProbe
from torchrl_frm.attacks.trainer import AdversarySettings, make_adversary_networks
from torchrl_frm.audit import AuditConfig, audit
from torchrl_frm.envs import OBS_DIM, TEST_IDS, IDMLaneKeeper, cat_evaluation, make_driving_env

SCENES = 3
SPEC = Bounded(-torch.ones(2), torch.ones(2), (2,))


def keeper_actor() -> Actor:
    """The IDM lane keeper as a deterministic actor (an identity layer gives it parameters)."""
    identity = nn.Linear(2, 2)
    nn.init.eye_(identity.weight)
    nn.init.zeros_(identity.bias)
    return Actor(nn.Sequential(IDMLaneKeeper(), identity), in_keys=["observation"], spec=SPEC)


def keeper_loss() -> TD3Loss:
    torch.manual_seed(0)
    critic = MLP(in_features=OBS_DIM + 2, out_features=1, num_cells=[])  # concatenates its inputs
    qvalue = ValueOperator(critic, in_keys=["observation", "action"])
    return TD3Loss(keeper_actor(), qvalue, action_spec=SPEC, num_qvalue_nets=2)


def test_the_audit_of_a_scripted_driver_is_cat_protocol_clean_attacked_and_faulty():
    config = AuditConfig(
        scenes=SCENES,
        families=("gradient", "push", "faults"),
        pushes=4,
        pgd_steps=3,
        pgd_restarts=0,
        faults={"latency": 0.0, "speed_bias": -16.0},
    )
    record = audit(keeper_loss(), config, progress=False)
    ids = list(TEST_IDS)[:SCENES]
    env = make_driving_env(
        "batched", SCENES, scenario_ids=ids, scenario_order="cycle", terminate_on_crash=True
    )
    assert record.clean == cat_evaluation(env, IDMLaneKeeper().as_policy(), ids).summary()
    assert set(record.attacks["gradient"]) == {"random", "MAD", "own critic"}  # no transfer
    assert list(record.attacks["push"]) == ["push 0deg", "push 90deg", "push 180deg", "push 270deg"]
    assert record.faults["latency"] == record.clean  # a fault at severity 0 changes nothing
    assert record.faults["speed_bias"] != record.clean
    rows = [r for r in record.table() if r["group"] in ("gradient", "push")]
    assert record.strongest("unsafe")[1] == max(r["unsafe"] for r in rows)
    assert record.strongest("route completion")[1] == min(r["route completion"] for r in rows)
    assert set(record.seconds) == {"clean", "gradient", "push", "faults"}


def test_an_actor_alone_is_audited_without_the_attacks_that_read_a_critic():
    probe = PolicyProbe.from_actor(keeper_actor(), SPEC, OBS_DIM)
    config = AuditConfig(scenes=2, families=("gradient",), pgd_steps=2, pgd_restarts=0)
    record = audit(probe, config, progress=False)
    assert set(record.attacks["gradient"]) == {"random", "MAD"}
    with pytest.raises(ValueError, match="no critic"):
        probe.qvalue(None, None, None)


def test_a_given_learned_adversary_attacks_and_a_trained_one_reports_its_training():
    loss = keeper_loss()
    settings = AdversarySettings(eps=0.05, seed=4)
    actor, _ = make_adversary_networks(SPEC)
    config = AuditConfig(scenes=2, families=("learned",), learned_frames=160, pgd_steps=2)
    given = audit(loss, config, adversary=(actor, settings), progress=False)
    assert list(given.attacks["learned"]) == ["learned direction seed 4"]
    assert given.learned_training is None
    trained = audit(loss, config, progress=False)
    (cell,) = trained.attacks["learned"].values()
    assert cell == trained.learned_training["final"]
    assert trained.learned_training["settings"]["frames"] == 160
    assert trained.learned_training["settings"]["eval_scenes"] == 2


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"eps": 0.0}, "eps must be > 0"),
        ({"scenes": 0}, "scenes must be in"),
        ({"backend": "highway"}, "backend must be one of"),
        ({"families": ("push", "mad")}, "families must be among"),
        ({"faults": {"fog": 1.0}}, "faults must be among"),
        ({"device": "meta", "families": ("learned",)}, "run on the CPU"),
    ],
)
def test_bad_audit_settings_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AuditConfig(**kwargs)


def test_the_black_box_family_needs_a_source_and_the_policy_must_be_a_loss():
    with pytest.raises(ValueError, match="needs blackbox_source"):
        audit(keeper_loss(), AuditConfig(families=("black-box",)), progress=False)
    with pytest.raises(ValueError, match="policy: expected a TD3Loss or SACLoss"):
        audit(keeper_actor(), AuditConfig(families=()), progress=False)


def test_a_sac_policy_is_audited_with_its_own_critic_and_deterministically():
    from torchrl.objectives import SACLoss

    from conftest import make_sac_nets

    actor, critic = make_sac_nets(obs_dim=OBS_DIM)
    loss = SACLoss(actor, critic, action_spec=SPEC)
    config = AuditConfig(scenes=2, families=("gradient",), pgd_steps=2, pgd_restarts=0)
    record = audit(loss, config, progress=False)
    assert set(record.attacks["gradient"]) == {"random", "MAD", "own critic"}
    assert audit(loss, config, progress=False).attacks == record.attacks  # SAC's mean action


def test_the_audit_drives_on_metadrive_when_asked():
    pytest.importorskip("metadrive")
    config = AuditConfig(scenes=2, backend="metadrive", families=())  # each family: an engine
    record = audit(keeper_loss(), config, progress=False)
    ids = list(TEST_IDS)[:2]
    env = make_driving_env(
        "metadrive", 2, scenario_ids=ids, scenario_order="cycle", terminate_on_crash=True
    )
    assert record.clean == cat_evaluation(env, IDMLaneKeeper().as_policy(), ids).summary()
    env.close()
