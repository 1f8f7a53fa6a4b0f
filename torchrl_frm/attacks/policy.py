"""Policies that act on attacked features, and the closed-loop attack curve (Fig. 3b)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule

from torchrl_frm.attacks.gradient import (
    ActionAttack,
    attack_delta,
    check_attack_inputs,
    check_radii,
)
from torchrl_frm.attacks.probe import PolicyProbe
from torchrl_frm.pgd import PGDConfig


class AttackedPolicy(TensorDictModuleBase):
    """The deterministic policy of ``probe``, acting on attacked features.

    Reads the feature entry, perturbs it with ``attack`` under ``config`` (nothing when
    ``config.eps == 0``) and writes ``mu(f + delta)`` to the action entry: the clean
    observation stays in the TensorDict, only what the policy acts on is attacked. ``critic``:
    the other critic of the ``"transfer"`` attack; ``source``: the other policy of
    ``"blackbox"``; ``direction``: ``"directed"``'s push, ``[action_dim]`` or per row ``[N,
    action_dim]``. ``radii``: optional per-row radii ``[N]`` for an env of batch size ``[N]``
    (every eps of an attack in one rollout; see
    [`attack_delta`][torchrl_frm.attacks.attack_delta]). Usable as the policy of
    [`cat_evaluation`][torchrl_frm.envs.evaluation.cat_evaluation] (CAT's protocol under attack).
    """

    def __init__(
        self,
        probe: PolicyProbe,
        config: PGDConfig,
        attack: ActionAttack,
        critic: PolicyProbe | None = None,
        radii: Tensor | None = None,
        direction: Tensor | None = None,
        source: PolicyProbe | None = None,
    ) -> None:
        super().__init__()
        check_attack_inputs(attack, critic, direction, source)
        if radii is not None:
            radii = torch.as_tensor(radii, dtype=torch.float32)
            check_radii(radii, config)
        self.probe, self.config, self.attack, self.critic = probe, config, attack, critic
        self.radii, self.direction, self.source = radii, direction, source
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
                direction=self.direction,
                source=self.source,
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
    source_loss: LossModule | None = None,
    direction: Tensor | None = None,
    **probe_kwargs,
) -> list[dict]:
    """Closed-loop crash rate and route completion with every observation attacked (Fig. 3b).

    Runs one episode per sub-environment of ``env`` (reset, then up to ``max_steps`` steps) for
    each eps, the deterministic policy acting on ``attack``-perturbed features; eps 0 is always
    run first as the clean reference. An episode's outcome is read at its first ``done`` (or the
    last step if it never ends): ``("next", crash_key)`` and ``("next", completion_key)``.

    ``critic_loss``: the loss whose critic the ``"transfer"`` attack lowers (its head
    ``qvalue_head``), e.g. a cat run of another seed; ``source_loss``: the policy whose MAD
    perturbation ``"blackbox"`` applies; ``direction``: ``"directed"``'s action direction.

    Returns:
        One dict per eps, clean first: ``eps``, ``crash_rate``, ``route_completion``,
        ``crash_rate_increase`` and ``route_completion_drop`` (both relative to clean),
        ``episodes``, and the ``attack`` (name and PGD settings).
    """
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}.")
    probe = PolicyProbe(loss, **probe_kwargs)
    critic = None if critic_loss is None else PolicyProbe(critic_loss, **probe_kwargs)
    source = None if source_loss is None else PolicyProbe(source_loss, **probe_kwargs)
    results = []
    for eps in [0.0, *[e for e in eps_values if e != 0]]:
        config = config_for_eps(eps)
        policy = AttackedPolicy(probe, config, attack, critic, direction=direction, source=source)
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
