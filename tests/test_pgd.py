import math

import pytest
import torch
from torch import nn

from torchrl_frm import PGDConfig, feature_pgd


def mlp(dim: int = 5) -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(dim, 16), nn.Tanh(), nn.Linear(16, 1))


@pytest.mark.parametrize("step_rule", ["sign", "gradient"])
@pytest.mark.parametrize("start", ["zero", "random"])
def test_stays_inside_ball(step_rule, start):
    net = mlp()
    f = torch.randn(128, 5)
    eps = 0.07
    res = feature_pgd(
        lambda x: net(x).squeeze(-1) ** 2,
        f,
        eps=eps,
        step_size=0.05,
        num_steps=10,
        step_rule=step_rule,
        start=start,
    )
    assert res.delta.shape == f.shape
    assert res.delta.abs().max() <= eps


@pytest.mark.parametrize(
    "eps,alpha,steps", [(0.5, 0.125, 3), (0.25, 0.125, 3), (0.05, 0.01, 3), (0.02, 0.01, 5)]
)
def test_linear_objective_sign_steps_closed_form(eps, alpha, steps):
    w = torch.tensor([1.5, -2.0, 0.3, -0.1, 4.0])
    f = torch.randn(7, 5)
    res = feature_pgd(lambda x: x @ w, f, eps=eps, step_size=alpha, num_steps=steps)
    expected = min(steps * alpha, eps) * w.sign().expand_as(f)
    torch.testing.assert_close(res.delta, expected, rtol=0, atol=1e-7)
    if eps in (0.5, 0.25):  # dyadic values: exact in binary floating point
        assert torch.equal(res.delta, expected)


def test_linear_objective_gradient_rule_closed_form():
    w = torch.tensor([1.5, -2.0, 0.3, -0.1, 4.0])
    f = torch.randn(3, 5)
    res = feature_pgd(
        lambda x: x @ w, f, eps=0.5, step_size=0.125, num_steps=2, step_rule="gradient"
    )
    torch.testing.assert_close(res.delta, (2 * 0.125 * w).clamp(-0.5, 0.5).expand_as(f))


def test_objective_at_start_is_clean_value_with_zero_start():
    net = mlp()
    f = torch.randn(10, 5)
    res = feature_pgd(lambda x: net(x).squeeze(-1), f, eps=0.1, step_size=0.02, num_steps=2)
    torch.testing.assert_close(res.objective_at_start, net(f).squeeze(-1).detach())


def test_raises_nonlinear_objective_beyond_random_perturbations():
    net = mlp()
    f = torch.randn(256, 5)
    eps = 0.1

    def objective(x):
        return net(x).squeeze(-1)

    res = feature_pgd(objective, f, eps=eps, step_size=0.025, num_steps=8)
    with torch.no_grad():
        clean = objective(f)
        adv = objective(f + res.delta)
        rand = objective(f + (torch.rand_like(f) * 2 - 1) * eps)
    assert (adv >= clean - 1e-6).float().mean() > 0.95
    assert (adv - clean).mean() > 2 * (rand - clean).abs().mean()


def test_no_parameter_gradients_and_no_graph_left():
    net = mlp()
    f = torch.randn(32, 5, requires_grad=True)
    res = feature_pgd(lambda x: net(x).sum(), f, eps=0.1, step_size=0.05, num_steps=3)
    assert all(p.grad is None for p in net.parameters())
    assert f.grad is None
    assert not res.delta.requires_grad and res.delta.grad_fn is None


def test_works_under_no_grad():
    net = mlp()
    f = torch.randn(4, 5)
    with torch.no_grad():
        res = feature_pgd(lambda x: net(x).sum(), f, eps=0.1, step_size=0.05, num_steps=2)
    assert res.delta.abs().sum() > 0


def test_batched_equals_one_by_one():
    net = mlp()
    f = torch.randn(6, 5)

    def objective(x):
        return net(x).squeeze(-1)

    batched = feature_pgd(objective, f, eps=0.1, step_size=0.03, num_steps=4).delta
    single = torch.cat(
        [
            feature_pgd(objective, f[i : i + 1], eps=0.1, step_size=0.03, num_steps=4).delta
            for i in range(6)
        ]
    )
    torch.testing.assert_close(batched, single)


def test_eps_zero_returns_zeros_without_calling_objective():
    def objective(x):
        raise AssertionError("must not be called")

    res = feature_pgd(objective, torch.randn(3, 4), eps=0.0, step_size=0.01, num_steps=3)
    assert torch.equal(res.delta, torch.zeros(3, 4))


def test_restarts_never_worse_and_keep_per_sample_best():
    net = mlp()
    f = torch.randn(64, 5)

    def objective(x):
        return net(x).squeeze(-1) ** 2

    single = feature_pgd(objective, f, eps=0.3, step_size=0.05, num_steps=3)
    multi = feature_pgd(
        objective,
        f,
        eps=0.3,
        step_size=0.05,
        num_steps=3,
        restarts=4,
        generator=torch.Generator().manual_seed(0),
    )
    with torch.no_grad():
        v_single, v_multi = objective(f + single.delta), objective(f + multi.delta)
    torch.testing.assert_close(multi.objective_at_end, v_multi)
    assert (v_multi >= v_single - 1e-6).all()
    assert multi.delta.abs().max() <= 0.3


def test_random_start_reproducible_with_generator():
    net = mlp()
    f = torch.randn(8, 5)
    runs = [
        feature_pgd(
            lambda x: net(x).sum(),
            f,
            eps=0.1,
            step_size=0.01,
            num_steps=1,
            start="random",
            generator=torch.Generator().manual_seed(3),
        ).delta
        for _ in range(2)
    ]
    assert torch.equal(runs[0], runs[1])


def test_evaluation_config_is_stronger():
    cfg = PGDConfig.evaluation(0.08)
    assert cfg.step_size == pytest.approx(0.02) and cfg.start == "random"
    assert cfg.num_steps > PGDConfig().num_steps and cfg.restarts > 0


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(eps=-0.1), "eps must be >= 0"),
        (dict(eps=math.nan), "eps must be finite"),
        (dict(eps=math.inf), "eps must be finite"),
        (dict(step_size=0.0), "step_size must be > 0"),
        (dict(step_size=-1.0), "step_size must be > 0"),
        (dict(step_size=math.nan), "step_size must be finite"),
        (dict(num_steps=-1), "num_steps"),
        (dict(num_steps=1.5), "num_steps"),
        (dict(step_rule="adam"), "step_rule"),
        (dict(start="gaussian"), "start"),
        (dict(restarts=-2), "restarts"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    args = dict(eps=0.05, step_size=0.01, num_steps=3) | kwargs
    with pytest.raises(ValueError, match=match):
        feature_pgd(lambda x: x.sum(), torch.randn(2, 3), **args)
    with pytest.raises(ValueError, match=match):
        PGDConfig(**args)


@pytest.mark.parametrize(
    "features,match",
    [
        (torch.ones(2, 3, dtype=torch.long), "floating dtype"),
        (torch.tensor([[1.0, math.nan]]), "NaN or infinite"),
        (torch.tensor([[1.0, math.inf]]), "NaN or infinite"),
        (torch.tensor(1.0), "at least one dimension"),
    ],
)
def test_bad_features_raise(features, match):
    with pytest.raises(ValueError, match=match):
        feature_pgd(lambda x: x.sum(), features, eps=0.05, step_size=0.01, num_steps=3)


def test_restarts_need_per_sample_objective():
    with pytest.raises(ValueError, match="per-sample"):
        feature_pgd(
            lambda x: x.sum(), torch.randn(4, 3), eps=0.1, step_size=0.01, num_steps=1, restarts=1
        )


# ------------------------------------------------------------------ the l2 ball and the mask
@pytest.mark.parametrize("steps,alpha,eps", [(1, 0.03, 0.1), (3, 0.03, 0.1), (3, 0.05, 0.11)])
def test_l2_linear_objective_moves_along_the_unit_gradient(steps, alpha, eps):
    # w.f has gradient w everywhere: each normalised step adds alpha w / |w|_2, and the
    # projection caps the radius at eps, so delta = min(K alpha, eps) w / |w|_2 in every sample.
    torch.manual_seed(0)
    w = torch.randn(7)
    f = torch.randn(16, 7)
    res = feature_pgd(lambda x: x @ w, f, eps=eps, step_size=alpha, num_steps=steps, norm="l2")
    expected = min(steps * alpha, eps) * w / w.norm()
    torch.testing.assert_close(res.delta, expected.expand_as(f), rtol=1e-5, atol=1e-7)


def test_l2_normalises_each_sample_on_its_own():
    # sample i maximises c_i w_i . f: its own unit direction sign(c_i) w_i / |w_i|, whatever c_i
    torch.manual_seed(0)
    w = torch.randn(3, 5)
    scale = torch.tensor([100.0, 0.01, -2.0])
    res = feature_pgd(
        lambda x: scale * (x * w).sum(-1),
        torch.zeros(3, 5),
        eps=0.2,
        step_size=0.2,
        num_steps=1,
        norm="l2",
    )
    expected = 0.2 * scale.sign()[:, None] * w / w.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(res.delta, expected)


@pytest.mark.parametrize("norm", ["linf", "l2"])
def test_mask_restricts_the_ball_to_the_kept_features(norm):
    torch.manual_seed(0)
    w = torch.randn(6)
    mask = torch.tensor([True, False, True, True, False, False])
    res = feature_pgd(
        lambda x: x @ w,
        torch.randn(4, 6),
        eps=0.05,
        step_size=0.01,
        num_steps=3,
        norm=norm,
        mask=mask,
    )
    kept = w * mask
    if norm == "linf":  # the sign step on the kept features only
        expected = 0.03 * kept.sign()
    else:  # the unit gradient of the masked subspace
        expected = 0.03 * kept / kept.norm()
    torch.testing.assert_close(res.delta, expected.expand(4, 6), rtol=1e-5, atol=1e-8)
    assert torch.all(res.delta[:, ~mask] == 0)


@pytest.mark.parametrize("norm", ["linf", "l2"])
def test_random_start_with_mask_stays_in_the_masked_ball(norm):
    mask = torch.tensor([False, True, True, False, True])
    g = torch.Generator().manual_seed(3)
    res = feature_pgd(
        lambda x: (x**2).sum(-1),
        torch.zeros(256, 5),
        eps=0.1,
        step_size=0.02,
        num_steps=0,
        start="random",
        norm=norm,
        mask=mask,
        generator=g,
    )
    assert torch.all(res.delta[:, ~mask] == 0)
    size = res.delta.abs().amax(-1) if norm == "linf" else res.delta.norm(dim=-1)
    assert size.max() <= 0.1 + 1e-6 and size.min() > 0
    if norm == "l2":  # uniform in the 3-d ball: the median radius is 0.1 * 0.5 ** (1 / 3)
        assert size.median().item() == pytest.approx(0.1 * 0.5 ** (1 / 3), rel=0.1)


def test_l2_config_runs_through_pgdconfig_with_mask():
    w = torch.tensor([3.0, 4.0, 1.0])
    mask = torch.tensor([True, True, False])
    evaluation = PGDConfig.evaluation(eps=0.5, norm="l2")
    assert evaluation.norm == "l2" and evaluation.step_size == 0.125
    config = PGDConfig(eps=0.5, step_size=0.25, num_steps=3, norm="l2")
    delta = config.run(lambda x: x @ w, torch.zeros(2, 3), mask=mask).delta
    torch.testing.assert_close(delta, torch.tensor([[0.3, 0.4, 0.0]] * 2), rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize(
    "mask, match",
    [
        (torch.ones(3), "boolean"),
        (torch.ones(4, dtype=torch.bool), r"shape \[feature_dim\]"),
        ([True, True, True], "boolean"),
    ],
)
def test_bad_masks_raise(mask, match):
    with pytest.raises(ValueError, match=match):
        feature_pgd(
            lambda x: x.sum(-1), torch.zeros(2, 3), eps=0.1, step_size=0.1, num_steps=1, mask=mask
        )


def test_bad_norm_raises():
    with pytest.raises(ValueError, match="norm must be one of"):
        PGDConfig(norm="l1")
