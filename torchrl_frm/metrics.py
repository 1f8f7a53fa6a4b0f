"""Feature-space robustness metrics (the paper's Table II and Fig. 3a), all through one PGD.

Every function takes a trained TorchRL loss module (``TD3Loss``, ``SACLoss`` or their FRM
subclasses: the loss holds the trained Q-ensemble parameters, which the stateful critic module
does not) and a batch of states with the actions taken in them, e.g. a replay-buffer sample.

Definitions, per state ``f`` with buffer action ``a``; ``Q`` is Q head ``qvalue_head`` (head 0,
the head TD3's actor maximises); every ``delta`` is the attack's worst case in
``|delta|_inf <= eps``:

- value deviation (eq. 13): ``|Q(f + delta, a) - Q(f, a)|``, ``delta`` maximising it (PGD runs
  once pushing Q up and once down; the larger change counts). Reported: mean and 95% quantile.
- policy divergence (eq. 14): ``KL(pi(.|f) || pi(.|f + delta))``, ``delta`` maximising it. SAC:
  the closed form between the pre-tanh Normals (tanh is a bijection, so the TanhNormal KL is the
  same). TD3 is deterministic: its distribution is the Gaussian exploration policy
  ``N(mu(f), sigma^2 I)``, so the KL is ``|mu(f) - mu(f + delta)|^2 / (2 sigma^2)``.
- gradient norm (eq. 15): ``|grad_f Q(f, a)|_2`` at the clean features. Reported: mean.
- gradient profile: the mean ``|dQ/df_j|`` of each feature ``j`` over the states (and per block of
  a layout): which features the critic reads, and which it has stopped reading.
- action deviation (eq. 16): ``|mu(f + delta) - mu(f)|_2`` with ``mu`` the deterministic action
  (SAC: the tanh of the Normal's mean) and ``delta`` from ``attack``: ``"action"`` maximises
  ``|mu(f + delta) - mu(f)|^2`` (eq. 16, MAD), ``"critic"`` minimises ``Q(f + delta, mu(f +
  delta))`` (the actor-side FRM objective), and the other attacks of
  [`torchrl_frm.attacks.gradient`][torchrl_frm.attacks.gradient] (where the attacks live;
  their names are re-exported here).

Beside them, [`value_bias`][torchrl_frm.metrics.value_bias] checks the critic against the returns
its policy earns in closed
loop (overestimation, and whether Q tracks the mean or the median of its TD targets).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule

from torchrl_frm.attacks import (
    ActionAttack,
    AttackedPolicy,
    PolicyProbe,
    attack_delta,
    closed_loop_attack_curve,
)
from torchrl_frm.attacks.gradient import require_moving_start
from torchrl_frm.pgd import PGDConfig

__all__ = [
    "ActionAttack",
    "AttackedPolicy",
    "PolicyProbe",
    "action_deviation",
    "action_deviation_curve",
    "attack_delta",
    "closed_loop_attack_curve",
    "gaussian_kl",
    "gradient_norm",
    "gradient_profile",
    "input_gradient",
    "policy_divergence",
    "robustness_metrics",
    "value_bias",
    "value_deviation",
]


def gaussian_kl(mean_p: Tensor, std_p: Tensor, mean_q: Tensor, std_q: Tensor) -> Tensor:
    """``KL(N(mean_p, std_p^2) || N(mean_q, std_q^2))`` summed over the last (action) dim."""
    var_p, var_q = std_p.pow(2), std_q.pow(2)
    kl = torch.log(std_q / std_p) + (var_p + (mean_p - mean_q).pow(2)) / (2 * var_q) - 0.5
    return kl.sum(-1)


def _check_batch(batch: TensorDictBase) -> None:
    if batch.ndim < 1 or batch.batch_size.numel() == 0:
        raise ValueError(f"need a non-empty batch of states, got batch_size {batch.batch_size}.")


def value_deviation(
    probe: PolicyProbe, batch: TensorDictBase, config: PGDConfig, mask: Tensor | None = None
) -> Tensor:
    """Per-state worst-case ``|Q(f + delta, a) - Q(f, a)|`` (eq. 13), shape ``[*batch]``.

    ``mask``: optional boolean ``[feature_dim]``, the features the attack may perturb.
    """
    features = probe.features(batch)
    action = batch.get(probe.action_key)
    with torch.no_grad():
        clean = probe.qvalue(batch, features, action)
    deviations = []
    for sign in (1.0, -1.0):
        delta = config.run(
            lambda f, s=sign: s * probe.qvalue(batch, f, action), features, mask=mask
        ).delta
        with torch.no_grad():
            deviations.append((probe.qvalue(batch, features + delta, action) - clean).abs())
    return torch.maximum(*deviations)


def policy_divergence(
    probe: PolicyProbe, batch: TensorDictBase, config: PGDConfig, mask: Tensor | None = None
) -> Tensor:
    """Per-state worst-case ``KL(pi(.|f) || pi(.|f + delta))`` (eq. 14), shape ``[*batch]``."""
    require_moving_start(config, "the policy KL")
    features = probe.features(batch)
    with torch.no_grad():
        mean, std = probe.normal(batch, features)

    def kl(feature: Tensor) -> Tensor:
        return gaussian_kl(mean, std, *probe.normal(batch, feature))

    delta = config.run(kl, features, mask=mask).delta
    with torch.no_grad():
        return kl(features + delta)


def input_gradient(probe: PolicyProbe, batch: TensorDictBase) -> Tensor:
    """Per-state ``grad_f Q(f, a)`` at the clean features, shape ``[*batch, feature_dim]``."""
    features = probe.features(batch).requires_grad_(True)
    with torch.enable_grad():
        q = probe.qvalue(batch, features, batch.get(probe.action_key))
        (grad,) = torch.autograd.grad(q.sum(), features)
    return grad


def gradient_norm(probe: PolicyProbe, batch: TensorDictBase) -> Tensor:
    """Per-state ``|grad_f Q(f, a)|_2`` at the clean features (eq. 15), shape ``[*batch]``."""
    return input_gradient(probe, batch).norm(dim=-1)


def gradient_profile(
    loss: LossModule,
    batch: TensorDictBase,
    layout: Mapping[str, slice] | None = None,
    dead_below: float = 0.05,
    **probe_kwargs,
) -> dict:
    """Which features the critic reads: mean ``|dQ/df_j|`` per feature over the states.

    Args:
        loss: the trained loss module (TD3 or SAC, plain or FRM).
        batch: states with the actions taken in them, ``batch_size=[N]``.
        layout: optional ``{block name: slice of the feature vector}`` (the driving env's
            ``OBSERVATION_LAYOUT``): adds each block's mean over its features.
        dead_below: a feature whose mean ``|dQ/df_j|`` is below this counts as dead (Q units per
            feature unit; the features of the driving env are in [0, 1]).
        **probe_kwargs: [`PolicyProbe`][torchrl_frm.attacks.PolicyProbe] keyword arguments
            (``qvalue_head``, ...).

    Returns:
        ``per_feature`` (list of ``feature_dim`` floats), ``blocks`` (``{name: float}``, empty
        without a layout), ``dead_features`` (int), ``l1_over_l2`` (mean over states of
        ``|grad|_1 / |grad|_2``: how many features the gradient spreads over, 1 to
        ``sqrt(feature_dim)``) and ``num_states``.
    """
    _check_batch(batch)
    grad = input_gradient(PolicyProbe(loss, **probe_kwargs), batch).flatten(0, -2)
    per_feature = grad.abs().mean(0)
    blocks = {} if layout is None else {n: per_feature[s].mean().item() for n, s in layout.items()}
    ratio = grad.abs().sum(-1) / grad.norm(dim=-1).clamp_min(1e-12)
    return {
        "per_feature": per_feature.tolist(),
        "blocks": blocks,
        "dead_features": int((per_feature < dead_below).sum()),
        "l1_over_l2": ratio.mean().item(),
        "num_states": grad.shape[0],
    }


def action_deviation(
    probe: PolicyProbe,
    batch: TensorDictBase,
    config: PGDConfig,
    attack: ActionAttack = "action",
    generator: torch.Generator | None = None,
    mask: Tensor | None = None,
    critic: PolicyProbe | None = None,
) -> Tensor:
    """Per-state ``|mu(f + delta) - mu(f)|_2`` under ``attack`` (eq. 16), shape ``[*batch]``."""
    delta = attack_delta(probe, batch, config, attack, generator, mask, critic)
    features = probe.features(batch)
    with torch.no_grad():
        clean = probe.action(batch, features)
        return (probe.action(batch, features + delta) - clean).norm(dim=-1)


def robustness_metrics(
    loss: LossModule,
    batch: TensorDictBase,
    eps: float = 0.05,
    config: PGDConfig | None = None,
    mask: Tensor | None = None,
    **probe_kwargs,
) -> dict:
    """All of Table II's columns (plus the action deviation) for a trained policy.

    Args:
        loss: the trained loss module (TD3 or SAC, plain or FRM).
        batch: states with the actions taken in them, ``batch_size=[N]``.
        eps: the l_inf radius of every attack.
        config: the attack; [`PGDConfig.evaluation`][torchrl_frm.pgd.PGDConfig.evaluation] at
            ``eps`` by default.
        mask: optional boolean ``[feature_dim]``: the features every attack may perturb (the
            gradient norm stays the full one).
        **probe_kwargs: passed to [`PolicyProbe`][torchrl_frm.attacks.PolicyProbe] (``qvalue_head``,
            ``td3_sigma``, ...).

    Returns:
        A dict: ``value_deviation_mean``, ``value_deviation_q95``, ``policy_kl_mean``,
        ``grad_norm_mean``, ``action_deviation_mean`` (floats), ``num_states``, and ``attack``
        (the PGD settings used, with ``td3_sigma`` for TD3's KL).
    """
    _check_batch(batch)
    config = PGDConfig.evaluation(eps) if config is None else config
    probe = PolicyProbe(loss, **probe_kwargs)
    value = value_deviation(probe, batch, config, mask).flatten()
    attack = asdict(config)
    if not probe.stochastic:
        attack["td3_sigma"] = probe.td3_sigma
    return {
        "value_deviation_mean": value.mean().item(),
        "value_deviation_q95": torch.quantile(value, 0.95).item(),
        "policy_kl_mean": policy_divergence(probe, batch, config, mask).mean().item(),
        "grad_norm_mean": gradient_norm(probe, batch).mean().item(),
        "action_deviation_mean": action_deviation(probe, batch, config, mask=mask).mean().item(),
        "num_states": value.numel(),
        "attack": attack,
    }


def action_deviation_curve(
    loss: LossModule,
    batch: TensorDictBase,
    eps_values: Sequence[float],
    attack: ActionAttack = "critic",
    config_for_eps: Callable[[float], PGDConfig] = PGDConfig.evaluation,
    **probe_kwargs,
) -> list[dict]:
    """Mean action deviation as a function of eps (Fig. 3a): one dict per eps value.

    Each dict holds ``eps``, ``action_deviation_mean``, ``action_deviation_sq_mean`` (the eq. 16
    objective) and the ``attack`` used (its name and PGD settings).
    """
    _check_batch(batch)
    probe = PolicyProbe(loss, **probe_kwargs)
    curve = []
    for eps in eps_values:
        config = config_for_eps(eps)
        deviation = action_deviation(probe, batch, config, attack)
        curve.append(
            {
                "eps": float(eps),
                "action_deviation_mean": deviation.mean().item(),
                "action_deviation_sq_mean": deviation.pow(2).mean().item(),
                "attack": {"name": attack, **asdict(config)},
            }
        )
    return curve


def _first_episode_mask(done: Tensor) -> Tensor:
    """``[*env_batch, time]`` bool: the steps up to and including each row's first ``done``."""
    before = done.cumsum(-1) - done.long()
    return before == 0


def value_bias(
    env: EnvBase,
    loss: LossModule,
    *,
    gamma: float,
    max_steps: int = 1000,
    truncation_is_terminal: bool = True,
    **probe_kwargs,
) -> dict[str, float]:
    """How far the critic's values are from what its own policy earns, on its own trajectories.

    Runs one clean episode per sub-environment of ``env`` with the deterministic policy and
    compares, at every state ``f_t`` of an episode that ended within ``max_steps``, Q head
    ``qvalue_head`` (0) at the action taken with

    - the discounted return-to-go ``G_t = sum_k gamma^k r_{t+k}`` to the episode's end
      (``value_bias = Q(f_t, a_t) - G_t``; positive: the critic overestimates), and
    - the one-step Bellman target ``y_t = r_t + gamma (1 - d_t) Q(f_{t+1}, mu(f_{t+1}))``
      (``td_residual = Q(f_t, a_t) - y_t``, with ``d_t`` the end flag). A critic fit to the mean of
      its targets has mean residual near 0; one fit nearer their median has a mean residual
      away from 0 with a median near 0, the sign of a skewed target (rare crashes).

    Args:
        env: a batched env with ``("next", "done")`` and ``("next", "terminated")``.
        loss: a trained ``TD3Loss`` / ``SACLoss`` (or FRM subclass).
        gamma: the discount the critic was trained with.
        max_steps: the rollout length; episodes still running at its end are left out.
        truncation_is_terminal: ``True`` when the critic was trained with time-outs as the task's
            end (``env.timeout_terminal``); with ``False`` only episodes that ended by
            ``terminated`` count, and a truncated step bootstraps.
        **probe_kwargs: [`PolicyProbe`][torchrl_frm.attacks.PolicyProbe] keyword arguments.

    Returns:
        ``q_mean``, ``return_mean``, ``value_bias_mean``, ``value_bias_median``,
        ``td_residual_mean``, ``td_residual_median`` (over the counted states), ``states`` and
        ``episodes`` (counted).
    """
    if not 0 <= gamma <= 1:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}.")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}.")
    probe = PolicyProbe(loss, **probe_kwargs)
    policy = AttackedPolicy(probe, PGDConfig(eps=0.0), "random")
    with torch.no_grad():
        rollout = env.rollout(
            max_steps, policy, break_when_any_done=False, break_when_all_done=True
        )
        q = probe.qvalue(rollout, probe.features(rollout), rollout.get(probe.action_key))
        nxt = rollout.get("next")
        next_features = probe.features(nxt)
        next_q = probe.qvalue(nxt, next_features, probe.action(nxt, next_features))
    reward = rollout.get(("next", "reward")).squeeze(-1)
    done = rollout.get(("next", "done")).squeeze(-1)
    end = done if truncation_is_terminal else rollout.get(("next", "terminated")).squeeze(-1)
    returns = torch.zeros_like(reward)
    running = torch.zeros_like(reward[..., 0])
    for t in reversed(range(reward.shape[-1])):
        running = reward[..., t] + gamma * (~done[..., t]).to(reward.dtype) * running
        returns[..., t] = running
    first = _first_episode_mask(done)
    ended = (first & done & end).any(-1, keepdim=True)  # the first episode ended, and counts
    counted = first & ended
    if not counted.any():
        raise ValueError(f"no episode ended within max_steps={max_steps}: nothing to compare.")
    residual = q - (reward + gamma * (~end).to(reward.dtype) * next_q)
    bias = (q - returns)[counted]
    residual = residual[counted]
    return {
        "q_mean": q[counted].mean().item(),
        "return_mean": returns[counted].mean().item(),
        "value_bias_mean": bias.mean().item(),
        "value_bias_median": bias.median().item(),
        "td_residual_mean": residual.mean().item(),
        "td_residual_median": residual.median().item(),
        "states": int(counted.sum()),
        "episodes": int(ended.sum()),
    }
