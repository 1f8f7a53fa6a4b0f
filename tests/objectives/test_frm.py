"""What FRMTD3Loss and FRMSACLoss share (``torchrl_frm/objectives/_frm.py``).

Settings and their errors, when a side is active, the encoder's keys and target, the random
start's stream, and the diagnostics under every reduction, mask and batch shape.
"""

import copy

import pytest
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import MLP, Actor, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, TD3Loss

from torchrl_frm import FRMSACLoss, FRMTD3Loss

from conftest import (
    ACT_DIM,
    OBS_DIM,
    CriticNet,
    action_spec,
    make_batch,
    make_sac_nets,
    make_td3_nets,
)

KINDS = ("td3", "sac")


def frm(kind, nets=None, **kwargs):
    actor, critic = nets or (make_td3_nets() if kind == "td3" else make_sac_nets())
    if kind == "td3":
        kwargs.setdefault("action_spec", action_spec())
    cls = FRMTD3Loss if kind == "td3" else FRMSACLoss
    torch.manual_seed(0)
    return cls(copy.deepcopy(actor), copy.deepcopy(critic), **kwargs)


def parent(kind, nets=None):
    actor, critic = nets or (make_td3_nets() if kind == "td3" else make_sac_nets())
    actor, critic = copy.deepcopy(actor), copy.deepcopy(critic)
    torch.manual_seed(0)
    if kind == "td3":
        return TD3Loss(actor, critic, action_spec=action_spec())
    return SACLoss(actor, critic)


class Recorder:
    """Wraps a loss's ``_run_pgd`` and keeps the features and the delta of each call."""

    def __init__(self, loss):
        self.calls = []
        run = loss._run_pgd

        def recorded(objective, features):
            result = run(objective, features)
            self.calls.append((features.detach(), result.delta))
            return result

        loss._run_pgd = recorded


# ------------------------------------------------------------------ settings


@pytest.mark.parametrize("kind", KINDS)
def test_defaults_are_the_papers_worst_case_linf_objectives(kind):
    loss = frm(kind, frm_side="both")
    assert loss.eps == 0.05
    assert loss.pgd_config.norm == "linf"
    assert (loss.critic_objective, loss.actor_objective) == ("worst", "worst")
    assert (loss.critic_beta, loss.actor_beta, loss.kappa) == (1.0, 1.0, 1.0)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(frm_side="left"), r"frm_side must be one of \('none', 'actor', 'critic', 'both'\)"),
        (dict(kappa=1.5), r"kappa must be a number in \[0, 1\], got 1.5"),
        (dict(kappa="1"), r"kappa must be a number in \[0, 1\], got '1'"),
        (dict(kappa=True), r"kappa must be a number in \[0, 1\], got True"),
        (dict(critic_objective="mean"), r"critic_objective must be one of \('worst', 'smooth'\)"),
        (dict(actor_objective="mean"), r"actor_objective must be one of \('worst', 'smooth'\)"),
        (dict(critic_beta="1"), r"critic_beta must be a number >= 0, got '1'"),
        (dict(actor_beta=-1.0), r"actor_beta must be a number >= 0, got -1.0"),
        (dict(actor_beta=float("inf")), r"actor_beta must be finite, got inf"),
        (
            dict(critic_objective="smooth", start="zero"),
            r"^a smooth objective needs start='random': its gradient vanishes at delta = 0, "
            r"so PGD from a zero start never moves\.$",
        ),
        (
            dict(critic_objective="smooth", actor_objective="smooth", kappa=0.5),
            r"^kappa weighs the worst-case objectives and both sides are smooth; set "
            r"critic_beta / actor_beta instead\.$",
        ),
        (
            dict(feature_mask=torch.zeros(OBS_DIM, dtype=torch.bool)),
            r"^feature_mask keeps no feature: FRM could perturb nothing\.$",
        ),
    ],
)
def test_a_bad_setting_raises_a_value_error_that_names_it(kind, kwargs, message):
    kwargs = {"frm_side": "both", "start": "random", **kwargs}
    with pytest.raises(ValueError, match=message):
        frm(kind, **kwargs)


@pytest.mark.parametrize("kind", KINDS)
def test_both_smooth_sides_at_kappa_one_are_accepted(kind):
    loss = frm(kind, critic_objective="smooth", actor_objective="smooth", start="random")
    assert loss.kappa == 1.0


@pytest.mark.parametrize("kind", KINDS)
def test_the_ball_and_the_settings_reach_the_pgd_config(kind):
    loss = frm(kind, frm_side="both", norm="l2", eps=0.3, step_size=0.1, num_steps=4)
    config = loss.pgd_config
    assert (config.norm, config.eps, config.step_size, config.num_steps) == ("l2", 0.3, 0.1, 4)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(
    "num_steps, start, active", [(1, "zero", True), (0, "random", True), (0, "zero", False)]
)
def test_a_side_is_active_when_pgd_can_move(kind, num_steps, start, active):
    # One PGD step from zero already perturbs; a random start perturbs with no step at all.
    loss = frm(kind, frm_side="critic", num_steps=num_steps, start=start)
    out = loss(make_batch())
    assert ("frm_gap_qvalue" in out.keys()) is active
    assert ("frm_gap_qvalue" in loss.out_keys) is (active and kind == "td3")  # TD3Loss's rule


def test_a_state_without_a_step_size_keeps_the_current_one():
    loss = frm("td3", frm_side="critic", step_size=0.02)
    loss.set_extra_state({"eps": 0.1})
    assert (loss.eps, loss.step_size) == (0.1, 0.02)


def test_the_feature_mask_is_not_saved_in_the_state_dict():
    # The mask is configuration: a masked and an unmasked loss load each other's checkpoints.
    mask = torch.ones(OBS_DIM, dtype=torch.bool)
    masked = frm("td3", frm_side="critic", feature_mask=mask)
    plain = frm("td3", frm_side="critic")
    assert set(masked.state_dict()) == set(plain.state_dict())
    plain.load_state_dict(masked.state_dict())


# ------------------------------------------------------------------ the feature entry


class CatMLP(nn.Module):
    """An MLP on the concatenation of its inputs, then ``head``."""

    def __init__(self, in_features: int, out_features: int, head: nn.Module) -> None:
        super().__init__()
        self.mlp = MLP(in_features=in_features, out_features=out_features, num_cells=[8])
        self.head = head

    def forward(self, *inputs):
        return self.head(self.mlp(torch.cat(inputs, -1)))


def test_the_feature_is_the_one_key_besides_the_action_both_networks_read():
    # The actor also reads a goal and the previous action: neither is the feature.
    net = CatMLP(OBS_DIM + 1 + ACT_DIM, ACT_DIM, nn.Tanh())
    actor = Actor(net, in_keys=["observation", "goal", "action"], spec=action_spec())
    critic = ValueOperator(CriticNet(), in_keys=["observation", "action"])
    loss = FRMTD3Loss(actor, critic, action_spec=action_spec(), frm_side="critic")
    assert loss.tensor_keys.feature == "observation"


@pytest.mark.parametrize("kind", KINDS)
def test_an_explicit_feature_key_picks_among_shared_keys(kind):
    # Both networks read the observation and a goal: inference refuses, feature_key decides.
    critic = ValueOperator(
        CatMLP(OBS_DIM + 1 + ACT_DIM, 1, nn.Identity()), in_keys=["observation", "goal", "action"]
    )
    if kind == "td3":
        net = CatMLP(OBS_DIM + 1, ACT_DIM, nn.Tanh())
        actor = Actor(net, in_keys=["observation", "goal"], spec=action_spec())
    else:
        net = CatMLP(OBS_DIM + 1, 2 * ACT_DIM, NormalParamExtractor())
        module = TensorDictModule(net, in_keys=["observation", "goal"], out_keys=["loc", "scale"])
        actor = ProbabilisticActor(
            module, in_keys=["loc", "scale"], spec=action_spec(), distribution_class=TanhNormal
        )
    with pytest.raises(ValueError, match=r"share the input keys \['observation', 'goal'\]"):
        frm(kind, nets=(actor, critic), frm_side="critic")
    loss = frm(kind, nets=(actor, critic), frm_side="critic", feature_key="goal")
    assert loss.tensor_keys.feature == "goal"


def test_without_a_shared_key_the_feature_must_be_named():
    actor, _ = make_td3_nets()
    critic = ValueOperator(CriticNet(), in_keys=["state", "action"])
    with pytest.raises(ValueError, match=r"^Cannot infer the feature entry: the actor and the"):
        FRMTD3Loss(actor, critic, action_spec=action_spec())


# ------------------------------------------------------------------ the encoder


def encoded_nets():
    encoder = TensorDictModule(nn.Linear(OBS_DIM, 4), in_keys=["observation"], out_keys=["hidden"])
    body = nn.Sequential(MLP(in_features=4, out_features=ACT_DIM, num_cells=[8]), nn.Tanh())
    actor = Actor(body, in_keys=["hidden"], spec=action_spec())
    critic = ValueOperator(CriticNet(4, hidden=8), in_keys=["hidden", "action"])
    return encoder, actor, critic


def test_with_an_encoder_the_loss_reads_its_inputs_not_the_features():
    encoder, actor, critic = encoded_nets()
    loss = FRMTD3Loss(actor, critic, action_spec=action_spec(), encoder=encoder)
    keys = loss.in_keys
    assert "observation" in keys and ("next", "observation") in keys
    assert "hidden" not in keys and ("next", "hidden") not in keys
    assert "action" in keys and ("next", "reward") in keys


def test_the_td_target_reads_the_target_encoder():
    # Moving the online encoder leaves the TD target alone until the target network follows.
    encoder, actor, critic = encoded_nets()
    torch.manual_seed(0)
    loss = FRMTD3Loss(actor, critic, action_spec=action_spec(), encoder=encoder, frm_side="critic")
    batch = make_batch()
    torch.manual_seed(0)
    _, before = loss.value_loss(batch.clone())
    with torch.no_grad():
        for param in loss.encoder_network_params.values(True, True):
            param.add_(1.0)
    torch.manual_seed(0)
    _, after = loss.value_loss(batch.clone())
    torch.testing.assert_close(after["target_value"], before["target_value"])
    assert not torch.allclose(after["pred_value"], before["pred_value"])


def test_an_encoder_feature_key_must_match_the_encoder_output():
    encoder, actor, critic = encoded_nets()
    loss = FRMTD3Loss(
        actor, critic, action_spec=action_spec(), encoder=encoder, feature_key="hidden"
    )
    assert loss.tensor_keys.feature == "hidden"
    with pytest.raises(ValueError, match=r"^feature_key='h' differs from the encoder output"):
        FRMTD3Loss(actor, critic, action_spec=action_spec(), encoder=encoder, feature_key="h")


@pytest.mark.parametrize("reader", ["actor", "critic"])
def test_both_networks_must_read_the_encoder_output(reader):
    encoder, actor, critic = encoded_nets()
    if reader == "actor":
        actor = make_td3_nets()[0]
    else:
        critic = make_td3_nets()[1]
    with pytest.raises(ValueError, match=rf"^the {reader} does not read the encoder output"):
        FRMTD3Loss(actor, critic, action_spec=action_spec(), encoder=encoder)


def test_the_encoder_writes_one_entry():
    _, actor, critic = encoded_nets()
    two = TensorDictModule(
        nn.Linear(OBS_DIM, 4), in_keys=["observation"], out_keys=["hidden", "other"]
    )
    with pytest.raises(ValueError, match=r"^the encoder must write exactly one feature entry"):
        FRMTD3Loss(actor, critic, action_spec=action_spec(), encoder=two)


# ------------------------------------------------------------------ random numbers


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("side", ["critic", "actor", "both"])
def test_a_random_start_draws_from_the_global_stream(kind, side):
    # The start is drawn from the global RNG (the stream torch.compile traces): a seeded call
    # repeats exactly, and it moves the stream past where the parent loss leaves it.
    loss, reference = frm(kind, frm_side=side, start="random"), parent(kind)
    batch = make_batch()
    outputs, states = [], []
    for module in (loss, loss, reference):
        torch.manual_seed(7)
        outputs.append(module(batch.clone()))
        states.append(torch.get_rng_state())
    assert torch.equal(states[0], states[1]) and not torch.equal(states[0], states[2])
    for key in ("loss_actor", "loss_qvalue"):
        assert torch.equal(outputs[0][key], outputs[1][key])


def test_random_starts_differ_between_global_seeds():
    # The start comes from the global stream: 40 seeds give 40 different starts.
    starts = set()
    for seed in range(40):
        loss = frm("td3", frm_side="critic", start="random", num_steps=0)
        recorder = Recorder(loss)
        torch.manual_seed(seed)
        loss(make_batch(batch=2))
        starts.add(tuple(recorder.calls[-1][1].flatten().tolist()))
    assert len(starts) == 40


def test_zero_steps_from_a_random_start_is_uniform_noise_in_the_ball():
    # noise training (recipes/robust/noise_l2loss.yaml): both sides read f + U(-eps, eps)
    loss = frm("td3", frm_side="both", start="random", num_steps=0, eps=0.05)
    recorder = Recorder(loss)
    torch.manual_seed(1)
    loss(make_batch(batch=512))
    assert len(recorder.calls) == 2  # the critic's and the actor's
    for _, delta in recorder.calls:
        assert delta.abs().max() <= 0.05
        assert delta.mean().abs() < 0.002
        assert delta.std().item() == pytest.approx(0.05 / 3**0.5, rel=0.02)
    assert not torch.equal(recorder.calls[0][1], recorder.calls[1][1])  # drawn per side


# ------------------------------------------------------------------ diagnostics and shapes

SIDES = {
    "critic worst": dict(frm_side="critic"),
    "critic smooth": dict(frm_side="critic", critic_objective="smooth", critic_beta=1e3),
    "actor worst": dict(frm_side="actor"),
    "actor smooth": dict(frm_side="actor", actor_objective="smooth", actor_beta=1e3),
}
KEYS = {
    "critic": ("frm_gap_qvalue", "frm_delta_linf_qvalue", "loss_qvalue"),
    "actor": ("frm_gap_actor", "frm_delta_linf_actor", "loss_actor"),
}


def seeded(loss, td):
    torch.manual_seed(0)
    return loss(td.clone())


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("side", SIDES)
def test_diagnostics_are_per_sample_means_under_weights_masks_and_sums(kind, side):
    # An l2 ball makes max|delta| differ from sample to sample. The gap follows the loss
    # (weighted, masked); max|delta| is the plain mean of the kept samples whatever the
    # reduction, so it stays on the eps scale with reduction="sum".
    gap_key, delta_key, _ = KEYS[side.split()[0]]
    kwargs = dict(start="random", step_size=0.04, norm="l2", eps=0.2, **SIDES[side])
    batch = make_batch()
    per_sample = seeded(frm(kind, reduction="none", **kwargs), batch)
    assert per_sample[delta_key].shape == (64,)
    assert per_sample[delta_key].std() > 1e-3
    keep = torch.zeros(64, dtype=torch.bool)
    keep[:8] = True
    weighted, masked = batch.clone(), batch.clone()
    weighted["priority_weight"] = keep * 8.0
    masked["collector", "mask"] = keep
    gap = per_sample[gap_key].reshape(-1, 64).sum(0)
    delta = per_sample[delta_key]
    for inputs, expected_delta in ((weighted, delta.mean()), (masked, delta[:8].mean())):
        out = seeded(frm(kind, **kwargs), inputs)
        torch.testing.assert_close(out[gap_key], gap[:8].mean(), rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(out[delta_key], expected_delta, rtol=1e-5, atol=1e-6)
    summed = seeded(frm(kind, reduction="sum", **kwargs), batch)
    torch.testing.assert_close(summed[delta_key], delta.mean(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(summed[gap_key], gap.sum(), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("side", SIDES)
def test_a_two_dimensional_batch_gives_the_flat_batchs_values(kind, side):
    # TorchRL losses take any batch shape (e.g. [envs, time]): every per-sample term must
    # reduce over the feature / action dimension only.
    kwargs = dict(start="random", reduction="none", **SIDES[side])
    batch = make_batch()
    flat = seeded(frm(kind, **kwargs), batch)
    grid = seeded(frm(kind, **kwargs), batch.reshape(8, 8))
    for key in KEYS[side.split()[0]]:
        assert grid[key].shape[-2:] == (8, 8), key
        torch.testing.assert_close(grid[key].reshape(flat[key].shape), flat[key], msg=key)


@pytest.mark.parametrize("kind", KINDS)
def test_the_gap_at_kappa_one_is_the_adversarial_minus_the_clean_loss(kind):
    # With a random start the clean loss is not PGD's first value: it is the loss at delta = 0.
    batch = make_batch()
    out = seeded(frm(kind, frm_side="critic", start="random"), batch)
    clean = seeded(frm(kind, frm_side="none"), batch)
    torch.testing.assert_close(
        out["frm_gap_qvalue"], out["loss_qvalue"] - clean["loss_qvalue"], rtol=1e-5, atol=1e-6
    )


PENALTIES = {  # side: (gap key, keys the network reads, params, network value, per-sample penalty)
    "critic": (
        "frm_gap_qvalue",
        ("observation", "action"),
        "qvalue_network_params",
        "_qvalues",
        lambda moved, clean: (moved - clean).pow(2).mean(0),  # mean over the Q heads
    ),
    "actor": (
        "frm_gap_actor",
        ("observation",),
        "actor_network_params",
        "_mean_action",
        lambda moved, clean: (moved - clean).pow(2).sum(-1),  # squared l2 over the action
    ),
}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("side", PENALTIES)
def test_the_smooth_penalty_is_taken_at_the_delta_pgd_found(kind, side):
    gap_key, keys, params_name, network, penalty = PENALTIES[side]
    smooth = {f"{side}_objective": "smooth", f"{side}_beta": 2.0, "eps": 0.5, "step_size": 0.2}
    loss = frm(kind, frm_side=side, start="random", **smooth)
    recorder = Recorder(loss)
    batch = make_batch()
    out = seeded(loss, batch)
    features, delta = recorder.calls[-1]
    base = batch.select(*keys)
    params = getattr(loss, params_name)
    value = getattr(loss, network)
    with torch.no_grad():
        clean = value(base, features, params)
        moved = value(base, features + delta, params)
        mirrored = value(base, features - delta, params)
    expected = 2.0 * penalty(moved, clean).mean()
    torch.testing.assert_close(out[gap_key], expected, rtol=1e-5, atol=0)
    # the network is not symmetric about f: per sample, -delta gives another penalty
    assert not torch.allclose(penalty(mirrored, clean), penalty(moved, clean), rtol=0.01)


def test_td3_critic_metadata_is_td3losss_for_the_adversarial_q():
    # A saturated target policy: the noisy target action leaves [-1, 1] and must be clipped.
    nets = make_td3_nets()
    with torch.no_grad():
        nets[0].module[0][-1].weight.mul_(50.0)
    loss, reference = frm("td3", nets=nets, frm_side="critic"), parent("td3", nets=nets)
    batch = make_batch()
    torch.manual_seed(0)
    _, metadata = loss.value_loss(batch.clone())
    torch.manual_seed(0)
    _, expected = reference.value_loss(batch.clone())
    torch.testing.assert_close(metadata["next_state_value"], expected["next_state_value"])
    torch.testing.assert_close(
        metadata["td_error"], (metadata["pred_value"] - metadata["target_value"]).pow(2)
    )


ENTRY = {  # the loss method of each side, on FRM and on the parent
    ("td3", "critic"): "value_loss",
    ("td3", "actor"): "actor_loss",
    ("sac", "critic"): "qvalue_v2_loss",
    ("sac", "actor"): "actor_loss",
}


@pytest.mark.parametrize("kind, side", list(ENTRY))
def test_one_sign_step_ascends_the_parent_losss_gradient(kind, side):
    # The worst-case objectives are TorchRL's own losses as functions of the feature: one PGD
    # step of size eps moves each feature by eps * sign(d loss / d feature), the gradient taken
    # through the parent loss with the same target noise (TD3) and reparameterisation noise (SAC).
    loss = frm(kind, frm_side=side, eps=0.1, step_size=0.1, num_steps=1)
    recorder = Recorder(loss)
    batch = make_batch()
    torch.manual_seed(3)
    getattr(loss, ENTRY[kind, side])(batch.clone())
    _, delta = recorder.calls[-1]
    reference = parent(kind)
    inputs = batch.clone()
    observation = inputs["observation"].requires_grad_(True)
    torch.manual_seed(3)
    value, _ = getattr(reference, ENTRY[kind, side])(inputs)
    (grad,) = torch.autograd.grad(value, observation)
    clear = grad.abs() > 1e-6 * grad.abs().max()
    assert clear.float().mean() > 0.9
    torch.testing.assert_close(delta[clear], 0.1 * grad[clear].sign())


def test_a_non_finite_feature_gives_a_non_finite_loss_without_a_check():
    # No finiteness check on the training path (it would read a value back every update): a NaN
    # observation propagates to the loss, as it does through TD3Loss.
    batch = make_batch()
    batch["observation"][0, 0] = float("nan")
    out = frm("td3", frm_side="both")(batch)
    assert out["loss_qvalue"].isnan() and out["loss_actor"].isnan()
