"""Gradient attacks on a policy's features: one PGD (`torchrl_frm.pgd`), six objectives.

Every attack returns a perturbation ``delta`` of the feature tensor in the ball of its
`PGDConfig` (l_inf or l2, radius ``eps``, optional feature mask). ``attack`` names the objective:

- ``"random"``: uniform in the l_inf ball (no gradient; ``config.norm`` is not read).
- ``"action"`` (MAD): maximise ``|mu(f + delta) - mu(f)|^2`` (eq. 16).
- ``"critic"``: minimise ``Q(f + delta, mu(f + delta))`` with the policy's own critic (the
  actor-side FRM objective).
- ``"transfer"``: the same with another critic (one that did not train with this policy, e.g.
  a cat run of another seed: a miscalibrated own critic cannot blunt it).
- ``"directed"``: push the action along a fixed direction ``d`` of the action space, maximise
  ``<mu(f + delta), d>`` (PA-AD's idea with a fixed direction; the learned adversary of
  `torchrl_frm.attacks.learned` chooses ``d`` per state). Only ``d``'s direction matters: sign
  steps are scale-free.
- ``"blackbox"``: MAD computed on another policy (``source``, e.g. cat's actor) and applied to
  this one: a transfer attack that reads none of this policy's gradients.
"""

from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDictBase
from torch import Tensor

from torchrl_frm.attacks.probe import PolicyProbe
from torchrl_frm.pgd import PGDConfig

ActionAttack = Literal["action", "critic", "transfer", "random", "directed", "blackbox"]
ACTION_ATTACKS = ("action", "critic", "transfer", "random", "directed", "blackbox")


def require_moving_start(config: PGDConfig, metric: str) -> None:
    """Refuse a zero-start PGD on an objective that is minimal (zero gradient) at ``delta = 0``."""
    if config.start != "random":
        raise ValueError(
            f"{metric} is minimal at delta = 0, where its gradient vanishes: a zero-start PGD "
            "never moves. Use a random start (PGDConfig.evaluation does)."
        )


def check_attack_inputs(
    attack: str,
    critic: PolicyProbe | None = None,
    direction: Tensor | None = None,
    source: PolicyProbe | None = None,
) -> None:
    """Raise ``ValueError`` unless ``attack`` is known and has the inputs it needs."""
    if attack not in ACTION_ATTACKS:
        raise ValueError(f"attack must be one of {ACTION_ATTACKS}, got {attack!r}.")
    if attack == "transfer" and critic is None:
        raise ValueError("the transfer attack needs critic=PolicyProbe(another_loss).")
    if attack == "directed" and direction is None:
        raise ValueError("the directed attack needs direction=[action_dim] or [*B, action_dim].")
    if attack == "blackbox" and source is None:
        raise ValueError("the blackbox attack needs source=PolicyProbe(another_loss).")


def attack_delta(
    probe: PolicyProbe,
    batch: TensorDictBase,
    config: PGDConfig,
    attack: ActionAttack,
    generator: torch.Generator | None = None,
    mask: Tensor | None = None,
    critic: PolicyProbe | None = None,
    radii: Tensor | None = None,
    direction: Tensor | None = None,
    source: PolicyProbe | None = None,
) -> Tensor:
    """The perturbation of ``attack`` (see the module docstring) on ``batch``.

    Args:
        probe: the attacked policy.
        batch: states, ``batch_size=[*B]``; the perturbation has the features' shape
            ``[*B, feature_dim]``.
        config: the PGD (its ball, steps and restarts).
        attack: the objective.
        generator: optional, on the features' device, for every attack (PGD's random starts
            draw there too).
        mask: optional boolean ``[feature_dim]``, the features the attack may perturb.
        critic: the probe whose Q ``"transfer"`` lowers (``"critic"`` lowers ``probe``'s own).
        radii: optional per-sample radii ``[*B]``: sample ``i`` is attacked in the ball of
            radius ``radii[i]``, with ``config``'s steps and start scaled by ``radii[i] /
            config.eps`` (every eps of an attack in one batch; exact for sign steps, which
            are scale-free). Needs ``config.step_rule == "sign"`` and ``config.eps > 0``.
        direction: ``"directed"``'s action direction, ``[action_dim]`` or ``[*B, action_dim]``.
        source: ``"blackbox"``'s policy, whose MAD perturbation is applied.
    """
    check_attack_inputs(attack, critic, direction, source)
    if attack == "blackbox":
        return attack_delta(source, batch, config, "action", generator, mask, radii=radii)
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
        require_moving_start(config, "the action deviation")
        with torch.no_grad():
            clean = probe.action(batch, features)

        def objective(feature: Tensor) -> Tensor:
            return (probe.action(batch, feature) - clean).pow(2).sum(-1)

    elif attack == "directed":
        push = torch.as_tensor(direction, dtype=features.dtype, device=features.device)

        def objective(feature: Tensor) -> Tensor:
            return (probe.action(batch, feature) * push).sum(-1)

    else:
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


def check_radii(radii: Tensor, config: PGDConfig) -> None:
    """Raise unless per-sample ``radii`` can scale ``config``'s attack (finite, >= 0, sign steps).

    On a GPU the value check is asynchronous (no host sync inside an attack step).
    """
    if config.eps <= 0 or config.step_rule != "sign":
        raise ValueError(
            "per-sample radii scale config's attack: it needs config.eps > 0 and sign steps, "
            f"got eps {config.eps} and step_rule {config.step_rule!r}."
        )
    valid = (torch.isfinite(radii) & (radii >= 0)).all()
    if radii.device.type != "cpu":
        torch._assert_async(valid, "radii must be finite and >= 0.")
    elif not valid:
        raise ValueError("radii must be finite and >= 0.")


def _radius_scale(radii: Tensor, config: PGDConfig, features: Tensor) -> Tensor:
    """``radii / config.eps`` as a ``[*batch, 1]`` column on the features' device; validated."""
    radii = torch.as_tensor(radii, dtype=features.dtype, device=features.device)
    check_radii(radii, config)
    if radii.shape != features.shape[:-1]:
        raise ValueError(
            f"radii must have the batch shape {tuple(features.shape[:-1])}, "
            f"got {tuple(radii.shape)}."
        )
    return (radii / config.eps).unsqueeze(-1)
