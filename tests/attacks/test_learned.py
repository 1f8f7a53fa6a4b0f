import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_frm import PGDConfig
from torchrl_frm.attacks import (
    AttackedPolicy,
    FeatureAdversaryEnv,
    PolicyProbe,
    perturbation_from_action,
)
from torchrl_frm.envs import OBS_DIM, make_driving_env
from torchrl_frm.envs.observation import OBSERVATION_LAYOUT

from linear import td3_linear

EPS = 0.05
LIDAR = torch.zeros(OBS_DIM, dtype=torch.bool)
LIDAR[OBSERVATION_LAYOUT["lidar"]] = True


def linear_victim(seed=0, scale=0.1):
    g = torch.Generator().manual_seed(seed)
    W = scale * torch.randn(2, OBS_DIM, generator=g)
    return W, PolicyProbe(td3_linear(W, torch.randn(OBS_DIM, generator=g), torch.randn(2)))


def driving_env(num_envs=3, seed=1, adversarial_probability=0.0):
    # a few scenes: CAT's adversary rolls its candidates out once per scene, not per reset
    env = make_driving_env(
        "batched",
        num_envs,
        scenario_ids=range(4),
        adversarial_probability=adversarial_probability,
        terminate_on_crash=True,
    )
    env.set_seed(seed)
    return env


@pytest.mark.parametrize("parametrisation", ["perturbation", "direction"])
def test_at_eps_0_the_wrapped_env_steps_as_the_plain_env_with_the_victim(parametrisation):
    _, victim = linear_victim(scale=1.0)  # leaves the road within a few steps: resets too
    plain = driving_env(adversarial_probability=0.5)  # both traffic modes
    wrapped = FeatureAdversaryEnv(
        driving_env(adversarial_probability=0.5), victim, 0.0, parametrisation=parametrisation
    )
    clean = AttackedPolicy(victim, PGDConfig(eps=0.0), "random")
    expected = plain.rollout(25, clean, break_when_any_done=False)
    got = wrapped.rollout(25, break_when_any_done=False)  # random adversary actions
    assert expected["next", "done"].any()
    for key in ("observation", "crashed", "out_of_road", "route_completion", "scenario_id"):
        torch.testing.assert_close(got["next", key], expected["next", key], rtol=0, atol=0)
    torch.testing.assert_close(got["next", "victim_reward"], expected["next", "reward"])
    torch.testing.assert_close(got["next", "reward"], -expected["next", "reward"])
    torch.testing.assert_close(got["next", "victim_action"], expected["action"])


@pytest.mark.parametrize("parametrisation", ["perturbation", "direction"])
@pytest.mark.parametrize("norm", ["linf", "l2"])
@pytest.mark.parametrize("mask", [None, LIDAR], ids=["all", "lidar"])
def test_every_perturbation_lies_in_its_ball(parametrisation, norm, mask):
    _, victim = linear_victim()
    env = FeatureAdversaryEnv(
        driving_env(4), victim, EPS, parametrisation=parametrisation, norm=norm, mask=mask
    )
    td = env.reset()
    for _ in range(5):
        action = 3 * torch.randn(env.action_spec.shape)  # outside [-1, 1] too: clamped
        delta = env.perturbation(td, action)
        size = delta.abs().amax(-1) if norm == "linf" else delta.norm(dim=-1)
        assert (size <= EPS * (1 + 1e-6)).all() and (size > 0).all()
        if mask is not None:
            assert (delta[:, ~mask] == 0).all()
        td = env.rand_step(td.set("action", action.clamp(-1, 1)))["next"].clone()


def test_sa_rl_perturbation_is_the_scaled_action_on_the_perturbable_features():
    action = torch.tensor([[0.5, -2.0, 1.0], [0.0, 0.3, -0.1]])
    mask = torch.tensor([False, True, True, False, True])
    delta = perturbation_from_action(action, 0.1, "linf", mask)
    expected = torch.zeros(2, 5)
    expected[:, mask] = 0.1 * action.clamp(-1, 1)
    torch.testing.assert_close(delta, expected)
    l2 = perturbation_from_action(action, 0.1, "l2")
    clamped = action.clamp(-1, 1)
    torch.testing.assert_close(
        l2, 0.1 * clamped / clamped.norm(dim=-1, keepdim=True).clamp_min(1.0)
    )
    with pytest.raises(ValueError, match="mask keeps 3"):
        perturbation_from_action(torch.zeros(2, 4), 0.1, "linf", mask)


@pytest.mark.parametrize("norm", ["linf", "l2"])
def test_pa_ad_realisation_on_a_linear_victim_is_the_closed_form(norm):
    # mu(f) = W f: <mu(f + delta), d> is maximal at the dual vector of W^T d (masked)
    W, victim = linear_victim()
    realiser = PGDConfig(eps=EPS, step_size=EPS, num_steps=2, norm=norm)
    env = FeatureAdversaryEnv(driving_env(4), victim, EPS, norm=norm, mask=LIDAR, realiser=realiser)
    td = env.reset()
    directions = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-0.6, 0.8], [0.3, -0.2]])
    slope = (directions @ W) * LIDAR
    if norm == "linf":
        expected = EPS * slope.sign()
    else:
        expected = EPS * slope / slope.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(env.perturbation(td, directions), expected)
    stepped = env.step(td.set("action", directions))["next"]
    features = td["observation"] + expected
    torch.testing.assert_close(stepped["victim_action"], features @ W.T)


@pytest.mark.parametrize("parametrisation, mask", [("perturbation", LIDAR), ("direction", None)])
def test_the_adversary_env_passes_check_env_specs(parametrisation, mask):
    _, victim = linear_victim()
    env = FeatureAdversaryEnv(
        driving_env(2), victim, EPS, parametrisation=parametrisation, mask=mask, reward="failure"
    )
    check_env_specs(env, seed=0)
    size = int(LIDAR.sum()) if parametrisation == "perturbation" else 2
    assert env.action_spec.shape == (2, size)


def test_the_failure_reward_counts_episodes_that_end_without_arriving():
    _, victim = linear_victim(scale=2.0)  # a wild driver: it leaves the road
    env = FeatureAdversaryEnv(
        driving_env(4), victim, EPS, parametrisation="perturbation", reward="failure"
    )
    rollout = env.rollout(25, break_when_any_done=False)
    nxt = rollout["next"]
    failed = nxt["done"] & ~nxt["arrived"]
    assert failed.any()
    torch.testing.assert_close(nxt["reward"], failed.float())


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"parametrisation": "noise"}, "parametrisation must be"),
        ({"reward": "return"}, "reward must be"),
        ({"mask": torch.zeros(OBS_DIM, dtype=torch.bool)}, "keeps no feature"),
        ({"mask": torch.ones(3, dtype=torch.bool)}, "mask must have shape"),
        ({"realiser": PGDConfig(eps=0.1)}, "must be the adversary's"),
    ],
)
def test_bad_adversary_settings_raise(kwargs, match):
    _, victim = linear_victim()
    with pytest.raises(ValueError, match=match):
        FeatureAdversaryEnv(driving_env(1), victim, EPS, **kwargs)
