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
  delta))`` (the actor-side FRM objective), ``"transfer"`` does the same with another critic
  (one that did not train with this policy, e.g. a cat run of another seed: a miscalibrated own
  critic cannot blunt it), ``"random"`` draws ``delta`` uniformly in the ball.

Beside them, [`value_bias`][torchrl_frm.metrics.value_bias] checks the critic against the returns
its policy earns in closed
loop (overestimation, and whether Q tracks the mean or the median of its TD targets).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule, SACLoss, TD3Loss

from torchrl_frm.objectives._frm import _infer_feature_key
from torchrl_frm.pgd import PGDConfig

ActionAttack = Literal["action", "critic", "transfer", "random"]
_ACTION_ATTACKS = ("action", "critic", "transfer", "random")


class PolicyProbe:
    """Frozen functions of the feature tensor, read off a trained TD3 or SAC loss module.

    Args:
        loss: a ``TD3Loss`` / ``SACLoss`` (or FRM subclass) holding the trained parameters.
        feature_key: the feature entry; the loss's own (FRM losses) or inferred by default.
        qvalue_head: which Q head is "the critic" for value metrics.
        td3_sigma: std of TD3's Gaussian exploration policy, used for its KL (CAT: 0.1).

    Attributes:
        stochastic: ``True`` for SAC.
    """

    def __init__(
        self,
        loss: LossModule,
        *,
        feature_key=None,
        qvalue_head: int = 0,
        td3_sigma: float = 0.1,
    ) -> None:
        if not isinstance(loss, (TD3Loss, SACLoss)):
            raise ValueError(f"expected a TD3Loss or SACLoss, got {type(loss).__name__}.")
        if not 0 <= qvalue_head < loss.num_qvalue_nets:
            raise ValueError(
                f"qvalue_head must be in [0, {loss.num_qvalue_nets}), got {qvalue_head}."
            )
        if not td3_sigma > 0:
            raise ValueError(f"td3_sigma must be > 0, got {td3_sigma}.")
        self.loss = loss
        self.stochastic = isinstance(loss, SACLoss)
        self.td3_sigma = float(td3_sigma)
        keys = loss.tensor_keys
        if feature_key is None:
            feature_key = getattr(keys, "feature", None) or _infer_feature_key(
                loss.actor_network, loss.qvalue_network, keys.action
            )
        self.feature_key = feature_key
        self.action_key = keys.action
        self.value_key = keys.state_action_value
        self._actor_params = loss.actor_network_params.detach()
        self._q_params = loss.qvalue_network_params.detach()[qvalue_head]

    def features(self, batch: TensorDictBase) -> Tensor:
        """The clean features of ``batch`` (the encoder's output when the loss has one)."""
        encoder = getattr(self.loss, "encoder_network", None)
        if encoder is not None:
            with (
                torch.no_grad(),
                self.loss.encoder_network_params.to_module(encoder, preserve_module_state=False),
            ):
                return encoder(batch.clone(False)).get(self.feature_key)
        features = batch.get(self.feature_key, None)
        if features is None:
            raise ValueError(f"the batch has no feature entry {self.feature_key!r}.")
        return features.detach()

    def _at(self, batch: TensorDictBase, feature: Tensor) -> TensorDictBase:
        td = batch.clone(False)
        td.set(self.feature_key, feature)
        return td

    def qvalue(self, batch: TensorDictBase, feature: Tensor, action: Tensor) -> Tensor:
        """``Q(feature, action)``, shape ``[*batch]``."""
        td = self._at(batch, feature)
        td.set(self.action_key, action)
        with self._q_params.to_module(self.loss.qvalue_network, preserve_module_state=False):
            return self.loss.qvalue_network(td).get(self.value_key).squeeze(-1)

    def _policy_output(self, batch: TensorDictBase, feature: Tensor):
        td = self._at(batch, feature)
        with (
            self._actor_params.to_module(self.loss.actor_network, preserve_module_state=False),
            set_exploration_type(ExplorationType.DETERMINISTIC),
        ):
            if self.stochastic:
                dist = self.loss.actor_network.get_dist(td)
                return dist, dist.deterministic_sample
            return None, self.loss.actor_network(td).get(self.action_key)

    def action(self, batch: TensorDictBase, feature: Tensor) -> Tensor:
        """The deterministic action ``mu(feature)``, shape ``[*batch, action_dim]``."""
        return self._policy_output(batch, feature)[1]

    def normal(self, batch: TensorDictBase, feature: Tensor) -> tuple[Tensor, Tensor]:
        """The policy's Gaussian ``(mean, std)``: SAC's pre-tanh Normal, TD3's exploration one."""
        dist, action = self._policy_output(batch, feature)
        if dist is None:
            return action, torch.full_like(action, self.td3_sigma)
        return dist.loc, dist.scale.expand_as(dist.loc)


def gaussian_kl(mean_p: Tensor, std_p: Tensor, mean_q: Tensor, std_q: Tensor) -> Tensor:
    """``KL(N(mean_p, std_p^2) || N(mean_q, std_q^2))`` summed over the last (action) dim."""
    var_p, var_q = std_p.pow(2), std_q.pow(2)
    kl = torch.log(std_q / std_p) + (var_p + (mean_p - mean_q).pow(2)) / (2 * var_q) - 0.5
    return kl.sum(-1)


def _require_moving_start(config: PGDConfig, metric: str) -> None:
    if config.start != "random":
        raise ValueError(
            f"{metric} is minimal at delta = 0, where its gradient vanishes: a zero-start PGD "
            "never moves. Use a random start (PGDConfig.evaluation does)."
        )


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
    _require_moving_start(config, "the policy KL")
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
        **probe_kwargs: [`PolicyProbe`][torchrl_frm.metrics.PolicyProbe] keyword arguments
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


def attack_delta(
    probe: PolicyProbe,
    batch: TensorDictBase,
    config: PGDConfig,
    attack: ActionAttack,
    generator: torch.Generator | None = None,
    mask: Tensor | None = None,
    critic: PolicyProbe | None = None,
    radii: Tensor | None = None,
) -> Tensor:
    """The perturbation of ``attack`` (see the module docstring) on ``batch``.

    ``critic``: the probe whose Q the ``"transfer"`` attack lowers (required for it); the
    ``"critic"`` attack lowers ``probe``'s own.

    ``"random"`` is uniform in the l_inf ball (``config.norm`` is not read); ``mask``: optional
    boolean ``[feature_dim]``, the features the attack may perturb. ``generator``, if given,
    lives on the features' device, for every attack (PGD's random starts draw there too).

    ``radii``: optional per-sample radii, shape ``batch.shape``: sample ``i`` is attacked in the
    ball of radius ``radii[i]``, with ``config``'s steps and start scaled by ``radii[i] /
    config.eps`` (so every eps of an attack runs in one batch: ``config`` at ``radii[i]`` and
    this agree in distribution). Sign steps are scale-free, which makes this exact for them;
    ``config.step_rule`` must be ``"sign"`` and ``config.eps > 0``. A radius 0 gives
    ``delta = 0``.
    """
    if attack not in _ACTION_ATTACKS:
        raise ValueError(f"attack must be one of {_ACTION_ATTACKS}, got {attack!r}.")
    features = probe.features(batch)
    scale = None if radii is None else _radius_scale(radii, config, features)
    if attack == "random":
        noise = torch.rand(
            features.shape, generator=generator, dtype=features.dtype, device=features.device
        )
        delta = (2 * noise - 1) * config.eps
        delta = delta if mask is None else delta * mask.to(delta.device)
        return delta if scale is None else delta * scale
    if attack == "action":
        _require_moving_start(config, "the action deviation")
        with torch.no_grad():
            clean = probe.action(batch, features)

        def objective(feature: Tensor) -> Tensor:
            return (probe.action(batch, feature) - clean).pow(2).sum(-1)

    else:
        if attack == "transfer" and critic is None:
            raise ValueError("the transfer attack needs critic=PolicyProbe(another_loss).")
        judge = probe if attack == "critic" else critic

        def objective(feature: Tensor) -> Tensor:
            return -judge.qvalue(batch, feature, probe.action(batch, feature))

    if scale is None:
        return config.run(objective, features, generator=generator, mask=mask).delta
    # PGD on u in config's ball, the attacked features f + scale * u: sign(grad_u) is
    # sign(grad_delta), so each row takes the steps of its own ball
    unit = config.run(
        lambda u: objective(features + scale * u),
        torch.zeros_like(features),
        generator=generator,
        mask=mask,
    ).delta
    return unit * scale


def _check_radii(radii: Tensor, config: PGDConfig) -> None:
    if config.eps <= 0 or config.step_rule != "sign":
        raise ValueError(
            "per-sample radii scale config's attack: it needs config.eps > 0 and sign steps, "
            f"got eps {config.eps} and step_rule {config.step_rule!r}."
        )
    valid = (torch.isfinite(radii) & (radii >= 0)).all()
    if radii.device.type != "cpu":  # checked on the device: no host sync inside an attack step
        torch._assert_async(valid, "radii must be finite and >= 0.")
    elif not valid:
        raise ValueError("radii must be finite and >= 0.")


def _radius_scale(radii: Tensor, config: PGDConfig, features: Tensor) -> Tensor:
    """``radii / config.eps`` as a ``[*batch, 1]`` column on the features' device; validated."""
    radii = torch.as_tensor(radii, dtype=features.dtype, device=features.device)
    _check_radii(radii, config)
    if radii.shape != features.shape[:-1]:
        raise ValueError(
            f"radii must have the batch shape {tuple(features.shape[:-1])}, "
            f"got {tuple(radii.shape)}."
        )
    return (radii / config.eps).unsqueeze(-1)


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
        **probe_kwargs: passed to [`PolicyProbe`][torchrl_frm.metrics.PolicyProbe] (``qvalue_head``,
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


class AttackedPolicy(TensorDictModuleBase):
    """The deterministic policy of ``probe``, acting on attacked features.

    Reads the feature entry, perturbs it with ``attack`` under ``config`` (nothing when
    ``config.eps == 0``) and writes ``mu(f + delta)`` to the action entry: the clean
    observation stays in the TensorDict, only what the policy acts on is attacked. ``critic``:
    the other critic of the ``"transfer"`` attack. ``radii``: optional per-row radii ``[N]`` for
    an env of batch size ``[N]`` (every eps of an attack in one rollout; see `attack_delta`).
    Usable as the policy of
    [`cat_evaluation`][torchrl_frm.envs.evaluation.cat_evaluation] (CAT's protocol under attack).
    """

    def __init__(
        self,
        probe: PolicyProbe,
        config: PGDConfig,
        attack: ActionAttack,
        critic: PolicyProbe | None = None,
        radii: Tensor | None = None,
    ) -> None:
        super().__init__()
        if attack not in _ACTION_ATTACKS:
            raise ValueError(f"attack must be one of {_ACTION_ATTACKS}, got {attack!r}.")
        if attack == "transfer" and critic is None:
            raise ValueError("the transfer attack needs critic=PolicyProbe(another_loss).")
        if radii is not None:
            radii = torch.as_tensor(radii, dtype=torch.float32)
            _check_radii(radii, config)
        self.probe, self.config, self.attack, self.critic = probe, config, attack, critic
        self.radii = radii
        self.in_keys = [probe.feature_key]
        self.out_keys = [probe.action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the attacked policy's action into ``tensordict``."""
        features = self.probe.features(tensordict)
        if self.config.eps > 0:
            features = features + attack_delta(
                self.probe,
                tensordict,
                self.config,
                self.attack,
                critic=self.critic,
                radii=self.radii,
            )
        with torch.no_grad():
            tensordict.set(self.probe.action_key, self.probe.action(tensordict, features))
        return tensordict


def _first_episode_outcomes(
    rollout: TensorDictBase, crash_key, completion_key
) -> tuple[Tensor, Tensor]:
    done = rollout.get(("next", "done")).squeeze(-1)  # [*env_batch, time]
    steps = done.shape[-1]
    index = torch.arange(steps, device=done.device).expand_as(done)
    first = torch.where(done, index, torch.full_like(index, steps - 1)).amin(-1, keepdim=True)
    crash = rollout.get(("next", crash_key)).squeeze(-1).gather(-1, first).squeeze(-1)
    completion = rollout.get(("next", completion_key)).squeeze(-1).gather(-1, first).squeeze(-1)
    return crash.float(), completion.float()


def closed_loop_attack_curve(
    env: EnvBase,
    loss: LossModule,
    eps_values: Sequence[float],
    attack: ActionAttack = "action",
    *,
    max_steps: int = 1000,
    config_for_eps: Callable[[float], PGDConfig] = PGDConfig.evaluation,
    crash_key="crashed",
    completion_key="route_completion",
    critic_loss: LossModule | None = None,
    **probe_kwargs,
) -> list[dict]:
    """Closed-loop crash rate and route completion with every observation attacked (Fig. 3b).

    Runs one episode per sub-environment of ``env`` (reset, then up to ``max_steps`` steps) for
    each eps, the deterministic policy acting on ``attack``-perturbed features; eps 0 is always
    run first as the clean reference. An episode's outcome is read at its first ``done`` (or the
    last step if it never ends): ``("next", crash_key)`` and ``("next", completion_key)``.

    ``critic_loss``: the loss whose critic the ``"transfer"`` attack lowers (its head
    ``qvalue_head``), e.g. a cat run of another seed.

    Returns:
        One dict per eps, clean first: ``eps``, ``crash_rate``, ``route_completion``,
        ``crash_rate_increase`` and ``route_completion_drop`` (both relative to clean),
        ``episodes``, and the ``attack`` (name and PGD settings).
    """
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}.")
    probe = PolicyProbe(loss, **probe_kwargs)
    critic = None if critic_loss is None else PolicyProbe(critic_loss, **probe_kwargs)
    results = []
    for eps in [0.0, *[e for e in eps_values if e != 0]]:
        config = config_for_eps(eps)
        policy = AttackedPolicy(probe, config, attack, critic)
        with torch.no_grad():
            rollout = env.rollout(
                max_steps, policy, break_when_any_done=False, break_when_all_done=True
            )
        crash, completion = _first_episode_outcomes(rollout, crash_key, completion_key)
        results.append(
            {
                "eps": float(eps),
                "crash_rate": crash.mean().item(),
                "route_completion": completion.mean().item(),
                "episodes": crash.numel(),
                "attack": {"name": attack, **asdict(config)},
            }
        )
    clean = results[0]
    for row in results:
        row["crash_rate_increase"] = row["crash_rate"] - clean["crash_rate"]
        row["route_completion_drop"] = clean["route_completion"] - row["route_completion"]
    return results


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
        **probe_kwargs: [`PolicyProbe`][torchrl_frm.metrics.PolicyProbe] keyword arguments.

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
