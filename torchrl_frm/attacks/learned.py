"""A learned adversary's MDP: an env whose agent perturbs a frozen victim's features.

The adversary observes the clean state, chooses a perturbation of the victim's features in the
ball (l_inf or l2, radius ``eps``, optional feature mask), and the frozen victim acts on the
perturbed features in the wrapped driving env. Two parametrisations of the adversary's action:

- ``"perturbation"`` (SA-RL, Zhang et al., ICLR 2021): the action ``a in [-1, 1]^k`` is the
  perturbation itself, one entry per perturbable feature: ``delta = eps * a`` (l_inf), or ``a``
  scaled into the l2 ball (``eps * a / max(1, |a|_2)``).
- ``"direction"`` (PA-AD, Sun et al., ICLR 2022): the action ``a in [-1, 1]^action_dim`` is a
  direction in the victim's action space; a PGD on the features realises it, maximising
  ``<mu(f + delta), a>`` (`torchrl_frm.attacks.gradient`'s ``"directed"`` attack). The
  adversary's problem is then as small as the victim's action space, whatever the feature size.

Train it with any TorchRL continuous-control loss (the project uses TD3: ``frm_recipes.adversary``).
"""

from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Unbounded
from torchrl.envs import EnvBase

from torchrl_frm.attacks.gradient import attack_delta
from torchrl_frm.attacks.probe import PolicyProbe
from torchrl_frm.pgd import Norm, PGDConfig, check_feature_mask

Parametrisation = Literal["perturbation", "direction"]
AdversaryReward = Literal["victim", "failure"]
PARAMETRISATIONS = ("perturbation", "direction")
ADVERSARY_REWARDS = ("victim", "failure")


def perturbation_from_action(
    action: Tensor, eps: float, norm: Norm = "linf", mask: Tensor | None = None
) -> Tensor:
    """SA-RL's map from an action ``[*B, k]`` in ``[-1, 1]`` to a perturbation in the ball.

    ``k`` is the number of perturbable features (``mask.sum()``, or the feature size without a
    mask: ``mask`` then has ``[feature_dim]`` entries and the result ``[*B, feature_dim]``, zero
    where masked out). The action is clamped to ``[-1, 1]`` first.
    """
    action = action.clamp(-1.0, 1.0)
    if norm == "linf":
        small = eps * action
    elif norm == "l2":
        small = eps * action / action.norm(dim=-1, keepdim=True).clamp_min(1.0)
    else:
        raise ValueError(f"norm must be 'linf' or 'l2', got {norm!r}.")
    if mask is None:
        return small
    if action.shape[-1] != int(mask.sum()):
        raise ValueError(
            f"the action has {action.shape[-1]} entries, the mask keeps {int(mask.sum())} features."
        )
    delta = small.new_zeros(*small.shape[:-1], mask.numel())
    delta[..., mask.to(small.device)] = small
    return delta


def adversary_perturbation(
    victim: PolicyProbe,
    tensordict: TensorDictBase,
    action: Tensor,
    parametrisation: Parametrisation,
    realiser: PGDConfig,
    mask: Tensor | None = None,
) -> Tensor:
    """The perturbation ``[*B, feature_dim]`` of ``victim``'s features an adversary's action picks.

    ``action``: ``[*B, k]`` in ``[-1, 1]`` (see the module for the two parametrisations);
    ``realiser``: the ball (its ``eps`` and ``norm``) and, for ``"direction"``, PA-AD's PGD.
    At ``realiser.eps == 0`` the perturbation is zero.
    """
    if realiser.eps == 0:
        return torch.zeros_like(victim.features(tensordict))
    if parametrisation == "perturbation":
        return perturbation_from_action(action, realiser.eps, realiser.norm, mask)
    return attack_delta(victim, tensordict, realiser, "directed", mask=mask, direction=action)


class FeatureAdversaryEnv(EnvBase):
    """``env`` driven by a frozen ``victim`` whose features an adversary (the agent) perturbs.

    Args:
        env: a driving env of this package, batch size ``[N]`` (any backend).
        victim: the frozen victim ([`PolicyProbe`][torchrl_frm.attacks.PolicyProbe]); it acts
            with its deterministic action on the perturbed features.
        eps: the ball's radius in feature units (0: the victim drives unattacked).
        parametrisation: ``"perturbation"`` (SA-RL) or ``"direction"`` (PA-AD); see the module.
        norm: ``"linf"`` or ``"l2"``.
        mask: optional boolean ``[feature_dim]``: the features the adversary may perturb.
        reward: ``"victim"``: the victim's reward negated (zero-sum: the optimal adversary of
            SA-RL and PA-AD minimises the victim's return); ``"failure"``: 1 on the step an
            episode ends without arriving (a crash that ends it, off road, time-out), else 0.
        realiser: PA-AD's PGD (default: `PGDConfig.evaluation` at ``eps``, ``norm``); its
            ``eps`` and ``norm`` must be ``eps`` and ``norm``.

    Keys: the wrapped env's (the adversary observes the clean ``observation``), plus
    ``victim_action`` (the victim's action, ``[action_dim]``) and ``victim_reward`` (``[1]``,
    the wrapped env's reward). ``action``: the adversary's, ``[k]`` in ``[-1, 1]``.
    """

    def __init__(
        self,
        env: EnvBase,
        victim: PolicyProbe,
        eps: float,
        *,
        parametrisation: Parametrisation = "direction",
        norm: Norm = "linf",
        mask: Tensor | None = None,
        reward: AdversaryReward = "victim",
        realiser: PGDConfig | None = None,
    ) -> None:
        if parametrisation not in PARAMETRISATIONS:
            raise ValueError(
                f"parametrisation must be one of {PARAMETRISATIONS}, got {parametrisation!r}."
            )
        if reward not in ADVERSARY_REWARDS:
            raise ValueError(f"reward must be one of {ADVERSARY_REWARDS}, got {reward!r}.")
        if len(env.batch_size) != 1:
            raise ValueError(f"env must have batch size [N], got {tuple(env.batch_size)}.")
        realiser = PGDConfig.evaluation(eps, norm=norm) if realiser is None else realiser
        if realiser.eps != eps or realiser.norm != norm:
            raise ValueError(
                f"the realiser's ball (eps {realiser.eps}, {realiser.norm}) must be the "
                f"adversary's (eps {eps}, {norm})."
            )
        super().__init__(device=env.device, batch_size=env.batch_size)
        feature_spec = env.observation_spec[victim.feature_key]
        feature_dim = feature_spec.shape[-1]
        check_feature_mask(mask, torch.empty(feature_dim))  # validates: a boolean [feature_dim]
        self.mask = None if mask is None else mask.clone()
        if self.mask is not None and not self.mask.any():
            raise ValueError("the mask keeps no feature: the adversary could not act.")
        self.env, self.victim, self.eps, self.norm = env, victim, float(eps), norm
        self.parametrisation, self.reward_kind, self.realiser = parametrisation, reward, realiser
        victim_spec = env.action_spec
        if parametrisation == "perturbation":
            size = feature_dim if mask is None else int(mask.sum())
        else:
            size = victim_spec.shape[-1]
        shape = (*env.batch_size, size)
        self.action_spec = Bounded(-1.0, 1.0, shape, dtype=torch.float32, device=self.device)
        observation_spec = env.observation_spec.clone()
        observation_spec["victim_action"] = victim_spec.clone()
        observation_spec["victim_reward"] = Unbounded(
            (*env.batch_size, 1), dtype=torch.float32, device=self.device
        )
        self.observation_spec = observation_spec
        self.reward_spec = env.reward_spec.clone()
        self.done_spec = env.done_spec.clone()

    def perturbation(self, tensordict: TensorDictBase, action: Tensor) -> Tensor:
        """The victim's feature perturbation ``[N, feature_dim]`` that ``action`` chooses."""
        return adversary_perturbation(
            self.victim, tensordict, action, self.parametrisation, self.realiser, self.mask
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        out = self.env.reset(None if tensordict is None else tensordict.clone(False))
        out = out.select(*self.observation_spec.keys(True, True), *self.done_keys, strict=False)
        spec = self.observation_spec
        return out.update(
            {key: spec[key].zero() for key in ("victim_action", "victim_reward")}, inplace=False
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        features = self.victim.features(tensordict)
        delta = self.perturbation(tensordict, tensordict["action"])
        with torch.no_grad():
            victim_action = self.victim.action(tensordict, features + delta)
        request = tensordict.exclude("action", *self.done_keys).set(
            self.env.action_key, victim_action
        )
        out = self.env.step(request).get("next")
        victim_reward = out.get("reward")
        if self.reward_kind == "victim":
            reward = -victim_reward
        else:
            failed = out.get("done") & ~out.get("arrived")
            reward = failed.to(victim_reward.dtype)
        out = out.select(*self.observation_spec.keys(True, True), *self.done_keys, strict=False)
        return out.update(
            TensorDict(
                victim_action=victim_action,
                victim_reward=victim_reward,
                reward=reward,
                batch_size=self.batch_size,
                device=self.device,
            )
        )

    def _set_seed(self, seed: int | None) -> None:
        self.env.set_seed(seed)

    def set_adversarial_probability(self, probability: float) -> None:
        """Pass CAT's traffic schedule to the wrapped env."""
        self.env.set_adversarial_probability(probability)
