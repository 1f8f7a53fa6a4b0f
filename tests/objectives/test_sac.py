import pytest
import torch
from torch import nn
from torchrl.modules import ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_frm import FRMSACLoss

from conftest import ACT_DIM, OBS_DIM, make_batch, make_sac_nets

SHARED = ["loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"]


def build(cls=FRMSACLoss, nets=None, seed=0, **kwargs):
    actor, critic = nets if nets is not None else make_sac_nets()
    torch.manual_seed(seed)
    loss = cls(actor, critic, **kwargs)
    loss.make_value_estimator(gamma=0.99)
    SoftUpdate(loss, tau=0.005)
    return loss


def run(loss, batch, seed=5):
    torch.manual_seed(seed)
    td = batch.clone()
    out = loss(td)
    return out, td


@pytest.mark.parametrize("frm", [dict(frm_side="none"), dict(eps=0.0), dict(eps=1e-30)])
def test_matches_sacloss_exactly_when_perturbation_vanishes(batch, frm):
    # eps=1e-30 runs the FRM path (PGD with its one noise draw) while f + delta == f in float32:
    # equality then also proves the final loss draws the same noise as SACLoss.
    nets = make_sac_nets()
    out_plain, td_plain = run(build(SACLoss, nets), batch)
    rng_plain = torch.get_rng_state()
    out_frm, td_frm = run(build(FRMSACLoss, nets, **frm), batch)
    assert torch.equal(rng_plain, torch.get_rng_state())
    for key in SHARED:
        assert torch.equal(out_plain[key], out_frm[key]), key
    assert torch.equal(td_plain["td_error"], td_frm["td_error"])


def test_adversarial_losses_exceed_clean_on_average():
    nets = make_sac_nets()
    gaps_q, gaps_a = [], []
    for seed in range(5):
        out, _ = run(build(nets=nets, loss_function="l2"), make_batch(seed=seed), seed=seed)
        gaps_q.append(out["frm_gap_qvalue"])
        gaps_a.append(out["frm_gap_actor"])
        assert out["frm_delta_linf_actor"] == pytest.approx(0.03)
    assert torch.stack(gaps_q).mean() > 0 and torch.stack(gaps_a).mean() > 0


def test_actor_objective_uses_fixed_noise_and_entropy_term(batch):
    # With the noise fixed, the clean value PGD saw at delta = 0 equals SACLoss's actor loss
    # (alpha * log_prob - min Q) for the same seed: frm_gap_actor = adv - that clean loss.
    nets = make_sac_nets()
    plain, _ = run(build(SACLoss, nets, alpha_init=3.0), batch)
    out, _ = run(build(nets=nets, frm_side="actor", alpha_init=3.0), batch)
    torch.testing.assert_close(out["loss_actor"] - out["frm_gap_actor"], plain["loss_actor"])
    assert out["frm_gap_actor"] > 0


@pytest.mark.parametrize("side", ["actor", "critic", "both"])
def test_gradients_reach_the_right_parameters(batch, side):
    loss = build(frm_side=side)
    out, _ = run(loss, batch)
    assert all(p.grad is None for p in loss.parameters())
    out["loss_actor"].backward()
    actor_grads = [p.grad is not None for p in loss.actor_network_params.values(True, True)]
    critic_grads = [p.grad is not None for p in loss.qvalue_network_params.values(True, True)]
    assert all(actor_grads) and not any(critic_grads)
    loss.zero_grad(set_to_none=True)
    out["loss_qvalue"].backward()
    actor_grads = [p.grad is not None for p in loss.actor_network_params.values(True, True)]
    critic_grads = [p.grad is not None for p in loss.qvalue_network_params.values(True, True)]
    assert not any(actor_grads) and all(critic_grads)


def test_kappa_zero_is_clean_sac(batch):
    nets = make_sac_nets()
    plain, _ = run(build(SACLoss, nets), batch)
    out, _ = run(build(nets=nets, kappa=0.0), batch)
    for key in ("loss_actor", "loss_qvalue"):
        torch.testing.assert_close(out[key], plain[key])


def test_reduction_none_shapes(batch):
    out, _ = run(build(reduction="none", scalar_output_mode="exclude"), batch)
    n = batch.shape[0]
    assert out["loss_qvalue"].shape == out["frm_gap_qvalue"].shape == (n,)
    assert out["frm_delta_linf_actor"].shape == (n,)


def test_random_start_is_reproducible(batch):
    nets = make_sac_nets()
    first, _ = run(build(nets=nets, start="random"), batch)
    second, _ = run(build(nets=nets, start="random"), batch)
    assert torch.equal(first["loss_actor"], second["loss_actor"])
    assert first["frm_delta_linf_qvalue"] <= 0.05


def test_value_network_rejected():
    actor, critic = make_sac_nets()
    with pytest.raises(ValueError, match="v2"):
        FRMSACLoss(actor, critic, value_network=critic)


def test_encoder_trained_by_critic_loss_only():
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torch import nn
    from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator

    from conftest import ACT_DIM, OBS_DIM, CriticNet, action_spec

    torch.manual_seed(0)
    encoder = TensorDictModule(nn.Linear(OBS_DIM, 4), in_keys=["observation"], out_keys=["hidden"])
    body = nn.Sequential(nn.Linear(4, 2 * ACT_DIM), NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(body, in_keys=["hidden"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec(),
        distribution_class=TanhNormal,
        return_log_prob=True,
    )
    critic = ValueOperator(CriticNet(obs_dim=4), in_keys=["hidden", "action"])
    loss = build(nets=(actor, critic), encoder=encoder)
    out, _ = run(loss, make_batch())
    enc = list(loss.encoder_network_params.values(True, True))
    out["loss_actor"].backward()
    assert all(p.grad is None for p in enc)
    out["loss_qvalue"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in enc)
    assert out["frm_gap_qvalue"] > 0


# ------------------------------------------------------------- options beyond the paper
MASK = torch.tensor([True, False, True, True, False, True])


class _LinearQ(nn.Module):
    def __init__(self, weight: torch.Tensor):
        super().__init__()
        self.lin = nn.Linear(weight.numel(), 1)
        self.lin.weight.data.copy_(weight[None])

    def forward(self, observation, action):
        return self.lin(torch.cat([observation, action], -1))


def _sac_with_linear_critic(weight, cls=FRMSACLoss, **kwargs):
    actor, _ = make_sac_nets()
    critic = ValueOperator(_LinearQ(weight), in_keys=["observation", "action"])
    loss = build(cls, nets=(actor, critic), num_qvalue_nets=1, loss_function="l2", **kwargs)
    for params in (loss.qvalue_network_params, loss.target_qvalue_network_params):
        params["module", "lin", "weight"].data.copy_(weight[None, None])
        params["module", "lin", "bias"].data.fill_(0.3)
    return loss


def test_smooth_critic_closed_form(batch):
    # Q(f + d) - Q(f) = w_obs.d: the penalty's maximum over the masked l_inf ball is
    # (eps |w_m|_1)^2, reached when the sign steps cross the ball (3 x 0.04 >= 2 x 0.05).
    torch.manual_seed(0)
    weight = torch.randn(OBS_DIM + ACT_DIM)
    eps, beta = 0.05, 0.7
    loss = _sac_with_linear_critic(
        weight,
        frm_side="critic",
        critic_objective="smooth",
        critic_beta=beta,
        eps=eps,
        step_size=0.04,
        start="random",
        feature_mask=MASK,
    )
    plain = _sac_with_linear_critic(weight, cls=SACLoss)
    out, td = run(loss, batch)
    ref, td_ref = run(plain, batch)
    penalty = beta * (eps * (weight[:OBS_DIM] * MASK).abs().sum()) ** 2
    torch.testing.assert_close(out["frm_gap_qvalue"], penalty, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss_qvalue"], ref["loss_qvalue"] + penalty)
    torch.testing.assert_close(td["td_error"], td_ref["td_error"])  # priorities: the clean Q


def test_smooth_actor_adds_a_bounded_penalty_to_the_clean_actor_loss(batch):
    # beta 0: SACLoss's actor loss bit for bit (same noise). beta > 0: the penalty is linear in
    # beta, positive, and below its first-order bound: tanh is 1-Lipschitz, so
    # |mu(f + d) - mu(f)|^2 <= |J d|^2 with J the Jacobian of the Normal's mean.
    nets = make_sac_nets()
    kwargs = dict(frm_side="actor", actor_objective="smooth", start="random", step_size=0.04)
    ref, _ = run(build(SACLoss, nets), batch)
    zero, _ = run(build(nets=nets, actor_beta=0.0, **kwargs), batch)
    assert torch.equal(zero["loss_actor"], ref["loss_actor"])
    gaps = [
        run(build(nets=nets, actor_beta=b, **kwargs), batch)[0]["frm_gap_actor"] for b in (1.0, 4.0)
    ]
    assert gaps[0] > 0
    torch.testing.assert_close(gaps[1], 4 * gaps[0])
    actor = nets[0]
    feature = batch["observation"].requires_grad_(True)
    loc = actor.module[0](batch.clone().set("observation", feature))["loc"]
    jac = torch.stack(
        [torch.autograd.grad(loc[:, i].sum(), feature, retain_graph=True)[0] for i in range(2)],
        1,
    )  # [batch, action, feature]; the eps-ball bound of |J d|^2 is sum_i (eps |J_i|_1)^2
    bound = ((0.05 * jac.abs().sum(-1)) ** 2).sum(-1).mean()
    assert gaps[0] <= bound * 1.05  # 5%: J varies inside the ball


def test_all_true_mask_equals_no_mask_exactly(batch):
    nets = make_sac_nets()
    out, _ = run(build(nets=nets), batch)
    masked, _ = run(build(nets=nets, feature_mask=torch.ones(OBS_DIM, dtype=torch.bool)), batch)
    for key in SHARED:
        assert torch.equal(out[key], masked[key]), key


@pytest.mark.parametrize("kind", ["tanh_normal", "independent_normal"])
def test_one_noise_draw_gives_rsamples_action_and_log_prob(kind):
    # The actor side draws the standard normal once, as Normal.rsample does: reusing it gives
    # compute_rsample_log_prob's action and log-prob bit for bit.
    from torch import distributions as D
    from torchrl.modules import TanhNormal
    from torchrl.objectives.sac import compute_rsample_log_prob

    from torchrl_frm.objectives.sac import _reparameterised_sample

    loc, scale = torch.randn(5, ACT_DIM), torch.rand(5, ACT_DIM) + 0.1
    if kind == "tanh_normal":
        dist = TanhNormal(loc, scale, low=-torch.ones(ACT_DIM), high=torch.ones(ACT_DIM) * 2)
    else:
        dist = D.Independent(D.Normal(loc, scale), 1)
    torch.manual_seed(3)
    expected = compute_rsample_log_prob(dist)
    torch.manual_seed(3)
    got = _reparameterised_sample(dist, torch.empty_like(loc).normal_())
    for a, b in zip(got, expected, strict=True):
        assert torch.equal(a, b)


def test_an_action_distribution_not_built_on_a_normal_is_refused():
    from torch import distributions as D

    from torchrl_frm.objectives.sac import _reparameterised_sample

    with pytest.raises(ValueError, match="built on a Normal"):
        _reparameterised_sample(D.Uniform(torch.zeros(2), torch.ones(2)), torch.zeros(2))
