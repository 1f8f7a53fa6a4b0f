import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import Actor, ValueOperator
from torchrl.objectives import SoftUpdate, TD3Loss

from torchrl_frm import FRMTD3Loss

from conftest import ACT_DIM, OBS_DIM, action_spec, make_batch, make_td3_nets

SHARED = [
    "loss_actor",
    "loss_qvalue",
    "pred_value",
    "state_action_value_actor",
    "next_state_value",
    "target_value",
]


def build(cls=FRMTD3Loss, nets=None, seed=0, **kwargs):
    actor, critic = nets if nets is not None else make_td3_nets()
    torch.manual_seed(seed)  # the Q-ensemble copies are resampled at construction
    loss = cls(actor, critic, action_spec=action_spec(), **kwargs)
    loss.make_value_estimator(gamma=0.99)
    SoftUpdate(loss, tau=0.005)
    return loss


def run(loss, batch, seed=5):
    torch.manual_seed(seed)
    return loss(batch.clone())


@pytest.mark.parametrize(
    "frm", [dict(frm_side="none"), dict(eps=0.0), dict(eps=1e-30), dict(num_steps=0)]
)
def test_matches_td3loss_exactly_when_perturbation_vanishes(batch, frm):
    # eps=1e-30 runs the whole FRM path, but f + delta == f in float32.
    nets = make_td3_nets()
    plain, frm_loss = build(TD3Loss, nets), build(FRMTD3Loss, nets, **frm)
    out_plain, out_frm = run(plain, batch), run(frm_loss, batch)
    for key in SHARED:
        assert torch.equal(out_plain[key], out_frm[key]), key
    if frm.get("eps") == 1e-30:
        assert "frm_gap_actor" in out_frm.keys() and "frm_gap_qvalue" in out_frm.keys()
        # f + delta == f, but in a fresh tensor: MKL may round a matmul on it differently
        # (alignment-dependent kernels, seen on AVX-512), so the gaps are 0 up to float32 ulps.
        for side in ("qvalue", "actor"):
            scale = out_frm[f"loss_{side}"].abs().clamp_min(1.0)
            assert out_frm[f"frm_gap_{side}"].abs() <= 1e-6 * scale, side
    else:
        assert not any(k.startswith("frm_") for k in out_frm.keys())


def test_adversarial_losses_exceed_clean_on_average():
    nets = make_td3_nets()
    gaps_q, gaps_a = [], []
    for seed in range(5):
        out = run(build(nets=nets, loss_function="l2"), make_batch(seed=seed))
        gaps_q.append(out["frm_gap_qvalue"])
        gaps_a.append(out["frm_gap_actor"])
        assert out["frm_delta_linf_qvalue"] == pytest.approx(0.03)
    assert torch.stack(gaps_q).mean() > 0 and torch.stack(gaps_a).mean() > 0


def _linear_nets(w_obs, w_act, actor_weight):
    actor_lin = nn.Linear(OBS_DIM, ACT_DIM, bias=False)
    actor_lin.weight.data.copy_(actor_weight)
    actor = Actor(actor_lin, in_keys=["observation"], spec=action_spec())

    class LinearQ(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(OBS_DIM + ACT_DIM, 1)
            self.lin.weight.data.copy_(torch.cat([w_obs, w_act])[None])
            self.lin.bias.data.fill_(0.3)

        def forward(self, observation, action):
            return self.lin(torch.cat([observation, action], -1))

    return actor, ValueOperator(LinearQ(), in_keys=["observation", "action"])


def test_linear_actor_and_critic_closed_form(batch):
    torch.manual_seed(0)
    w_obs, w_act = torch.randn(OBS_DIM), torch.randn(ACT_DIM)
    W = 0.05 * torch.randn(ACT_DIM, OBS_DIM)  # small: actions stay inside the bounds
    nets = _linear_nets(w_obs, w_act, W)
    eps = 0.05
    loss = build(nets=nets, num_qvalue_nets=1, loss_function="l2", eps=eps)
    plain = build(TD3Loss, nets=nets, num_qvalue_nets=1, loss_function="l2")
    for module in (loss, plain):  # the ensemble copy was resampled: make it linear again
        for params in (module.qvalue_network_params, module.target_qvalue_network_params):
            params["module", "lin", "weight"].data.copy_(torch.cat([w_obs, w_act])[None, None])
            params["module", "lin", "bias"].data.fill_(0.3)
    out = run(loss, batch)
    step = min(3 * 0.01, eps)
    # actor: -Q(f+d, W(f+d)) is linear in d with slope -(w_obs + W^T w_act)
    slope = w_obs + W.T @ w_act
    torch.testing.assert_close(out["frm_gap_actor"], step * slope.abs().sum(), rtol=1e-5, atol=1e-6)
    # critic: the residual |Q - y| grows by step * ||w_obs||_1 in every sample
    plain = run(plain, batch)
    residual = (plain["pred_value"][0] - plain["target_value"]).abs()
    expected = (residual + step * w_obs.abs().sum()).pow(2).mean()
    torch.testing.assert_close(out["loss_qvalue"], expected, rtol=1e-5, atol=1e-6)


def test_critic_side_fits_between_mean_and_median_of_skewed_targets():
    # Terminal targets y = r: nine 1s and one -9 (mean 0, median 1), a "rare crash". At f = 0
    # a linear critic Q = c + w.f + u.a has |dQ/df|_1 = |w|_1 everywhere, so the worst case in
    # the ball is |c - y| + L with L = 3 steps * 0.01 * |w|_1, and the loss mean((|c - y| + L)^2)
    # is stationary where mean(c - y) = -L mean(sign(c - y)): c* = 0.8 L, above the mean target
    # (plain TD3's fixed point, 0) towards the median. With PGD the other way it would be -0.8 L.
    n = 10
    w_obs = torch.full((OBS_DIM,), 0.5)
    nets = _linear_nets(w_obs, torch.zeros(ACT_DIM), torch.zeros(ACT_DIM, OBS_DIM))
    batch = make_batch(batch=n)
    batch["observation"] = torch.zeros(n, OBS_DIM)
    batch["next", "reward"] = torch.tensor([1.0] * 9 + [-9.0])[:, None]
    batch["next", "done"] = batch["next", "terminated"] = torch.ones(n, 1, dtype=torch.bool)
    L = 0.03 * w_obs.abs().sum().item()
    for cls, kwargs, fixed_point in (
        (TD3Loss, {}, 0.0),
        (FRMTD3Loss, {"frm_side": "critic"}, 0.8 * L),
    ):
        loss = build(cls, nets=nets, num_qvalue_nets=1, loss_function="l2", **kwargs)
        weight = loss.qvalue_network_params["module", "lin", "weight"]
        weight.data.copy_(torch.cat([w_obs, torch.zeros(ACT_DIM)])[None, None])
        bias = loss.qvalue_network_params["module", "lin", "bias"]
        for c, slope in ((fixed_point, 0.0), (fixed_point - 0.1, -0.2), (fixed_point + 0.1, 0.2)):
            bias.data.fill_(c)
            loss.zero_grad()
            loss.value_loss(batch.clone())[0].backward()
            # d/dc mean((|c - y| + L)^2) = 2 mean(c - y + L sign(c - y)): linear near c*
            torch.testing.assert_close(bias.grad.sum(), torch.tensor(slope), atol=1e-4, rtol=0)


def test_critic_side_bias_is_amplified_by_the_bootstrap():
    # One recurring state (f = 0): reward 1 and back with probability 1 - p, a crash (-9,
    # terminal) with p. TD3's fixed point is V = ((1 - p) - 9 p) / (1 - gamma (1 - p)). With the
    # critic side each step adds L (1 - 2 p) (the sign term, Q being below every non-crash target
    # and above the crash's), and the bootstrap sums it: c* = V + L (1 - 2 p) / (1 - gamma (1 - p)),
    # about 49 L here.
    n, p, gamma = 100, 0.01, 0.99
    w_obs = torch.full((OBS_DIM,), 0.5)
    nets = _linear_nets(w_obs, torch.zeros(ACT_DIM), torch.zeros(ACT_DIM, OBS_DIM))
    batch = make_batch(batch=n)
    batch["observation"] = torch.zeros(n, OBS_DIM)
    batch["next", "observation"] = torch.zeros(n, OBS_DIM)
    crash = torch.arange(n)[:, None] < n * p
    batch["next", "reward"] = torch.where(crash, -9.0, 1.0)
    batch["next", "done"] = batch["next", "terminated"] = crash
    L = 0.03 * w_obs.abs().sum().item()
    value = ((1 - p) - 9 * p) / (1 - gamma * (1 - p))
    for cls, kwargs, fixed_point in (
        (TD3Loss, {}, value),
        (FRMTD3Loss, {"frm_side": "critic"}, value + L * (1 - 2 * p) / (1 - gamma * (1 - p))),
    ):
        loss = build(cls, nets=nets, num_qvalue_nets=1, loss_function="l2", **kwargs)
        for params in (loss.qvalue_network_params, loss.target_qvalue_network_params):
            weight = torch.cat([w_obs, torch.zeros(ACT_DIM)])
            params["module", "lin", "weight"].data.copy_(weight[None, None])
            params["module", "lin", "bias"].data.fill_(
                fixed_point
            )  # target = online: a TD fixed point
        loss.zero_grad()
        loss.value_loss(batch.clone())[0].backward()
        grad = loss.qvalue_network_params["module", "lin", "bias"].grad.sum()
        torch.testing.assert_close(grad, torch.tensor(0.0), atol=2e-4, rtol=0)


def _grad_owners(loss, name):
    actor = [
        p.grad is not None and p.grad.abs().sum() > 0
        for p in loss.actor_network_params.values(True, True)
    ]
    critic = [
        p.grad is not None and p.grad.abs().sum() > 0
        for p in loss.qvalue_network_params.values(True, True)
    ]
    return any(actor), any(critic)


@pytest.mark.parametrize("side", ["actor", "critic", "both"])
def test_gradients_reach_the_right_parameters(batch, side):
    loss = build(frm_side=side)
    out = run(loss, batch)
    params = list(loss.parameters())
    assert all(p.grad is None for p in params)  # PGD left no gradient behind
    out["loss_actor"].backward()
    assert _grad_owners(loss, "actor") == (True, False)
    loss.zero_grad(set_to_none=True)
    out["loss_qvalue"].backward()
    assert _grad_owners(loss, "critic") == (False, True)


def test_critic_side_target_is_td3loss_target_from_the_same_draw(batch):
    # The Pendulum check (docs/library.md): the adversarial critic regresses onto the clean TD3
    # target, drawn as TD3Loss draws it, and the RNG ends where TD3Loss leaves it.
    nets = make_td3_nets()
    plain, frm = build(TD3Loss, nets), build(FRMTD3Loss, nets, frm_side="critic", eps=0.1)
    torch.manual_seed(7)
    _, meta_plain = plain.value_loss(batch.clone())
    state_plain = torch.get_rng_state()
    torch.manual_seed(7)
    _, meta_frm = frm.value_loss(batch.clone())
    assert torch.equal(torch.get_rng_state(), state_plain)
    assert torch.equal(meta_frm["target_value"], meta_plain["target_value"])
    assert torch.equal(meta_frm["next_state_value"], meta_plain["next_state_value"])
    assert not torch.equal(meta_frm["pred_value"], meta_plain["pred_value"])


def test_actor_side_perturbation_lowers_q_of_every_sample(batch):
    loss = build(frm_side="actor", eps=0.05)
    features = batch["observation"]
    clean = loss._frozen_actor_loss(batch, features)
    result = loss._run_pgd(lambda f: loss._frozen_actor_loss(batch, f), features)
    adversarial = loss._frozen_actor_loss(batch, features + result.delta)
    # the objective is -Q_0(f, pi(f)): PGD raises it, i.e. lowers Q, sample by sample
    assert (adversarial > clean).float().mean() > 0.95
    assert result.delta.abs().max() <= 0.05 + 1e-7


@pytest.mark.parametrize("side", ["actor", "critic", "both"])
def test_no_gradient_reaches_target_networks(batch, side):
    loss = build(frm_side=side)
    out = run(loss, batch)
    (out["loss_actor"] + out["loss_qvalue"]).backward()
    for name in ("target_actor_network_params", "target_qvalue_network_params"):
        assert all(p.grad is None for p in getattr(loss, name).values(True, True)), name


def test_separate_entry_points_for_two_optimizers(batch):
    loss = build()
    actor_opt = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-3)
    critic_opt = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=1e-3)
    value, value_meta = loss.value_loss(batch.clone())
    value.backward()
    critic_opt.step()
    actor, actor_meta = loss.actor_loss(batch.clone())
    actor.backward()
    actor_opt.step()
    assert "frm_gap_qvalue" in value_meta and "frm_gap_actor" in actor_meta
    assert value.shape == actor.shape == torch.Size([])


def test_kappa_mixes_clean_and_adversarial(batch):
    nets = make_td3_nets()
    outs = {k: run(build(nets=nets, kappa=k), batch) for k in (0.0, 0.5, 1.0)}
    plain = run(build(TD3Loss, nets), batch)
    for key in ("loss_actor", "loss_qvalue"):
        torch.testing.assert_close(outs[0.0][key], plain[key])
        torch.testing.assert_close(outs[0.5][key], (outs[0.0][key] + outs[1.0][key]) / 2)
    torch.testing.assert_close(
        outs[1.0]["loss_qvalue"] - plain["loss_qvalue"], outs[0.5]["frm_gap_qvalue"]
    )


def test_eps_schedule_and_state_dict(batch):
    loss = build(step_size=0.02)
    loss.eps = 0.01
    out = run(loss, batch)
    assert out["frm_delta_linf_actor"] == pytest.approx(0.01)
    other = build()
    other.load_state_dict(loss.state_dict())
    assert other.eps == 0.01 and other.step_size == 0.02
    assert run(other, batch)["frm_delta_linf_actor"] == pytest.approx(0.01)  # the PGD reads it
    with pytest.raises(ValueError, match="eps"):
        loss.eps = -1.0


def test_step_size_schedule_moves_delta_and_survives_state_dict(batch):
    loss = build(eps=0.1)  # 3 steps of 0.01 reach 0.03, not the ball's 0.1
    assert run(loss, batch)["frm_delta_linf_qvalue"] == pytest.approx(0.03)
    loss.step_size = 0.02
    assert run(loss, batch)["frm_delta_linf_qvalue"] == pytest.approx(0.06)
    other = build()
    other.load_state_dict(loss.state_dict())
    assert other.step_size == 0.02 and other.eps == 0.1
    with pytest.raises(ValueError, match="step_size"):
        loss.step_size = 0.0


def test_reduction_none_keeps_per_sample_diagnostics(batch):
    out = run(build(reduction="none"), batch)
    assert out["loss_qvalue"].shape == out["frm_gap_qvalue"].shape == (batch.shape[0],)
    assert out["frm_delta_linf_actor"].shape == (batch.shape[0],)


def test_feature_key_inferred_and_renamable():
    nets = make_td3_nets(obs_key="obs")
    loss = build(nets=nets)
    assert loss.tensor_keys.feature == "obs"
    out = run(loss, make_batch(obs_key="obs"))
    assert out["frm_gap_qvalue"] > 0


def test_set_keys_reaches_value_estimator(batch):
    loss = build()
    loss.set_keys(reward="r")
    assert loss.value_estimator.tensor_keys.reward == "r"
    renamed = batch.clone()
    renamed["next", "r"] = renamed["next"].pop("reward")
    assert torch.isfinite(run(loss, renamed)["loss_qvalue"])
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(observation_key="x")


def test_ambiguous_feature_key_raises():
    actor = Actor(nn.Linear(2 * OBS_DIM, ACT_DIM), in_keys=["a", "b"], spec=action_spec())

    class Q(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(2 * OBS_DIM + ACT_DIM, 1)

        def forward(self, a, b, action):
            return self.lin(torch.cat([a, b, action], -1))

    critic = ValueOperator(Q(), in_keys=["a", "b", "action"])
    with pytest.raises(ValueError, match="feature_key"):
        FRMTD3Loss(actor, critic, action_spec=action_spec())
    loss = FRMTD3Loss(actor, critic, action_spec=action_spec(), feature_key="b")
    assert loss.tensor_keys.feature == "b"


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(frm_side="left"), "frm_side"),
        (dict(kappa=1.5), "kappa"),
        (dict(eps=-0.1), "eps"),
        (dict(step_size=0), "step_size"),
        (dict(num_steps=-1), "num_steps"),
    ],
)
def test_bad_settings_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        build(**kwargs)


def test_encoder_trained_by_critic_loss_only():
    torch.manual_seed(0)
    encoder = TensorDictModule(nn.Linear(OBS_DIM, 4), in_keys=["observation"], out_keys=["hidden"])
    actor = Actor(
        nn.Sequential(nn.Linear(4, ACT_DIM), nn.Tanh()), in_keys=["hidden"], spec=action_spec()
    )

    class Q(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(4 + ACT_DIM, 1)

        def forward(self, hidden, action):
            return self.lin(torch.cat([hidden, action], -1))

    critic = ValueOperator(Q(), in_keys=["hidden", "action"])
    loss = build(nets=(actor, critic), encoder=encoder)
    assert loss.tensor_keys.feature == "hidden"
    assert "observation" in loss.in_keys and "hidden" not in loss.in_keys
    batch = make_batch()
    out = run(loss, batch)
    enc = list(loss.encoder_network_params.values(True, True))
    out["loss_actor"].backward()
    assert all(p.grad is None for p in enc)
    assert any(p.grad is not None for p in loss.actor_network_params.values(True, True))
    out["loss_qvalue"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in enc)
    assert "hidden" not in batch.keys()
    target = [p.clone() for p in loss.target_encoder_network_params.values(True, True)]
    with torch.no_grad():
        for p in enc:
            p.add_(1.0)
    updater = SoftUpdate(loss, tau=0.5)
    updater.step()
    moved = [p for p in loss.target_encoder_network_params.values(True, True)]
    assert all(not torch.equal(a, b) for a, b in zip(target, moved, strict=True))


def test_encoder_output_must_be_read_by_both_networks():
    encoder = TensorDictModule(nn.Linear(OBS_DIM, 4), in_keys=["observation"], out_keys=["hidden"])
    actor, critic = make_td3_nets()
    with pytest.raises(ValueError, match="does not read the encoder output"):
        build(nets=(actor, critic), encoder=encoder)


def test_keyword_tensor_call():
    loss = build()
    loss.select_out_keys("loss_actor", "loss_qvalue")
    b = make_batch()
    la, lq = loss(
        observation=b["observation"],
        action=b["action"],
        next_observation=b["next", "observation"],
        next_reward=b["next", "reward"],
        next_done=b["next", "done"],
        next_terminated=b["next", "terminated"],
    )
    assert la.shape == lq.shape == torch.Size([])


def test_batch_dims_beyond_one():
    loss = build()
    b = make_batch(batch=24).reshape(4, 6)
    assert isinstance(b, TensorDict)
    out = run(loss, b)
    assert torch.isfinite(out["loss_qvalue"]) and out["frm_gap_qvalue"] > 0


# ------------------------------------------------ options beyond the paper (linear closed forms)
def _linear_loss(w_obs, w_act, actor_weight, cls=FRMTD3Loss, **kwargs):
    """A one-head loss whose critic (and target critic) is Q = w_obs.f + w_act.a + 0.3."""
    nets = _linear_nets(w_obs, w_act, actor_weight)
    kwargs.setdefault("loss_function", "l2")
    loss = build(cls, nets=nets, num_qvalue_nets=1, **kwargs)
    for params in (loss.qvalue_network_params, loss.target_qvalue_network_params):
        params["module", "lin", "weight"].data.copy_(torch.cat([w_obs, w_act])[None, None])
        params["module", "lin", "bias"].data.fill_(0.3)
    return loss


def _linear_setup():
    torch.manual_seed(0)
    w_obs, w_act = torch.randn(OBS_DIM), torch.randn(ACT_DIM)
    return w_obs, w_act, 0.05 * torch.randn(ACT_DIM, OBS_DIM)


MASK = torch.tensor([True, False, True, True, False, True])


def test_all_true_mask_equals_no_mask_exactly(batch):
    nets = make_td3_nets()
    out = run(build(nets=nets), batch)
    masked = run(build(nets=nets, feature_mask=torch.ones(OBS_DIM, dtype=torch.bool)), batch)
    for key in SHARED + ["frm_gap_qvalue", "frm_gap_actor"]:
        assert torch.equal(out[key], masked[key]), key


@pytest.mark.parametrize("norm", ["linf", "l2"])
def test_worst_case_critic_with_mask_and_ball_closed_form(batch, norm):
    # The residual |Q - y| grows by the radius times the dual norm of the kept slope: l1 for the
    # l_inf ball, l2 for the l2 ball (3 steps of 0.01, eps 0.05: the radius reached is 0.03).
    w_obs, w_act, W = _linear_setup()
    loss = _linear_loss(w_obs, w_act, W, frm_side="critic", norm=norm, feature_mask=MASK)
    plain = _linear_loss(w_obs, w_act, W, cls=TD3Loss)
    out, ref = run(loss, batch), run(plain, batch)
    kept = w_obs * MASK
    dual = kept.abs().sum() if norm == "linf" else kept.norm()
    residual = (ref["pred_value"][0] - ref["target_value"]).abs()
    expected = (residual + 0.03 * dual).pow(2).mean()
    torch.testing.assert_close(out["loss_qvalue"], expected, rtol=1e-5, atol=1e-6)


def test_smooth_critic_closed_form_value_and_gradient(batch):
    # Q(f + d) - Q(f) = w.d: the penalty's maximum over the masked l_inf ball is (eps |w_m|_1)^2,
    # reached by sign steps that cross the ball (3 x 0.04 >= 2 x 0.05) from any start. The loss
    # is the clean TD loss plus beta times that, and so is its gradient in w.
    w_obs, w_act, W = _linear_setup()
    eps, beta = 0.05, 2.5
    kwargs = dict(frm_side="critic", critic_objective="smooth", critic_beta=beta, eps=eps)
    loss = _linear_loss(
        w_obs, w_act, W, step_size=0.04, start="random", feature_mask=MASK, **kwargs
    )
    plain = _linear_loss(w_obs, w_act, W, cls=TD3Loss)
    out, ref = run(loss, batch), run(plain, batch)
    kept = w_obs * MASK
    penalty = beta * (eps * kept.abs().sum()) ** 2
    torch.testing.assert_close(out["frm_gap_qvalue"], penalty, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss_qvalue"], ref["loss_qvalue"] + penalty)
    torch.testing.assert_close(out["pred_value"], ref["pred_value"])

    weight = loss.qvalue_network_params["module", "lin", "weight"]
    weight_ref = plain.qvalue_network_params["module", "lin", "weight"]
    for module in (loss, plain):
        module.zero_grad()
    torch.manual_seed(5)
    loss.value_loss(batch.clone())[0].backward()
    torch.manual_seed(5)
    plain.value_loss(batch.clone())[0].backward()
    extra = 2 * beta * eps**2 * kept.abs().sum() * kept.sign()  # d/dw of beta (eps |w_m|_1)^2
    torch.testing.assert_close(
        weight.grad[0, 0], weight_ref.grad[0, 0] + torch.cat([extra, torch.zeros(ACT_DIM)])
    )


def test_smooth_critic_penalty_ignores_a_shift_of_q(batch):
    # the worst-case loss rewards moving Q; the smooth penalty is blind to its level
    w_obs, w_act, W = _linear_setup()
    kwargs = dict(
        frm_side="critic", critic_objective="smooth", step_size=0.04, start="random", norm="l2"
    )
    gaps = []
    for bias in (0.3, 40.0):
        loss = _linear_loss(w_obs, w_act, W, **kwargs)
        loss.qvalue_network_params["module", "lin", "bias"].data.fill_(bias)
        gaps.append(run(loss, batch)["frm_gap_qvalue"])
    torch.testing.assert_close(gaps[0], gaps[1])
    worst = []
    for bias in (0.3, 40.0):
        loss = _linear_loss(w_obs, w_act, W, frm_side="critic")
        loss.qvalue_network_params["module", "lin", "bias"].data.fill_(bias)
        worst.append(run(loss, batch)["frm_gap_qvalue"])
    assert not torch.allclose(worst[0], worst[1])


def test_smooth_actor_closed_form(batch):
    # mu(f) = W f with one non-zero row w: |mu(f + d) - mu(f)|^2 = (w.d)^2, at most (eps |w|_1)^2
    # over the l_inf ball. The actor loss is TD3's clean one plus beta times that.
    w_obs, w_act, _ = _linear_setup()
    W = torch.zeros(ACT_DIM, OBS_DIM)
    W[0] = 0.05 * torch.randn(OBS_DIM)
    eps, beta = 0.05, 3.0
    loss = _linear_loss(
        w_obs,
        w_act,
        W,
        frm_side="actor",
        actor_objective="smooth",
        actor_beta=beta,
        eps=eps,
        step_size=0.04,
        start="random",
    )
    plain = _linear_loss(w_obs, w_act, W, cls=TD3Loss)
    out, ref = run(loss, batch), run(plain, batch)
    penalty = beta * (eps * W[0].abs().sum()) ** 2
    torch.testing.assert_close(out["frm_gap_actor"], penalty, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(out["loss_actor"], ref["loss_actor"] + penalty)
    torch.manual_seed(5)  # the critic stays clean (forward's random start drew from the RNG)
    clean_critic = loss.value_loss(batch.clone())[0]
    torch.manual_seed(5)
    assert torch.equal(clean_critic, plain.value_loss(batch.clone())[0])


def test_smooth_actor_penalty_trains_the_actor_only(batch):
    loss = build(frm_side="actor", actor_objective="smooth", start="random", step_size=0.04)
    loss.zero_grad()
    loss.actor_loss(batch.clone())[0].backward()
    assert any(
        p.grad is not None and p.grad.abs().sum() > 0
        for p in loss.actor_network_params.values(True, True)
    )
    assert all(
        p.grad is None or p.grad.abs().sum() == 0
        for p in loss.qvalue_network_params.values(True, True)
    )


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(critic_objective="smooth"), "needs start='random'"),
        (dict(actor_objective="smooth"), "needs start='random'"),
        (dict(critic_objective="trades", start="random"), "critic_objective must be one of"),
        (
            dict(critic_objective="smooth", actor_objective="smooth", start="random", kappa=0.5),
            "kappa weighs the worst-case",
        ),
        (dict(critic_beta=-1.0), "critic_beta must be a number >= 0"),
        (dict(actor_beta=float("inf")), "actor_beta must be finite"),
        (dict(feature_mask=torch.zeros(OBS_DIM, dtype=torch.bool)), "keeps no feature"),
        (dict(feature_mask=torch.ones(OBS_DIM)), "1-d boolean tensor"),
        (dict(norm="l1"), "norm must be one of"),
    ],
)
def test_bad_robust_options_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        build(**kwargs)


def test_worst_case_smooth_l1_loss_is_a_lasso_on_the_input_gradient(batch):
    # The recipe's TD loss is TorchRL's default smooth_l1 (Huber, beta 1). Where |Q - y| + L > 1
    # it is |Q - y| + L - 1/2, and for a linear critic the worst case adds L = K alpha |w_obs|_1:
    # the critic-side loss is the clean one plus K alpha |w_obs|_1, and its gradient in w_obs is
    # the clean one plus K alpha sign(w_obs), the subgradient of an l1 penalty (a lasso).
    w_obs, w_act, W = _linear_setup()
    batch = batch.clone()
    batch["next", "reward"] = batch["next", "reward"] + 5.0  # every residual beyond Huber's knee
    frm = _linear_loss(w_obs, w_act, W, frm_side="critic", loss_function="smooth_l1")
    plain = _linear_loss(w_obs, w_act, W, cls=TD3Loss, loss_function="smooth_l1")
    out, ref = run(frm, batch), run(plain, batch)
    assert (ref["pred_value"][0] - ref["target_value"]).abs().min() > 1
    L = 0.03 * w_obs.abs().sum()
    torch.testing.assert_close(out["loss_qvalue"], ref["loss_qvalue"] + L)
    grads = []
    for module in (frm, plain):
        module.zero_grad()
        torch.manual_seed(5)
        module.value_loss(batch.clone())[0].backward()
        grads.append(module.qvalue_network_params["module", "lin", "weight"].grad[0, 0, :OBS_DIM])
    torch.testing.assert_close(grads[0], grads[1] + 0.03 * w_obs.sign())
