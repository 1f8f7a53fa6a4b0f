import pytest
import torch
from torchrl.objectives import TD3Loss

from torchrl_frm import PGDConfig
from torchrl_frm.attacks import (
    AttackedPolicy,
    PolicyProbe,
    attack_delta,
)
from torchrl_frm.metrics import action_deviation

from conftest import action_spec, make_batch, make_td3_nets
from linear import td3_linear

EPS = 0.05
ONE_STEP = PGDConfig(eps=EPS, step_size=EPS, num_steps=2)  # zero start: one step reaches the face


def linear_probe(dim=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    W = torch.randn(2, dim, generator=g)
    return W, PolicyProbe(td3_linear(W, torch.randn(dim, generator=g), torch.randn(2)))


@pytest.mark.parametrize("norm", ["linf", "l2"])
def test_a_directed_push_on_a_linear_policy_is_the_closed_form(norm):
    # <W (f + delta), d> is maximised over the ball by the dual vector of W^T d
    W, probe = linear_probe()
    batch = make_batch(batch=4, obs_dim=5)
    directions = torch.tensor([[1.0, 0.0], [0.0, -1.0], [0.6, 0.8], [-3.0, 4.0]])
    config = PGDConfig(eps=EPS, step_size=EPS, num_steps=2, norm=norm)
    delta = attack_delta(probe, batch, config, "directed", direction=directions)
    slope = directions @ W  # [4, 5]: row i is W^T d_i
    if norm == "linf":
        expected = EPS * slope.sign()
    else:
        expected = EPS * slope / slope.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(delta, expected)
    moved = probe.action(batch, batch["observation"] + delta) - probe.action(
        batch, batch["observation"]
    )
    assert ((moved * directions).sum(-1) > 0).all()  # every row's action moved its own way


def test_a_directed_push_with_one_direction_for_every_row_and_a_mask():
    W, probe = linear_probe()
    batch = make_batch(batch=3, obs_dim=5)
    mask = torch.tensor([True, False, True, False, False])
    delta = attack_delta(
        probe, batch, ONE_STEP, "directed", direction=torch.tensor([0.0, 1.0]), mask=mask
    )
    expected = EPS * W[1].sign() * mask
    torch.testing.assert_close(delta, expected.expand(3, 5))


def test_the_blackbox_attack_is_the_source_policys_mad_perturbation():
    _, victim = linear_probe(seed=0)
    _, source = linear_probe(seed=1)
    batch = make_batch(batch=8, obs_dim=5)
    config = PGDConfig.evaluation(EPS)
    torch.manual_seed(3)
    blackbox = attack_delta(victim, batch, config, "blackbox", source=source)
    torch.manual_seed(3)
    mad = attack_delta(source, batch, config, "action")
    torch.manual_seed(3)
    own = attack_delta(victim, batch, config, "action")
    torch.testing.assert_close(blackbox, mad)
    assert not torch.allclose(blackbox, own)  # not the victim's own gradient


def test_attacked_policy_passes_direction_and_source():
    W, probe = linear_probe()
    batch = make_batch(batch=2, obs_dim=5)
    policy = AttackedPolicy(probe, ONE_STEP, "directed", direction=torch.tensor([1.0, 0.0]))
    action = policy(batch.clone())["action"]
    expected = probe.action(batch, batch["observation"] + EPS * W[0].sign())
    torch.testing.assert_close(action, expected)


@pytest.mark.parametrize(
    "attack, kwargs, match",
    [
        ("directed", {}, "needs direction"),
        ("blackbox", {}, "needs source"),
        ("transfer", {}, "needs critic"),
        ("push", {}, "attack must be one of"),
    ],
)
def test_attacks_missing_their_inputs_raise(attack, kwargs, match):
    _, probe = linear_probe()
    batch = make_batch(batch=2, obs_dim=5)
    with pytest.raises(ValueError, match=match):
        attack_delta(probe, batch, ONE_STEP, attack, **kwargs)
    with pytest.raises(ValueError, match=match):
        AttackedPolicy(probe, ONE_STEP, attack, **kwargs)


def test_the_critic_attack_lowers_q_at_the_attacked_action_for_nearly_every_sample():
    actor, critic = make_td3_nets()
    loss = TD3Loss(actor, critic, action_spec=action_spec())
    probe = PolicyProbe(loss)
    batch = make_batch(batch=128)
    config = PGDConfig.evaluation(0.05)
    features = probe.features(batch)
    with torch.no_grad():
        clean = probe.qvalue(batch, features, probe.action(batch, features))
        for attack, lowers in (("critic", True), ("random", False)):
            delta = attack_delta(probe, batch, config, attack, torch.Generator().manual_seed(0))
            attacked = probe.qvalue(batch, features + delta, probe.action(batch, features + delta))
            fraction = (attacked < clean).float().mean().item()
            assert fraction > 0.95 if lowers else 0.2 < fraction < 0.8, (attack, fraction)


def test_attacks_on_a_linear_policy_closed_forms():
    # One action output mu = w.f: MAD's maximiser of (w.d)^2 over the ball is eps sign(w) (up to
    # the sign), its deviation eps |w|_1. The critic attack lowers Q = v.f + u mu = (v + u w).f
    # along -sign(v + u w); the transfer attack does the same with the other critic's slopes.
    # At eps 0 every attack leaves the actions clean.
    dim = 4
    w = torch.tensor([0.5, -1.0, 2.0, 0.25])
    W = torch.stack([w, torch.zeros(dim)])  # the second action is constant 0
    own_v, own_u = torch.tensor([1.0, 1.0, -1.5, 3.0]), torch.tensor([0.5, 0.0])
    other_v, other_u = torch.tensor([-2.0, 0.3, 0.1, -0.4]), torch.tensor([-1.0, 0.0])
    own, other = td3_linear(W, own_v, own_u), td3_linear(W, other_v, other_u)
    probe, judge = PolicyProbe(own), PolicyProbe(other)
    batch = make_batch(batch=8, obs_dim=dim)
    config = PGDConfig(eps=EPS, step_size=EPS / 2, num_steps=4, start="random")
    mad = attack_delta(probe, batch, config, "action", torch.Generator().manual_seed(0))
    torch.testing.assert_close(mad.abs(), torch.full_like(mad, EPS))
    torch.testing.assert_close((mad * w.sign()).sum(-1).abs(), torch.full((8,), dim * EPS))
    deviation = action_deviation(probe, batch, config, "action")
    torch.testing.assert_close(deviation, torch.full((8,), EPS * w.abs().sum().item()))
    for attack, (v, u) in (("critic", (own_v, own_u)), ("transfer", (other_v, other_u))):
        delta = attack_delta(probe, batch, config, attack, critic=judge)
        expected = -EPS * (v + u[0] * w).sign()
        torch.testing.assert_close(delta, expected.expand(8, dim), msg=attack)
    clean = probe.action(batch, probe.features(batch))
    for attack in ("action", "critic", "transfer", "random"):
        policy = AttackedPolicy(probe, PGDConfig(eps=0.0), attack, judge)
        torch.testing.assert_close(policy(batch.clone())["action"], clean, msg=attack)
    with pytest.raises(ValueError, match="transfer attack needs critic"):
        attack_delta(probe, batch, config, "transfer")


def test_per_row_radii_attack_each_row_in_its_own_ball_linear_closed_forms():
    # The linear policy of the test above, rows at radii 0, eps / 2, eps and 2 eps in one batch:
    # MAD moves every feature by the row's radius r (deviation r |w|_1), the critic attack is
    # -r sign(v + u w), random noise stays inside each row's ball; radius 0 is exactly clean.
    dim = 4
    w = torch.tensor([0.5, -1.0, 2.0, 0.25])
    W = torch.stack([w, torch.zeros(dim)])
    v, u = torch.tensor([1.0, 1.0, -1.5, 3.0]), torch.tensor([0.5, 0.0])
    probe = PolicyProbe(td3_linear(W, v, u))
    batch = make_batch(batch=8, obs_dim=dim)
    radii = torch.tensor([0.0, EPS / 2, EPS, 2 * EPS]).repeat(2)
    config = PGDConfig(eps=EPS, step_size=EPS / 2, num_steps=4, start="random")
    column = radii.unsqueeze(-1)
    mad = attack_delta(
        probe, batch, config, "action", torch.Generator().manual_seed(0), radii=radii
    )
    torch.testing.assert_close(mad.abs(), column.expand(8, dim))
    critic = attack_delta(probe, batch, config, "critic", radii=radii)
    torch.testing.assert_close(critic, -column * (v + u[0] * w).sign())
    noise = attack_delta(probe, batch, config, "random", radii=radii)
    assert (noise.abs() <= column).all() and torch.equal(noise[radii == 0], torch.zeros(2, dim))
    policy = AttackedPolicy(probe, config, "action", radii=radii)
    features = probe.features(batch)
    actions = policy(batch.clone())["action"]
    clean = probe.action(batch, features)
    torch.testing.assert_close(actions[radii == 0], clean[radii == 0])
    torch.testing.assert_close(
        (actions - clean)[:, 0].abs(), radii * w.abs().sum(), msg="deviation r |w|_1"
    )


def test_per_row_radii_give_the_attack_at_that_eps_bit_for_bit():
    # Sign steps are scale-free: the evaluation PGD at eps, scaled to radius 2 eps (a power of
    # two, so every product is exact in float), is the evaluation PGD at 2 eps, same draws.
    actor, critic = make_td3_nets()
    probe = PolicyProbe(TD3Loss(actor, critic, action_spec=action_spec()))
    batch = make_batch(batch=32)
    radii = torch.full((32,), 2 * EPS)
    for attack in ("action", "critic", "random"):
        scaled = attack_delta(
            probe,
            batch,
            PGDConfig.evaluation(EPS),
            attack,
            torch.Generator().manual_seed(3),
            radii=radii,
        )
        direct = attack_delta(
            probe, batch, PGDConfig.evaluation(2 * EPS), attack, torch.Generator().manual_seed(3)
        )
        assert torch.equal(scaled, direct), attack
        assert EPS < scaled.abs().amax() <= 2 * EPS  # the 2 eps ball, not eps's


def test_per_row_radii_are_checked():
    actor, critic = make_td3_nets()
    probe = PolicyProbe(TD3Loss(actor, critic, action_spec=action_spec()))
    batch = make_batch(batch=8)
    config = PGDConfig.evaluation(EPS)
    with pytest.raises(ValueError, match="batch shape"):
        attack_delta(probe, batch, config, "action", radii=torch.full((4,), EPS))
    with pytest.raises(ValueError, match="finite and >= 0"):
        AttackedPolicy(probe, config, "action", radii=torch.tensor([EPS, -EPS]))
    with pytest.raises(ValueError, match="sign steps"):
        gradient = PGDConfig(eps=EPS, step_size=0.01, num_steps=3, step_rule="gradient")
        attack_delta(probe, batch, gradient, "critic", radii=torch.full((8,), EPS))
    with pytest.raises(ValueError, match="eps > 0"):
        AttackedPolicy(probe, PGDConfig(eps=0.0), "action", radii=torch.zeros(8))
