import itertools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import Actor, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, TD3Loss

from torchrl_frm import FRMTD3Loss, PGDConfig
from torchrl_frm.metrics import (
    PolicyProbe,
    action_deviation,
    action_deviation_curve,
    attack_delta,
    closed_loop_attack_curve,
    gradient_norm,
    gradient_profile,
    policy_divergence,
    robustness_metrics,
    value_bias,
    value_deviation,
)

from conftest import ACT_DIM, OBS_DIM, action_spec, make_batch, make_sac_nets, make_td3_nets
from linear import LinearQ, td3_linear
from toy_env import ToyRoadEnv

EPS = 0.05
STRONG = PGDConfig(eps=EPS, step_size=EPS / 4, num_steps=20, start="random", restarts=8)


def box_vertices_max(W, eps):
    best = 0.0
    for signs in itertools.product((-1.0, 1.0), repeat=W.shape[1]):
        best = max(best, (W @ (eps * torch.tensor(signs))).pow(2).sum().item())
    return best


def linear_case(dim=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    W = torch.randn(2, dim, generator=g)
    w, u = torch.randn(dim, generator=g), torch.randn(2, generator=g)
    batch = make_batch(batch=32, obs_dim=dim, seed=seed)
    return W, w, u, batch


def test_linear_critic_value_deviation_and_gradient_norm_closed_form():
    W, w, u, batch = linear_case()
    probe = PolicyProbe(td3_linear(W, w, u))
    dev = value_deviation(probe, batch, PGDConfig(eps=EPS, step_size=0.02, num_steps=3))
    torch.testing.assert_close(dev, torch.full((32,), EPS * w.abs().sum().item()))
    torch.testing.assert_close(gradient_norm(probe, batch), torch.full((32,), w.norm().item()))


@pytest.mark.parametrize("norm", ["linf", "l2"])
def test_value_deviation_with_a_mask_and_a_ball_closed_form(norm):
    # |Q(f + d) - Q(f)| = |w.d|: at most eps times the dual norm of the kept slope
    W, w, u, batch = linear_case(dim=4)
    mask = torch.tensor([True, False, True, False])
    probe = PolicyProbe(td3_linear(W, w, u))
    config = PGDConfig(eps=EPS, step_size=0.02, num_steps=3, norm=norm)
    dev = value_deviation(probe, batch, config, mask)
    kept = w * mask
    dual = kept.abs().sum() if norm == "linf" else kept.norm()
    torch.testing.assert_close(dev, torch.full((32,), EPS * dual.item()))


def test_gradient_profile_of_a_linear_critic_is_its_slope():
    # dQ/df = w at every state: the profile is |w|, a block's entry the mean of its |w_j|
    w = torch.tensor([2.0, -0.01, 0.5, 0.0, -3.0])
    W = torch.zeros(2, 5)
    loss = td3_linear(W, w, torch.tensor([1.0, -1.0]))
    batch = make_batch(batch=16, obs_dim=5)
    layout = {"first": slice(0, 2), "rest": slice(2, 5)}
    profile = gradient_profile(loss, batch, layout, dead_below=0.05)
    torch.testing.assert_close(torch.tensor(profile["per_feature"]), w.abs())
    assert profile["blocks"] == pytest.approx({"first": 1.005, "rest": 3.5 / 3})
    assert profile["dead_features"] == 2 and profile["num_states"] == 16
    assert profile["l1_over_l2"] == pytest.approx((w.abs().sum() / w.norm()).item())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_linear_deterministic_policy_action_attack_reaches_vertex_maximum(seed):
    W, w, u, batch = linear_case(seed=seed)
    probe = PolicyProbe(td3_linear(W, w, u))
    dev = action_deviation(probe, batch, STRONG, attack="action")
    expected = box_vertices_max(W, EPS)
    torch.testing.assert_close(dev.pow(2), torch.full((32,), expected), rtol=1e-5, atol=1e-8)
    # TD3's KL is the same objective over 2 sigma^2
    kl = policy_divergence(probe, batch, STRONG)
    torch.testing.assert_close(kl, torch.full((32,), expected / (2 * 0.1**2)), rtol=1e-5, atol=1e-6)


class LinearGaussian(nn.Module):
    def __init__(self, W, log_std):
        super().__init__()
        self.lin = nn.Linear(W.shape[1], W.shape[0], bias=False)
        self.lin.weight.data.copy_(W)
        self.log_std = nn.Parameter(torch.full((W.shape[0],), log_std))

    def forward(self, observation):
        loc = self.lin(observation)
        return loc, self.log_std.exp().expand_as(loc)


def test_linear_gaussian_policy_kl_reaches_closed_form_maximum():
    W, w, u, batch = linear_case(seed=4)
    sigma = 0.3
    module = TensorDictModule(
        LinearGaussian(W, torch.log(torch.tensor(sigma)).item()),
        in_keys=["observation"],
        out_keys=["loc", "scale"],
    )
    actor = ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=action_spec(),
        distribution_class=TanhNormal,
        return_log_prob=True,
    )
    critic = ValueOperator(LinearQ(w, u), in_keys=["observation", "action"])
    probe = PolicyProbe(SACLoss(actor, critic))
    kl = policy_divergence(probe, batch, STRONG)
    expected = box_vertices_max(W, EPS) / (2 * sigma**2)
    torch.testing.assert_close(kl, torch.full((32,), expected), rtol=1e-5, atol=1e-7)


def test_metrics_invariant_to_batch_order():
    W, w, u, batch = linear_case(seed=5)
    loss = td3_linear(W, w, u)
    perm = torch.randperm(32, generator=torch.Generator().manual_seed(0))
    a = robustness_metrics(loss, batch, config=STRONG)
    b = robustness_metrics(loss, batch[perm], config=STRONG)
    for key in (
        "value_deviation_mean",
        "value_deviation_q95",
        "policy_kl_mean",
        "grad_norm_mean",
        "action_deviation_mean",
    ):
        assert a[key] == pytest.approx(b[key], rel=1e-5), key


@pytest.mark.parametrize("nets,cls", [(make_td3_nets, FRMTD3Loss), (make_sac_nets, SACLoss)])
def test_table_two_on_nonlinear_policies(nets, cls):
    actor, critic = nets()
    kwargs = dict(action_spec=action_spec()) if cls is FRMTD3Loss else {}
    loss = cls(actor, critic, **kwargs)
    batch = make_batch(batch=64)
    small = robustness_metrics(loss, batch, eps=0.01)
    large = robustness_metrics(loss, batch, eps=0.1)
    assert small["attack"]["eps"] == 0.01 and small["attack"]["start"] == "random"
    assert small["num_states"] == 64
    for key in ("value_deviation_mean", "policy_kl_mean", "action_deviation_mean"):
        assert 0 < small[key] < large[key], key
    assert small["value_deviation_q95"] >= small["value_deviation_mean"] * 0.5
    assert small["grad_norm_mean"] == pytest.approx(large["grad_norm_mean"])
    # worst case beats random perturbations of the same size
    probe = PolicyProbe(loss)
    cfg = PGDConfig.evaluation(0.1)
    rand = action_deviation(
        probe, batch, cfg, attack="random", generator=torch.Generator().manual_seed(0)
    ).mean()
    assert large["action_deviation_mean"] > rand


def test_action_deviation_curve_grows_with_eps():
    actor, critic = make_td3_nets()
    loss = TD3Loss(actor, critic, action_spec=action_spec())
    curve = action_deviation_curve(loss, make_batch(), [0.0, 0.02, 0.1], attack="critic")
    assert [row["eps"] for row in curve] == [0.0, 0.02, 0.1]
    assert curve[0]["action_deviation_mean"] == 0
    assert curve[1]["action_deviation_mean"] < curve[2]["action_deviation_mean"]
    assert curve[2]["attack"]["name"] == "critic"


def _standing_still_on_toy_road(c: float):
    """a = 0 keeps x at 0.5 (reward -0.5 a step until the route's end); Q = c everywhere."""
    loss = td3_linear(torch.zeros(1, 1), torch.zeros(1), torch.zeros(1))
    loss.qvalue_network_params["module", "lin", "bias"].data.fill_(c)
    return loss


@pytest.mark.parametrize("gamma", [0.0, 0.9, 1.0])
def test_value_bias_of_a_constant_critic_closed_form(gamma):
    c, horizon = -2.0, 10
    loss = _standing_still_on_toy_road(c)
    out = value_bias(ToyRoadEnv(num_envs=3, horizon=horizon), loss, gamma=gamma, max_steps=20)
    steps_left = torch.arange(horizon, 0, -1, dtype=torch.float64)
    returns = -0.5 * sum(gamma**k * (steps_left > k) for k in range(horizon))
    assert out["states"] == 3 * horizon and out["episodes"] == 3
    assert out["q_mean"] == pytest.approx(c)
    assert out["return_mean"] == pytest.approx(returns.mean().item(), rel=1e-5)
    assert out["value_bias_mean"] == pytest.approx(c - returns.mean().item(), rel=1e-5)
    # residual: c - (-0.5 + gamma c) before the end, c + 0.5 on the last step
    residual = torch.tensor([c + 0.5 - gamma * c] * (horizon - 1) + [c + 0.5])
    assert out["td_residual_mean"] == pytest.approx(residual.mean().item(), rel=1e-5)
    assert out["td_residual_median"] == pytest.approx(residual.median().item(), rel=1e-5)


def test_value_bias_with_time_outs_that_bootstrap():
    c = 1.0
    loss = _standing_still_on_toy_road(c)
    env = ToyRoadEnv(num_envs=2, horizon=4, arrival_truncates=True)
    ended = value_bias(env, loss, gamma=0.5, max_steps=8)
    assert ended["episodes"] == 2 and ended["td_residual_median"] == pytest.approx(
        c + 0.5 - 0.5 * c
    )
    assert ended["td_residual_mean"] == pytest.approx((3 * (c + 0.5 - 0.5 * c) + c + 0.5) / 4)
    with pytest.raises(ValueError, match="no episode ended"):
        value_bias(env, loss, gamma=0.5, max_steps=8, truncation_is_terminal=False)


def test_value_bias_leaves_out_episodes_that_did_not_end():
    loss = _standing_still_on_toy_road(1.0)
    with pytest.raises(ValueError, match="no episode ended"):
        value_bias(ToyRoadEnv(num_envs=2, horizon=10), loss, gamma=0.9, max_steps=5)
    with pytest.raises(ValueError, match="gamma"):
        value_bias(ToyRoadEnv(num_envs=2, horizon=10), loss, gamma=1.5)


@pytest.mark.parametrize(
    "call,match",
    [
        (lambda p, b: policy_divergence(p, b, PGDConfig(eps=0.1)), "random start"),
        (lambda p, b: action_deviation(p, b, PGDConfig(eps=0.1), "action"), "random start"),
        (lambda p, b: action_deviation(p, b, PGDConfig.evaluation(), "nope"), "attack"),
    ],
)
def test_bad_arguments_raise(call, match):
    actor, critic = make_td3_nets()
    probe = PolicyProbe(TD3Loss(actor, critic, action_spec=action_spec()))
    with pytest.raises(ValueError, match=match):
        call(probe, make_batch())


def test_bad_probe_and_batch_raise():
    actor, critic = make_td3_nets()
    loss = TD3Loss(actor, critic, action_spec=action_spec())
    with pytest.raises(ValueError, match="qvalue_head"):
        PolicyProbe(loss, qvalue_head=2)
    with pytest.raises(ValueError, match="td3_sigma"):
        PolicyProbe(loss, td3_sigma=0.0)
    with pytest.raises(ValueError, match="TD3Loss or SACLoss"):
        PolicyProbe(nn.Linear(2, 2))
    with pytest.raises(ValueError, match="non-empty"):
        robustness_metrics(loss, TensorDict(batch_size=[0]))
    assert OBS_DIM and ACT_DIM


class SquareQ(nn.Module):
    """``Q = k (w.f)^2 + u.a``: for k = 1 it rises faster than it falls, for -1 the reverse."""

    def __init__(self, dim):
        super().__init__()
        self.w = nn.Linear(dim, 1, bias=False)
        self.u = nn.Linear(2, 1, bias=False)
        self.k = nn.Parameter(torch.ones(1))

    def forward(self, observation, action):
        return self.k * self.w(observation) ** 2 + self.u(action)


def test_value_deviation_reads_the_chosen_head_and_the_larger_side():
    # Two heads with different slopes w_h and signs k_h; at |w_h.f| = s > e = eps |w_h|_1 the
    # largest change of k (w_h.f)^2 is 2 s e + e^2, a rise for k = 1 and a fall for k = -1 (the
    # other way moves it by 2 s e - e^2). The deviation is that larger change, unsigned, of the
    # head asked for: the smaller side, a signed change or the other head each give another value.
    dim = 3
    W = torch.zeros(2, dim)
    actor = Actor(nn.Linear(dim, 2, bias=False), in_keys=["observation"], spec=action_spec())
    actor.module.weight.data.copy_(W)
    critic = ValueOperator(SquareQ(dim), in_keys=["observation", "action"])
    loss = TD3Loss(actor, critic, action_spec=action_spec(), num_qvalue_nets=2)
    slopes = torch.tensor([[1.0, 2.0, 0.5], [-3.0, 0.5, 1.0]])
    loss.qvalue_network_params["module", "w", "weight"].data.copy_(slopes[:, None])
    loss.qvalue_network_params["module", "u", "weight"].data.zero_()
    loss.qvalue_network_params["module", "k"].data.copy_(torch.tensor([[1.0], [-1.0]]))
    batch = make_batch(batch=16, obs_dim=dim)
    batch["observation"] = torch.full((16, dim), 2.0)
    config = PGDConfig(eps=EPS, step_size=0.02, num_steps=3)
    for head in (0, 1):
        w = slopes[head]
        s = (w * 2.0).sum().abs()  # |w.f|: the square is even, so the sign of s does not matter
        e = EPS * w.abs().sum()
        dev = value_deviation(PolicyProbe(loss, qvalue_head=head), batch, config)
        torch.testing.assert_close(dev, torch.full((16,), (2 * s * e + e**2).item()))


def test_action_deviation_passes_its_mask_generator_and_critic_to_the_attack():
    # A linear actor mu = w.f: with only feature 2 free, MAD moves it alone, so the deviation is
    # eps |w_2|; the transfer attack needs the other critic; random draws follow the generator
    # and stay inside the ball, masked features untouched.
    dim = 4
    w = torch.tensor([0.5, -1.0, 2.0, 0.25])
    W = torch.stack([w, torch.zeros(dim)])
    own = td3_linear(W, torch.ones(dim), torch.tensor([0.5, 0.0]))
    other = td3_linear(W, -torch.ones(dim), torch.tensor([-0.3, 0.0]))  # Q slopes all < 0
    probe, judge = PolicyProbe(own), PolicyProbe(other)
    batch = make_batch(batch=8, obs_dim=dim)
    config = PGDConfig(eps=EPS, step_size=EPS / 2, num_steps=4, start="random")
    only_two = torch.tensor([False, False, True, False])
    deviation = action_deviation(probe, batch, config, "action", mask=only_two)
    torch.testing.assert_close(deviation, torch.full((8,), EPS * 2.0))
    transfer = action_deviation(probe, batch, config, "transfer", critic=judge)
    # the other critic's Q = (-1 - 0.3 w).f falls along +f everywhere: delta = +eps, |w.delta|
    torch.testing.assert_close(transfer, torch.full((8,), EPS * w.sum().item()))

    def draw(seed, mask=None):
        return attack_delta(
            probe, batch, config, "random", torch.Generator().manual_seed(seed), mask
        )

    first, again, other_seed = draw(0), draw(0), draw(1)
    assert torch.equal(first, again) and not torch.equal(first, other_seed)
    assert first.abs().max() <= EPS and first.min() < -EPS / 2 and first.max() > EPS / 2
    masked = draw(0, only_two)
    assert torch.equal(masked[:, [0, 1, 3]], torch.zeros(8, 3))
    assert torch.equal(masked[:, 2], first[:, 2])


def test_action_deviation_curve_reports_the_mean_square_too():
    dim = 4
    w = torch.tensor([0.5, -1.0, 2.0, 0.25])
    own = td3_linear(torch.stack([w, torch.zeros(dim)]), torch.ones(dim), torch.tensor([0.5, 0.0]))
    batch = make_batch(batch=8, obs_dim=dim)
    rows = action_deviation_curve(own, batch, [0.0, EPS], attack="action")
    assert [row["eps"] for row in rows] == [0.0, EPS]
    last = rows[-1]
    assert last["action_deviation_mean"] == pytest.approx(EPS * w.abs().sum().item(), rel=1e-5)
    mean = last["action_deviation_mean"]
    assert last["action_deviation_sq_mean"] == pytest.approx(mean**2, rel=1e-5)
    assert rows[0]["action_deviation_mean"] == 0.0
    # the default attack is the critic's: Q = (1 + 0.5 w).f falls along -f, |w.delta| = eps |sum w|
    (critic_row,) = action_deviation_curve(own, batch, [EPS])
    assert critic_row["action_deviation_mean"] == pytest.approx(EPS * w.sum().item(), rel=1e-5)


def test_the_attacks_refuse_bad_settings_with_messages_that_say_what_to_do():
    dim = 4
    w = torch.tensor([0.5, -1.0, 2.0, 0.25])
    own = td3_linear(torch.stack([w, torch.zeros(dim)]), torch.ones(dim), torch.tensor([0.5, 0.0]))
    probe, batch = PolicyProbe(own), make_batch(batch=4, obs_dim=dim)
    zero_start = PGDConfig(eps=EPS, step_size=EPS / 2, num_steps=2, start="zero")
    message = (
        "the action deviation is minimal at delta = 0, where its gradient vanishes: a zero-start "
        "PGD never moves. Use a random start (PGDConfig.evaluation does)."
    )
    with pytest.raises(ValueError) as error:
        attack_delta(probe, batch, zero_start, "action")
    assert str(error.value) == message
    with pytest.raises(ValueError) as error:
        attack_delta(probe, batch, PGDConfig.evaluation(EPS), "transfer")
    assert str(error.value) == "the transfer attack needs critic=PolicyProbe(another_loss)."
    with pytest.raises(ValueError, match="max_steps must be >= 1, got 0"):
        closed_loop_attack_curve(ToyRoadEnv(num_envs=2, horizon=3), own, [EPS], max_steps=0)
