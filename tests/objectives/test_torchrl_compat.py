"""Every public TD3Loss / SACLoss usage works the same on the FRM subclasses.

With FRM off (``frm_side="none"``) each output must equal the parent loss's exactly; with FRM on
(``"both"``) the same call must run and keep the parent's output structure.
"""

import copy

import pytest
import torch
from torch import nn
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import SACLoss, TD3Loss, ValueEstimators

from torchrl_frm import FRMSACLoss, FRMTD3Loss

from conftest import (
    OBS_DIM,
    action_spec,
    make_batch,
    make_sac_nets,
    make_td3_nets,
)

KINDS = ("td3", "sac")


def build(kind, frm_side="none", nets=None, **kwargs):
    """(parent loss, FRM loss) on identical copies of the same networks."""
    actor, critic = (
        nets if nets is not None else (make_td3_nets() if kind == "td3" else make_sac_nets())
    )
    if kind == "td3":
        kwargs.setdefault("action_spec", action_spec())
    parent_cls, frm_cls = (TD3Loss, FRMTD3Loss) if kind == "td3" else (SACLoss, FRMSACLoss)
    torch.manual_seed(0)  # the extra Q heads are drawn at construction
    parent = parent_cls(copy.deepcopy(actor), copy.deepcopy(critic), **kwargs)
    torch.manual_seed(0)
    frm = frm_cls(copy.deepcopy(actor), copy.deepcopy(critic), frm_side=frm_side, **kwargs)
    return parent, frm


def build_frm(kind, nets=None, **kwargs):
    """The FRM loss of `build` alone (for options the parent does not take)."""
    actor, critic = (
        nets if nets is not None else (make_td3_nets() if kind == "td3" else make_sac_nets())
    )
    if kind == "td3":
        kwargs.setdefault("action_spec", action_spec())
    torch.manual_seed(0)
    cls = FRMTD3Loss if kind == "td3" else FRMSACLoss
    return cls(copy.deepcopy(actor), copy.deepcopy(critic), **kwargs)


def outputs(loss, td, seed=0):
    torch.manual_seed(seed)
    return loss(td.clone())


def assert_same(a, b, keys=None):
    keys = keys or [k for k in a.keys() if k.startswith("loss")]
    for key in keys:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


def loss_keys(loss):
    return [k for k in loss.out_keys if k.startswith("loss")]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("frm_side", ["none", "both"])
def test_select_out_keys_and_keyword_calls_with_renamed_keys(kind, frm_side):
    parent, frm = build(kind, frm_side)
    renames = {"reward": "r", "done": "d", "terminated": "t"}
    batch = make_batch()
    kwargs = {
        "observation": batch["observation"],
        "action": batch["action"],
        "next_r": batch["next", "reward"],
        "next_d": batch["next", "done"],
        "next_t": batch["next", "terminated"],
        "next_observation": batch["next", "observation"],
    }
    results = []
    for loss in (parent, frm):
        loss.set_keys(**renames)
        loss.select_out_keys("loss_actor", "loss_qvalue")
        assert loss.out_keys == ["loss_actor", "loss_qvalue"]
        torch.manual_seed(0)
        out = loss(**kwargs)
        assert isinstance(out, tuple) and len(out) == 2
        assert all(v.ndim == 0 and torch.isfinite(v) for v in out)
        results.append(out)
    if frm_side == "none":
        for a, b in zip(*results, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_sac_accepts_a_list_of_critics_as_sacloss_does():
    actor, critic = make_sac_nets()
    other = copy.deepcopy(critic)
    for layer in other.modules():
        if isinstance(layer, nn.Linear):
            nn.init.normal_(layer.weight)
    batch = make_batch()
    parent = SACLoss(copy.deepcopy(actor), [copy.deepcopy(critic), copy.deepcopy(other)])
    frm = FRMSACLoss(
        copy.deepcopy(actor), [copy.deepcopy(critic), copy.deepcopy(other)], frm_side="none"
    )
    assert frm.num_qvalue_nets == parent.num_qvalue_nets == 2
    torch.testing.assert_close(frm.qvalue_network_params, parent.qvalue_network_params)
    assert_same(outputs(parent, batch), outputs(frm, batch))
    robust = FRMSACLoss(copy.deepcopy(actor), [copy.deepcopy(critic), copy.deepcopy(other)])
    out = outputs(robust, batch)
    assert robust.tensor_keys.feature == "observation" and out["frm_gap_qvalue"] >= 0


@pytest.mark.parametrize("kind", KINDS)
def test_reset_parameters_recursive_resets_the_networks_and_their_targets(kind):
    _, frm = build(kind, "both")
    before = frm.qvalue_network_params.clone()
    frm.reset_parameters_recursive()
    after = frm.qvalue_network_params
    assert not torch.equal(
        before["module", "mlp", "0", "weight"], after["module", "mlp", "0", "weight"]
    )
    out = outputs(frm, make_batch())
    assert torch.isfinite(out["loss_qvalue"])


@pytest.mark.parametrize("kind", KINDS)
def test_state_dict_round_trip_gives_the_same_losses(kind):
    _, frm = build(kind, "both")
    frm.eps = 0.03
    for params in frm.parameters():
        params.data.add_(0.01 * torch.randn_like(params))
    _, fresh = build(kind, "both")
    fresh.load_state_dict(frm.state_dict())
    assert fresh.eps == pytest.approx(0.03)
    assert_same(outputs(frm, make_batch()), outputs(fresh, make_batch()))


@pytest.mark.parametrize("kind", KINDS)
def test_deactivate_vmap_and_vmap_randomness_give_the_same_losses(kind):
    batch = make_batch()
    _, vmapped = build(kind, "both")
    _, looped = build(kind, "both", deactivate_vmap=True)
    for key in loss_keys(vmapped):
        torch.testing.assert_close(outputs(vmapped, batch)[key], outputs(looped, batch)[key])
    parent, frm = build(kind, "none")
    for loss in (parent, frm):
        loss.set_vmap_randomness("same")
    assert_same(outputs(parent, batch), outputs(frm, batch))
    assert frm.vmap_randomness == "same"


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
def test_every_reduction(kind, reduction):
    batch = make_batch()
    parent, frm = build(kind, "none", reduction=reduction)
    expected = outputs(parent, batch)
    assert_same(expected, outputs(frm, batch))
    _, robust = build(kind, "both", reduction=reduction)
    out = outputs(robust, batch)
    for key in loss_keys(parent):
        assert out[key].shape == expected[key].shape, key
    if reduction == "sum":
        _, mean = build(kind, "both", reduction="mean")
        torch.testing.assert_close(out["loss_qvalue"], outputs(mean, batch)["loss_qvalue"] * 64)


@pytest.mark.parametrize("kind", KINDS)
def test_nested_keys_through_set_keys(kind):
    key = ("agent", "observation")
    nets = make_td3_nets(obs_key=key) if kind == "td3" else make_sac_nets(obs_key=key)
    parent, frm = build(kind, "none", nets=nets)
    batch = make_batch(obs_key=key)
    for loss in (parent, frm):
        loss.set_keys(reward=("agent", "reward"))
    batch["next", "agent", "reward"] = batch["next"].pop("reward")
    assert_same(outputs(parent, batch), outputs(frm, batch))
    _, robust = build(kind, "both", nets=nets)
    robust.set_keys(reward=("agent", "reward"))
    assert robust.tensor_keys.feature == key
    assert torch.isfinite(outputs(robust, batch)["loss_qvalue"])


@pytest.mark.parametrize("kind", KINDS)
def test_prioritized_replay_weights(kind):
    batch = make_batch()
    weights = torch.zeros(64)
    weights[:8] = 8.0  # only the first 8 samples count
    weighted = batch.clone()
    weighted["priority_weight"] = weights
    parent, frm = build(kind, "none")
    assert_same(outputs(parent, weighted), outputs(frm, weighted))
    _, robust = build(kind, "both", reduction="none")
    per_sample = outputs(robust, batch)["loss_qvalue"]
    _, robust_mean = build(kind, "both")
    weighted_mean = outputs(robust_mean, weighted)["loss_qvalue"]
    # TorchRL's weighted mean: (loss * w).sum() / w.sum(), here the mean of the first 8 samples
    expected = (per_sample.reshape(-1, 64).sum(0) * weights).sum() / weights.sum()
    torch.testing.assert_close(weighted_mean, expected, rtol=1e-5, atol=1e-6)


SIDES = {  # smooth betas that make the penalty as large as the TD / actor loss on these nets
    "critic worst": dict(frm_side="critic"),
    "critic worst, kappa 0.5": dict(frm_side="critic", kappa=0.5),
    "critic smooth": dict(frm_side="critic", critic_objective="smooth", critic_beta=1e3),
    "actor worst": dict(frm_side="actor"),
    "actor worst, kappa 0.5": dict(frm_side="actor", kappa=0.5),
    "actor smooth": dict(frm_side="actor", actor_objective="smooth", actor_beta=1e3),
}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("side", SIDES)
def test_every_objective_weights_and_masks_samples_as_torchrl_does(kind, side):
    # Every FRM term is per sample like the TD loss: prioritized-replay weights give TorchRL's
    # weighted mean of the per-sample losses (reduction "none"), and a validity mask
    # (("collector", "mask")) the plain mean of the samples it keeps, for the adversarial, the
    # clean (kappa < 1) and the smooth terms alike.
    batch = make_batch()
    key = "loss_qvalue" if side.startswith("critic") else "loss_actor"
    kwargs = dict(start="random", step_size=0.04, **SIDES[side])
    keep = torch.zeros(64, dtype=torch.bool)
    keep[:8] = True
    per_sample = outputs(build_frm(kind, reduction="none", **kwargs), batch)[key]
    expected = per_sample.reshape(-1, 64).sum(0)[:8].mean()
    weighted = batch.clone()
    weighted["priority_weight"] = keep * 8.0
    masked = batch.clone()
    masked["collector", "mask"] = keep
    for inputs in (weighted, masked):
        out = outputs(build_frm(kind, **kwargs), inputs)[key]
        torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-6)


def test_sac_smooth_actor_adds_its_penalty_to_sacs_actor_loss():
    nets = make_sac_nets()
    parent, _ = build("sac", nets=nets)
    smooth = dict(actor_objective="smooth", actor_beta=1e3, start="random")
    frm = build_frm("sac", nets=nets, frm_side="actor", **smooth)
    batch = make_batch()
    out, ref = outputs(frm, batch), outputs(parent, batch)
    assert out["frm_gap_actor"] > 0
    torch.testing.assert_close(out["loss_actor"], ref["loss_actor"] + out["frm_gap_actor"])


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(
    "estimator", [ValueEstimators.TD0, ValueEstimators.TD1, ValueEstimators.TDLambda]
)
def test_value_estimators(kind, estimator):
    batch = make_batch(batch=16).unsqueeze(0)  # one trajectory of 16 steps: [1, 16]
    batch["next", "done"][0, -1] = True
    parent, frm = build(kind, "none")
    _, robust = build(kind, "both")
    for loss in (parent, frm, robust):
        loss.make_value_estimator(estimator, gamma=0.9)
    assert_same(outputs(parent, batch), outputs(frm, batch))
    assert torch.isfinite(outputs(robust, batch)["loss_qvalue"])


@pytest.mark.parametrize("kind", KINDS)
def test_terminated_and_truncated_are_told_apart(kind):
    batch = make_batch()
    batch["next", "done"][:32] = True  # ends: the first 16 terminated, the next 16 truncated
    batch["next", "terminated"][:16] = True
    parent, frm = build(kind, "none")
    assert_same(outputs(parent, batch), outputs(frm, batch))
    if kind == "sac":
        return  # SAC v2 has no separate value loss entry point with target metadata
    _, robust = build(kind, "both")
    torch.manual_seed(0)
    _, metadata = robust.value_loss(batch.clone())
    torch.manual_seed(0)
    _, reference = parent.value_loss(batch.clone())
    torch.testing.assert_close(
        metadata["target_value"], reference["target_value"].reshape_as(metadata["target_value"])
    )
    reward = batch["next", "reward"].squeeze(-1)
    torch.testing.assert_close(metadata["target_value"].reshape(-1)[:16], reward[:16])


def test_sac_v1_still_refused():
    actor, critic = make_sac_nets()
    value = ValueOperator(
        MLP(in_features=OBS_DIM, out_features=1, num_cells=[8]), in_keys=["observation"]
    )
    with pytest.raises(ValueError, match="SAC v2 only"):
        FRMSACLoss(actor, critic, value_network=value)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("frm_side", ["none", "actor", "critic", "both"])
def test_a_keyword_call_returns_the_parents_values_as_each_parent_does(kind, frm_side):
    # The two TorchRL suites ask different things of out_keys, and each subclass follows its
    # parent: test_td3_notensordict rebuilds TD3Loss's whole output from the keyword call, so
    # FRMTD3Loss returns TD3Loss's values and then the frm_* diagnostics; test_sac_notensordict
    # unpacks exactly SACLoss's five values, so FRMSACLoss returns those and nothing else.
    parent, loss = build(kind, frm_side)
    for module in (parent, loss):
        module.make_value_estimator(gamma=0.99)
    batch = make_batch()
    kwargs = {
        "observation": batch["observation"],
        "action": batch["action"],
        "next_reward": batch["next", "reward"],
        "next_done": batch["next", "done"],
        "next_terminated": batch["next", "terminated"],
        "next_observation": batch["next", "observation"],
    }
    torch.manual_seed(0)
    by_td = loss(batch.clone())
    torch.manual_seed(0)
    by_keyword = loss(**kwargs)
    frm_keys = sorted(k for k in by_td.keys() if k.startswith("frm_"))
    assert (len(frm_keys) > 0) == (frm_side != "none")
    expected_keys = list(parent.out_keys) + (frm_keys if kind == "td3" else [])
    assert sorted(loss.out_keys) == sorted(expected_keys)
    assert loss.out_keys[: len(parent.out_keys)] == list(parent.out_keys)
    assert len(by_keyword) == len(expected_keys)
    for key, value in zip(loss.out_keys, by_keyword, strict=True):
        torch.testing.assert_close(value, by_td[key], rtol=0, atol=0, msg=key)
    loss.eps = 0.0  # a warm-up's start: no diagnostics, and none announced
    assert loss.out_keys == list(parent.out_keys)
