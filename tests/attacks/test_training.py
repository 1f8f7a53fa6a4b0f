"""LearnedFeatureAttack: which rows it perturbs, by how much, and what it leaves as it was."""

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_frm import PGDConfig
from torchrl_frm.attacks import PolicyProbe
from torchrl_frm.attacks.training import LearnedFeatureAttack
from torchrl_frm.envs import OBS_DIM, make_driving_env

from linear import td3_linear

EPS = 0.05


class Constant(nn.Module):
    """The adversary that always picks ``direction``, whatever the state."""

    def __init__(self, direction):
        super().__init__()
        self.register_buffer("direction", torch.as_tensor(direction, dtype=torch.float32))

    def forward(self, observation):
        return self.direction.expand(*observation.shape[:-1], -1)


def linear_victim(seed=0, scale=0.1):
    g = torch.Generator().manual_seed(seed)
    W = scale * torch.randn(2, OBS_DIM, generator=g)
    return W, PolicyProbe(td3_linear(W, torch.randn(OBS_DIM, generator=g), torch.randn(2)))


def driving_env(num_envs=4, seed=1):
    env = make_driving_env(
        "batched",
        num_envs,
        scenario_ids=range(4),
        adversarial_probability=0.5,
        terminate_on_crash=True,
    )
    env.set_seed(seed)
    return env


def attacked_env(attacked, direction=(1.0, 0.0), eps=EPS, noise=0.0, victim=None, seed=1):
    victim = linear_victim()[1] if victim is None else victim
    adversary = TensorDictModule(Constant(direction), in_keys=["observation"], out_keys=["action"])
    realiser = PGDConfig(eps=eps, step_size=eps if eps > 0 else 1.0, num_steps=2)
    attack = LearnedFeatureAttack(
        victim,
        adversary,
        torch.tensor(attacked),
        realiser,
        noise=noise,
        generator=torch.Generator().manual_seed(0),
    )
    return TransformedEnv(driving_env(len(attacked), seed), attack)


def test_only_the_attacked_rows_move_by_the_closed_form_push():
    # mu(f) = W f: PA-AD's push along d is eps * sign(W^T d) on every feature
    W, victim = linear_victim()
    direction = torch.tensor([0.6, -0.8])
    env = attacked_env([True, False, True, False], direction, victim=victim)
    rollout = env.rollout(12, break_when_any_done=False)  # resets on the way: leaves the road
    expected = EPS * (direction @ W).sign()
    for td in (rollout, rollout["next"]):
        delta = td["observation"] - td["clean_observation"]
        torch.testing.assert_close(delta[[0, 2]], expected.expand_as(delta[[0, 2]]))
        assert torch.equal(delta[[1, 3]], torch.zeros_like(delta[[1, 3]]))
        assert td["attacked"][:, 0, 0].tolist() == [True, False, True, False]
        assert torch.equal(
            td["adversary_action"][[1, 3]], torch.zeros_like(td["adversary_action"][[1, 3]])
        )
        torch.testing.assert_close(td["adversary_action"][[0, 2]], direction.expand(2, 12, 2))


def test_clean_observations_are_the_plain_envs_and_eps_0_changes_nothing():
    _, victim = linear_victim()
    probe_policy = TensorDictModule(  # hard steering: off the road within a few steps, resets
        lambda obs: torch.tensor([0.3, 0.9]).expand(*obs.shape[:-1], 2),
        in_keys=["observation"],
        out_keys=["action"],
    )
    plain = driving_env(3).rollout(30, probe_policy, break_when_any_done=False)
    attacked = attacked_env([True, True, False], eps=EPS, victim=victim)
    got = attacked.rollout(30, probe_policy, break_when_any_done=False)
    assert plain["next", "done"].any()
    torch.testing.assert_close(got["next", "clean_observation"], plain["next", "observation"])
    torch.testing.assert_close(got["clean_observation"], plain["observation"])
    assert not torch.equal(got["observation"][:2], plain["observation"][:2])
    zero = attacked_env([True, True, False], eps=0.0, victim=victim)
    same = zero.rollout(30, probe_policy, break_when_any_done=False)
    assert torch.equal(same["next", "observation"], plain["next", "observation"])


def test_a_partial_reset_attacks_only_the_rows_it_resets():
    W, victim = linear_victim()
    env = attacked_env([True, True], (1.0, 0.0), victim=victim)
    td = env.reset()
    before = td["observation"].clone()
    td["_reset"] = torch.tensor([[False], [True]])
    again = env.reset(td)
    assert torch.equal(again["observation"][0], before[0])
    torch.testing.assert_close(
        again["observation"][1] - again["clean_observation"][1], EPS * W[0].sign()
    )


def test_exploration_noise_comes_from_its_generator_and_stays_in_the_action_box():
    def draws():
        torch.manual_seed(0)  # the random victim actions of rollout(): the same episodes
        env = attacked_env([True, True, True], (0.95, -0.95), noise=0.5)
        return env.rollout(5, break_when_any_done=False)["adversary_action"]

    first = draws()
    assert torch.equal(draws(), first)
    assert first.abs().max() <= 1.0 and (first != torch.tensor([0.95, -0.95])).all()


def test_the_attacked_env_passes_check_env_specs():
    check_env_specs(attacked_env([True, False]), seed=0)


def test_bad_inputs_raise():
    _, victim = linear_victim()
    adversary = TensorDictModule(Constant((1.0, 0.0)), in_keys=["observation"], out_keys=["action"])
    realiser = PGDConfig(eps=EPS)
    with pytest.raises(ValueError, match="boolean"):
        LearnedFeatureAttack(victim, adversary, torch.tensor([1, 0]), realiser)
    with pytest.raises(ValueError, match="parametrisation"):
        LearnedFeatureAttack(victim, adversary, torch.tensor([True]), realiser, parametrisation="x")
    with pytest.raises(ValueError, match="noise"):
        LearnedFeatureAttack(victim, adversary, torch.tensor([True]), realiser, noise=-1.0)
    victim.feature_key = "latent"
    with pytest.raises(ValueError, match="'observation'"):
        LearnedFeatureAttack(victim, adversary, torch.tensor([True]), realiser)
