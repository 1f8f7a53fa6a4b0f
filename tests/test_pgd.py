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


# ------------------------------------------- what the mutation run's survivors asked for (#27)
def test_the_defaults_are_valid_and_every_bad_value_is_named():
    from torchrl_frm.pgd import check_pgd_args

    check_pgd_args(0.05, 0.01, 3)  # defaults: sign steps, zero start, no restart, l_inf
    check_pgd_args(0, 1, 0, "gradient", "random", 2, "l2")
    for kwargs, message in [
        (dict(eps=True), "eps must be a real number, got True."),
        (dict(step_size="0.1"), "step_size must be a real number, got '0.1'."),
        (dict(eps=-0.1), "eps must be >= 0, got -0.1."),
        (dict(step_size=0), "step_size must be > 0, got 0."),
        (dict(eps=math.inf), "eps must be finite, got inf."),
        (dict(num_steps=True), "num_steps must be a non-negative integer, got True."),
        (dict(restarts=-1), "restarts must be a non-negative integer, got -1."),
        (dict(step_rule="adam"), "step_rule must be one of ('sign', 'gradient'), got 'adam'."),
        (dict(start="box"), "start must be one of ('zero', 'random'), got 'box'."),
        (dict(norm="l1"), "norm must be one of ('linf', 'l2'), got 'l1'."),
    ]:
        args = dict(eps=0.05, step_size=0.01, num_steps=3) | kwargs
        with pytest.raises(ValueError) as error:
            check_pgd_args(**args)
        assert str(error.value) == message
        with pytest.raises(ValueError) as error:
            feature_pgd(lambda x: x.sum(), torch.zeros(2, 3), **args)
        assert str(error.value) == message


def test_bad_features_and_masks_are_named():
    for features, message in [
        ([1.0, 2.0], "features must be a torch.Tensor, got list."),
        (torch.ones(2, dtype=torch.int32), "features must have a floating dtype, got torch.int32."),
        (torch.tensor(1.0), "features must have at least one dimension (the feature dimension)."),
        (torch.tensor([1.0, math.nan]), "features contain NaN or infinite values."),
    ]:
        with pytest.raises(ValueError) as error:
            feature_pgd(lambda x: x.sum(), features, eps=0.1, step_size=0.1, num_steps=1)
        assert str(error.value) == message
    nan = torch.tensor([[0.0, math.nan]])  # unchecked: no error, the NaN goes through
    out = feature_pgd(
        lambda x: x.sum(), nan, eps=0.1, step_size=0.1, num_steps=1, check_finite=False
    )
    assert out.delta.shape == (1, 2)
    with pytest.raises(ValueError) as error:
        feature_pgd(
            lambda x: x.sum(),
            torch.zeros(2, 3),
            eps=0.1,
            step_size=0.1,
            num_steps=1,
            mask=torch.ones(2, dtype=torch.bool),
        )
    assert str(error.value) == "mask must have shape [feature_dim] = (3,), got (2,)."
    from torchrl_frm.pgd import check_feature_mask

    kept = check_feature_mask(torch.tensor([True, False]), torch.zeros(4, 2, dtype=torch.float64))
    assert kept.dtype == torch.float64 and kept.tolist() == [1.0, 0.0]
    assert check_feature_mask(None, torch.zeros(2)) is None


def _random_start(features, generator, **kwargs):
    """PGD with no step from a random start in the 0.1 ball: the start itself."""
    return feature_pgd(
        lambda x: x.sum(-1),
        features,
        eps=0.1,
        step_size=0.1,
        num_steps=0,
        start="random",
        generator=generator,
        **kwargs,
    )


def test_no_step_returns_the_start_and_no_objective_value():
    generator = torch.Generator().manual_seed(0)
    features = torch.zeros(2000, 10)
    out = _random_start(features, generator)
    assert out.objective_at_start is None and out.objective_at_end is None
    # l_inf: uniform in the box, so every coordinate spreads over [-eps, eps] and the l2 norm
    # of a 10-dim sample (mean eps sqrt(10 / 3) = 0.18) exceeds the radius
    assert out.delta.abs().max() <= 0.1 and out.delta.abs().max() > 0.099
    assert out.delta.mean().abs() < 0.003 and out.delta.norm(dim=-1).mean() > 0.15
    l2 = _random_start(features, generator, norm="l2").delta
    norms = l2.norm(dim=-1)
    # l2: a uniform direction at radius eps U^(1/d): mean radius eps d / (d + 1) = 0.0909
    assert norms.max() <= 0.1 + 1e-6 and abs(norms.mean().item() - 0.1 * 10 / 11) < 0.002
    mask = torch.tensor([True, True, False, False])
    masked = _random_start(features[:, :4], generator, norm="l2", mask=mask).delta
    assert (masked[:, 2:] == 0).all()
    # the masked ball is 2-dimensional: mean radius eps 2 / 3
    assert abs(masked.norm(dim=-1).mean().item() - 0.1 * 2 / 3) < 0.003


def test_l2_steps_normalise_over_the_feature_dimension_of_any_batch_shape():
    w = torch.tensor([3.0, 4.0, 0.0, 0.0, 0.0])
    features = torch.randn(2, 3, 5)
    delta = feature_pgd(
        lambda x: (x * w).sum(-1), features, eps=0.2, step_size=0.5, num_steps=2, norm="l2"
    ).delta
    torch.testing.assert_close(delta, (0.2 * w / 5).expand(2, 3, 5))


def test_restarts_work_with_any_batch_shape_and_keep_the_step_rule():
    # A linear objective w.x from zero features, eps 1, two raw-gradient steps of 0.1: the
    # zero start ends at 0.2 w; the restart starts uniform in the box (the generator's first
    # draw) and moves by the same 0.2 w, and is kept per sample where it ends higher.
    w = torch.tensor([1.0, 0.1])
    features = torch.zeros(2, 3, 2)
    out = feature_pgd(
        lambda x: (x * w).sum(-1),
        features,
        eps=1.0,
        step_size=0.1,
        num_steps=2,
        step_rule="gradient",
        restarts=1,
        generator=torch.Generator().manual_seed(0),
    )
    start = 2 * torch.rand((2, 3, 2), generator=torch.Generator().manual_seed(0)) - 1
    candidate = (start + 0.2 * w).clamp(-1, 1)
    better = (candidate * w).sum(-1) > (0.2 * w * w).sum()
    expected = torch.where(better.unsqueeze(-1), candidate, 0.2 * w)
    assert 0 < int(better.sum()) < 6  # both outcomes occur
    torch.testing.assert_close(out.delta, expected)
    torch.testing.assert_close(out.objective_at_end, (expected * w).sum(-1))


def test_restarts_draw_their_starts_in_the_attack_ball():
    # no steps: a restart is its random start, kept where the objective is larger; the
    # objective, |delta|_1, prefers the box's corners (l1 about d eps / 2) to an l2 ball's points
    features = torch.zeros(200, 50)
    delta = feature_pgd(
        lambda x: x.abs().sum(-1),
        features,
        eps=0.1,
        step_size=0.1,
        num_steps=0,
        restarts=1,
        generator=torch.Generator().manual_seed(0),
    ).delta
    assert delta.abs().sum(-1).min() > 1.5  # l2-ball starts of radius 0.1 reach at most 0.71


def test_evaluation_config_is_exactly_the_documented_attack():
    assert PGDConfig.evaluation(0.08) == PGDConfig(0.08, 0.02, 20, "sign", "random", 2, "linf")
    assert PGDConfig.evaluation(0.0).step_size == 1.0
    assert PGDConfig.evaluation(0.1, num_steps=5, restarts=0, norm="l2") == PGDConfig(
        0.1, 0.025, 5, "sign", "random", 0, "l2"
    )


def test_config_run_passes_every_setting_through():
    features = torch.randn(6, 4)
    mask = torch.tensor([True, True, True, False])
    w = torch.tensor([1.0, -2.0, 0.5, 3.0])
    cfg = PGDConfig(0.3, 0.05, 4, "gradient", "random", 1, "l2")

    def objective(x):
        return ((x - features) * w).sum(-1) + ((x - features) ** 2).sum(-1)

    got = cfg.run(objective, features, torch.Generator().manual_seed(3), mask=mask)
    want = feature_pgd(
        objective,
        features,
        eps=0.3,
        step_size=0.05,
        num_steps=4,
        step_rule="gradient",
        start="random",
        restarts=1,
        norm="l2",
        mask=mask,
        generator=torch.Generator().manual_seed(3),
    )
    assert torch.equal(got.delta, want.delta) and torch.equal(
        got.objective_at_end, want.objective_at_end
    )
    assert (got.delta[:, 3] == 0).all()
    nan = torch.tensor([[math.nan, 0.0, 0.0, 0.0]])
    PGDConfig().run(lambda x: x.sum(), nan, check_finite=False)
    with pytest.raises(ValueError, match="NaN"):
        PGDConfig().run(lambda x: x.sum(), nan)


def test_random_starts_keep_the_features_dtype_and_batch_shape():
    generator = torch.Generator().manual_seed(0)
    features = torch.zeros(400, 3, 10, dtype=torch.float64)
    for norm in ("linf", "l2"):
        delta = _random_start(features, generator, norm=norm).delta
        assert delta.dtype == torch.float64
    radii = delta.norm(dim=-1)  # l2: one radius per sample, over the last (10-dim) axis
    assert abs(radii.mean().item() - 0.1 * 10 / 11) < 0.002
    assert (radii[:, 0] != radii[:, 1]).all()
    masked = feature_pgd(
        lambda x: x.sum(-1),
        features,
        eps=0.1,
        step_size=0.1,
        num_steps=1,
        mask=torch.zeros(10, dtype=torch.bool).index_fill(0, torch.tensor([2]), True),
    ).delta
    assert (masked[..., 2] == 0.1).all() and masked.abs().sum() == pytest.approx(0.1 * 1200)


def test_restarts_keep_the_clean_objective_and_name_their_error():
    features = torch.randn(5, 3)
    out = feature_pgd(
        lambda x: x.sum(-1),
        features,
        eps=0.1,
        step_size=0.1,
        num_steps=1,
        restarts=1,
        generator=torch.Generator().manual_seed(0),
    )
    torch.testing.assert_close(out.objective_at_start, features.sum(-1))
    with pytest.raises(ValueError) as error:
        feature_pgd(lambda x: x.sum(), features, eps=0.1, step_size=0.1, num_steps=1, restarts=1)
    assert str(error.value) == "restarts need a per-sample objective of shape (5,), got ()."
    assert PGDConfig.evaluation() == PGDConfig.evaluation(0.05)
    assert PGDConfig.evaluation().eps == 0.05


@pytest.mark.slow
def test_the_evaluation_attack_compiles_into_one_graph_with_random_starts_and_restarts():
    # The metrics' PGD (random start, restarts) traces with fullgraph=True when it draws from the
    # global RNG and skips the host-side finiteness check, and gives the eager perturbation.
    net = torch.nn.Sequential(torch.nn.Linear(6, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2))
    config = PGDConfig.evaluation(eps=0.05, num_steps=5, restarts=2)
    features = torch.randn(8, 6)

    def attack(features):
        clean = net(features).detach()
        objective = lambda x: (net(x) - clean).pow(2).sum(-1)  # noqa: E731
        return config.run(objective, features, check_finite=False).delta

    torch._dynamo.reset()
    compiled = torch.compile(attack, fullgraph=True, backend="aot_eager")
    torch.manual_seed(0)
    expected = attack(features)
    torch.manual_seed(0)
    torch.testing.assert_close(compiled(features), expected)
    assert expected.abs().max() == pytest.approx(0.05)
