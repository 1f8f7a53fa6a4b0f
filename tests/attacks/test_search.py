import pytest
import torch

from torchrl_frm.attacks import corner_search


def test_corner_search_finds_the_best_corner_of_a_linear_objective():
    # 3 features: 8 corners, 256 draws cover them all; the best is eps * sign(w)
    w = torch.tensor([[1.0, -2.0, 0.5], [-1.0, 0.1, 3.0]])
    features = torch.zeros(2, 3)
    gen = torch.Generator().manual_seed(0)
    delta, value = corner_search(lambda f: (f * w).sum(-1), features, 0.1, 256, generator=gen)
    torch.testing.assert_close(delta, 0.1 * w.sign())
    torch.testing.assert_close(value, 0.1 * w.abs().sum(-1))


def test_corner_search_keeps_masked_features_at_zero_and_improves_with_samples():
    g = torch.Generator().manual_seed(1)
    w = torch.randn(16, 12, generator=g)
    mask = torch.arange(12) % 3 == 0
    objective = lambda f: (f * w).sum(-1)  # noqa: E731
    few, few_value = corner_search(objective, torch.zeros(16, 12), 0.2, 1, mask=mask)
    many, many_value = corner_search(objective, torch.zeros(16, 12), 0.2, 200, mask=mask)
    assert (few[:, ~mask] == 0).all() and (many[:, ~mask] == 0).all()
    assert (many.abs()[:, mask] == 0.2).all()
    torch.testing.assert_close(many_value, objective(many))
    assert (many_value >= few_value).all() and (many_value > few_value).any()


@pytest.mark.parametrize("eps, samples", [(0.0, 4), (0.1, 0)])
def test_corner_search_refuses_bad_settings(eps, samples):
    with pytest.raises(ValueError):
        corner_search(lambda f: f.sum(-1), torch.zeros(2, 3), eps, samples)
