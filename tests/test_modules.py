import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from torchrl_frm import FeaturePerturbation, PGDConfig, feature_pgd


def _critic():
    torch.manual_seed(0)
    return TensorDictModule(nn.Linear(4, 1), in_keys=["observation"], out_keys=["value"])


def test_in_place_matches_feature_pgd_and_leaves_no_grads():
    critic = _critic()
    td = TensorDict(observation=torch.randn(16, 4), batch_size=[16])
    clean = td["observation"].clone()
    config = PGDConfig(eps=0.1, step_size=0.04, num_steps=3)
    attack = FeaturePerturbation(
        lambda t: -critic(t)["value"].squeeze(-1), config=config, delta_key="delta"
    )
    attack(td)
    expected = feature_pgd(
        lambda f: -critic.module(f).squeeze(-1), clean, eps=0.1, step_size=0.04, num_steps=3
    ).delta
    torch.testing.assert_close(td["delta"], expected)
    torch.testing.assert_close(td["observation"], clean + expected)
    assert "value" not in td.keys()
    assert all(p.grad is None for p in critic.parameters())


def test_out_key_keeps_clean_entry_and_lowers_value_in_sequential():
    critic = _critic()
    attack = FeaturePerturbation(
        lambda t: -critic(t)["value"].squeeze(-1),
        out_key="observation_adv",
        config=PGDConfig(eps=0.2, step_size=0.1, num_steps=2),
    )
    reader = TensorDictModule(critic.module, in_keys=["observation_adv"], out_keys=["value_adv"])
    pipeline = TensorDictSequential(attack, reader)
    td = TensorDict(observation=torch.randn(32, 4), batch_size=[32])
    clean = td["observation"].clone()
    pipeline(td)
    assert torch.equal(td["observation"], clean)
    w = critic.module.weight.detach().squeeze(0)
    torch.testing.assert_close(
        td["value_adv"].squeeze(-1),
        critic.module(clean).squeeze(-1).detach() - 0.2 * w.abs().sum(),
    )


def test_masked_l2_attack_moves_only_the_kept_features_along_the_unit_slope():
    # -critic is linear with slope -w: the l2 attack on the kept features is r (-w_m) / |w_m|_2
    critic = _critic()
    w = critic.module.weight.detach()[0]
    mask = torch.tensor([True, False, True, True])
    attack = FeaturePerturbation(
        lambda t: -critic(t)["value"].squeeze(-1),
        config=PGDConfig(eps=0.3, step_size=0.1, num_steps=2, norm="l2"),
        mask=mask,
        delta_key="delta",
    )
    td = attack(TensorDict(observation=torch.randn(8, 4), batch_size=[8]))
    kept = -w * mask
    torch.testing.assert_close(td["delta"], (0.2 * kept / kept.norm()).expand(8, 4))
