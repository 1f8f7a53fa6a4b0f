"""What FRMTD3Loss and FRMSACLoss share: settings, feature entry, encoder, objectives, diagnostics.

Beside the paper's worst-case objectives: the ``smooth`` critic and actor objectives, the l2 ball
and a feature mask.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Literal

import torch
from tensordict import TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives.utils import _cache_values, distance_loss

from torchrl_frm.pgd import Norm, PGDConfig, PGDResult, Start, StepRule

FRMSide = Literal["none", "actor", "critic", "both"]
Objective = Literal["worst", "smooth"]
_SIDES = ("none", "actor", "critic", "both")
_OBJECTIVES = ("worst", "smooth")


def _check_weight(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
        raise ValueError(f"{name} must be a number >= 0, got {value!r}.")
    if value == float("inf"):
        raise ValueError(f"{name} must be finite, got {value}.")
    return float(value)


def _check_mask(mask: Tensor | None) -> Tensor | None:
    if mask is None:
        return None
    if not isinstance(mask, Tensor) or mask.dtype != torch.bool or mask.ndim != 1:
        raise ValueError(f"feature_mask must be a 1-d boolean tensor, got {mask!r}.")
    if not bool(mask.any()):
        raise ValueError("feature_mask keeps no feature: FRM could perturb nothing.")
    return mask


def _infer_feature_key(
    actor_network: TensorDictModule, qvalue_network: TensorDictModule, action_key: NestedKey
) -> NestedKey:
    shared = [
        key for key in actor_network.in_keys if key in qvalue_network.in_keys and key != action_key
    ]
    if len(shared) != 1:
        raise ValueError(
            "Cannot infer the feature entry: the actor and the critic share the input keys "
            f"{shared} (besides the action). Pass feature_key=... explicitly."
        )
    return shared[0]


class FRMMixin:
    """FRM settings and helpers mixed into a TorchRL actor-critic loss.

    Owns: the side(s) FRM acts on, the training [`PGDConfig`][torchrl_frm.pgd.PGDConfig] (ball and
    feature mask included), each side's objective and its weight (``kappa`` for ``worst``,
    ``critic_beta`` / ``actor_beta`` for ``smooth``), the schedulable ``eps``, the optional
    encoder, and the diagnostics. A subclass provides ``_qvalues(td, feature, params)``,
    ``_mean_action(td, feature, params)`` and ``_frozen_qvalue_params``.
    """

    encoder_network: TensorDictModule | None

    def _init_frm(
        self,
        *,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule,
        frm_side: FRMSide,
        eps: float,
        step_size: float,
        num_steps: int,
        step_rule: StepRule,
        start: Start,
        kappa: float,
        encoder: TensorDictModule | None,
        feature_key: NestedKey | None,
        norm: Norm,
        feature_mask: Tensor | None,
        critic_objective: Objective,
        actor_objective: Objective,
        critic_beta: float,
        actor_beta: float,
    ) -> None:
        if frm_side not in _SIDES:
            raise ValueError(f"frm_side must be one of {_SIDES}, got {frm_side!r}.")
        if isinstance(kappa, bool) or not isinstance(kappa, (int, float)) or not 0 <= kappa <= 1:
            raise ValueError(f"kappa must be a number in [0, 1], got {kappa!r}.")
        for name, objective in (("critic", critic_objective), ("actor", actor_objective)):
            if objective not in _OBJECTIVES:
                raise ValueError(
                    f"{name}_objective must be one of {_OBJECTIVES}, got {objective!r}."
                )
        smooth = critic_objective == "smooth" or actor_objective == "smooth"
        if smooth and start == "zero":
            raise ValueError(
                "a smooth objective needs start='random': its gradient vanishes at delta = 0, "
                "so PGD from a zero start never moves."
            )
        if kappa < 1 and critic_objective == actor_objective == "smooth":
            raise ValueError(
                "kappa weighs the worst-case objectives and both sides are smooth; set "
                "critic_beta / actor_beta instead."
            )
        self.frm_side = frm_side
        self.kappa = float(kappa)
        self.critic_objective = critic_objective
        self.actor_objective = actor_objective
        self.critic_beta = _check_weight("critic_beta", critic_beta)
        self.actor_beta = _check_weight("actor_beta", actor_beta)
        self.pgd_config = PGDConfig(eps, step_size, num_steps, step_rule, start, norm=norm)
        # the radius and step a training step reads, as one-element tensors filled in place by
        # the setters: a compiled step then keeps one graph under an eps schedule (a Python float
        # would be a constant of the graph, and each new eps a recompile)
        self._eps: Tensor
        self._step_size: Tensor
        for name, value in (("_eps", eps), ("_step_size", step_size)):
            self.register_buffer(name, torch.tensor([value], dtype=torch.float64), persistent=False)
        self.feature_mask: Tensor | None
        self.register_buffer("feature_mask", _check_mask(feature_mask), persistent=False)

        if encoder is not None:
            if len(encoder.out_keys) != 1:
                raise ValueError(
                    f"the encoder must write exactly one feature entry, got {encoder.out_keys}."
                )
            encoded = encoder.out_keys[0]
            if feature_key is not None and feature_key != encoded:
                raise ValueError(
                    f"feature_key={feature_key!r} differs from the encoder output {encoded!r}."
                )
            feature_key = encoded
            for name, net in (("actor", actor_network), ("critic", qvalue_network)):
                if feature_key not in net.in_keys:
                    raise ValueError(
                        f"the {name} does not read the encoder output {feature_key!r}: "
                        f"its in_keys are {net.in_keys}."
                    )
            self.convert_to_functional(encoder, "encoder_network", create_target_params=True)
        else:
            self.encoder_network = None
        if feature_key is None:
            feature_key = _infer_feature_key(actor_network, qvalue_network, self.tensor_keys.action)
        self.set_keys(feature=feature_key)

    @property
    def eps(self) -> float:
        """The radius of the training perturbation's ball; assign a float to schedule it."""
        return self.pgd_config.eps

    @eps.setter
    def eps(self, value: float) -> None:
        self.pgd_config = dataclasses.replace(self.pgd_config, eps=value)
        self._eps.fill_(value)

    @property
    def step_size(self) -> float:
        """The PGD step (the paper's alpha); assign a float to schedule it, e.g. with eps."""
        return self.pgd_config.step_size

    @step_size.setter
    def step_size(self, value: float) -> None:
        self.pgd_config = dataclasses.replace(self.pgd_config, step_size=value)
        self._step_size.fill_(value)

    def get_extra_state(self) -> dict:
        """Saved in ``state_dict``: the current eps and step (a resumed run keeps its schedule)."""
        return {"eps": self.eps, "step_size": self.step_size}

    def set_extra_state(self, state: dict) -> None:
        """Restore what `get_extra_state` saved (states without a step keep the current)."""
        self.eps = state["eps"]
        self.step_size = state.get("step_size", self.step_size)

    @property
    @_cache_values
    def _cached_detach_actor_network_params(self) -> TensorDictParams:
        return self.actor_network_params.detach()

    def _td_loss(self, qvalues: Tensor, target_value: Tensor) -> Tensor:
        """Per-sample TD loss summed over the Q heads ``[num_qvalue_nets, *batch]``, unreduced."""
        return distance_loss(
            qvalues, target_value.expand_as(qvalues), loss_function=self.loss_function
        ).sum(0)

    def _side_active(self, side: Literal["actor", "critic"]) -> bool:
        config = self.pgd_config
        moves = config.num_steps > 0 or config.start == "random"
        # zero_radius, not eps > 0: a Python test would make the scheduled float a constant
        return self.frm_side in (side, "both") and not config.zero_radius and moves

    def _set_in_keys(self) -> None:
        super()._set_in_keys()
        if getattr(self, "encoder_network", None) is None:
            return
        feature = self.tensor_keys.feature
        keys = [key for key in self._in_keys if key not in (feature, ("next", feature))]
        keys += list(self.encoder_network.in_keys)
        keys += [("next", key) for key in self.encoder_network.in_keys]
        self._in_keys = list(dict.fromkeys(keys))

    def _encoded(self, tensordict: TensorDictBase, *, train_encoder: bool) -> TensorDictBase:
        """Write the encoder's features of ``s`` and ``s'`` into a shallow copy of the input.

        Current features keep their graph to the encoder only when ``train_encoder`` (the critic
        loss); the actor loss sees detached features. Next-state features come from the target
        encoder, without gradient, like the rest of the TD target.
        """
        if self.encoder_network is None:
            return tensordict
        tensordict = tensordict.clone(False)
        params = self.encoder_network_params
        if not train_encoder:
            params = params.detach()
        with params.to_module(self.encoder_network, preserve_module_state=False):
            self.encoder_network(tensordict)
        next_td = tensordict.get("next").copy()
        with (
            torch.no_grad(),
            self.target_encoder_network_params.to_module(
                self.encoder_network, preserve_module_state=False
            ),
        ):
            self.encoder_network(next_td)
        tensordict.set("next", next_td)
        return tensordict

    def _with_feature(self, tensordict: TensorDictBase, feature: Tensor) -> TensorDictBase:
        """A shallow copy of ``tensordict`` whose feature entry is ``feature``."""
        out = tensordict.clone(False)
        out.set(self.tensor_keys.feature, feature)
        return out

    def _run_pgd(self, objective, features: Tensor) -> PGDResult:
        # a random start draws from the global RNG: the one stream torch.compile traces (and
        # CUDA graphs replay), so the update stays one graph; it advances that stream
        return self.pgd_config.run(
            objective,
            features,
            check_finite=False,
            mask=self.feature_mask,
            eps=self._eps.to(features.dtype),  # what a Python float becomes in the ops
            step_size=self._step_size.to(features.dtype),
        )

    def _diagnostics(
        self, side: str, gap: Tensor, result: PGDResult, tensordict: TensorDictBase
    ) -> dict[str, Tensor]:
        reduction = "none" if self.reduction == "none" else "mean"
        return {
            f"frm_gap_{side}": gap.detach(),
            f"frm_delta_linf_{side}": self._reduce_loss(
                result.delta.abs().amax(-1), tensordict=tensordict, reduction=reduction
            ),
        }

    def _smooth_critic_loss(
        self,
        tensordict: TensorDictBase,
        base: TensorDictBase,
        target_value: Tensor,
        weights: Tensor | None,
    ) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """``L_TD(Q(f), y) + critic_beta * max_delta mean_i (Q_i(f + delta) - Q_i(f))^2``.

        The TRADES / SA-DDPG split: the TD loss is the clean one, and the penalty is invariant to
        a constant shift of Q, so it pulls Q towards no target. PGD (frozen critic, random start)
        maximises the per-sample penalty; its gradient then flows through both Q terms. Returns
        ``(loss, clean Q [heads, *batch], diagnostics)``.
        """
        features = base.get(self.tensor_keys.feature)
        clean_q = self._qvalues(base, features, self.qvalue_network_params)
        loss_td = self._reduce_loss(
            self._td_loss(clean_q, target_value), tensordict=tensordict, weights=weights
        )
        anchor, frozen = clean_q.detach(), self._frozen_qvalue_params

        def objective(feature: Tensor) -> Tensor:
            return (self._qvalues(base, feature, frozen) - anchor).pow(2).mean(0)

        result = self._run_pgd(objective, features)
        adv_q = self._qvalues(base, features + result.delta, self.qvalue_network_params)
        penalty = self._reduce_loss(
            (adv_q - clean_q).pow(2).mean(0), tensordict=tensordict, weights=weights
        )
        gap = self.critic_beta * penalty
        return loss_td + gap, clean_q, self._diagnostics("qvalue", gap, result, tensordict)

    def _smooth_actor_penalty(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        """``actor_beta * max_delta |mu(f + delta) - mu(f)|_2^2`` (SA-DDPG's regulariser).

        ``mu`` is the deterministic action; PGD runs on the frozen actor from a random start, then
        the gradient flows through both actions. Returns ``(penalty, diagnostics)``.
        """
        base = tensordict.select(*self.actor_network.in_keys, strict=False)
        features = base.get(self.tensor_keys.feature)
        frozen = self._cached_detach_actor_network_params
        anchor = self._mean_action(base, features, frozen).detach()

        def objective(feature: Tensor) -> Tensor:
            return (self._mean_action(base, feature, frozen) - anchor).pow(2).sum(-1)

        result = self._run_pgd(objective, features)
        params = self.actor_network_params
        clean = self._mean_action(base, features, params)
        adversarial = self._mean_action(base, features + result.delta, params)
        weights = self._maybe_get_priority_weight(tensordict)
        penalty = self.actor_beta * self._reduce_loss(
            (adversarial - clean).pow(2).sum(-1), tensordict=tensordict, weights=weights
        )
        return penalty, self._diagnostics("actor", penalty, result, tensordict)

    def _mix_with_clean(
        self,
        side: str,
        loss_adv: Tensor,
        clean_loss: Callable[[], Tensor],
        result: PGDResult,
        objective: Callable[[Tensor], Tensor],
        features: Tensor,
        tensordict: TensorDictBase,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """The loss to optimise and the diagnostics of one side.

        With ``kappa < 1`` the clean loss is needed with its graph: ``clean_loss()`` computes it.
        With ``kappa == 1`` only its value is: the PGD objective at the clean features, free with
        a zero start (PGD evaluated it first), one frozen forward otherwise.
        """
        if self.kappa < 1:
            loss_clean = clean_loss()
            loss = self.kappa * loss_adv + (1 - self.kappa) * loss_clean
        else:
            if self.pgd_config.start == "zero" and result.objective_at_start is not None:
                clean = result.objective_at_start
            else:
                with torch.no_grad():
                    clean = objective(features.detach())
            weights = self._maybe_get_priority_weight(tensordict)
            loss_clean = self._reduce_loss(clean, tensordict=tensordict, weights=weights)
            loss = loss_adv
        return loss, self._diagnostics(side, loss_adv - loss_clean, result, tensordict)
