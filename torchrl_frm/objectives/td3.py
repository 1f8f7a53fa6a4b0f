"""FRMTD3Loss: TorchRL's TD3Loss with feature-space PGD on the actor and/or critic side."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.envs.utils import step_mdp
from torchrl.objectives import TD3Loss

from torchrl_frm.objectives._frm import FRMMixin, FRMSide, Objective
from torchrl_frm.pgd import Norm, Start, StepRule


class FRMTD3Loss(FRMMixin, TD3Loss):
    """TD3 loss with the Feature-Space Robustness Module (FRM).

    Critic side (paper eqs. 6-9): the TD target ``y`` is computed once per update from the clean
    next features with the target networks (target smoothing noise drawn once); PGD maximises the
    TD loss of the whole Q ensemble over a perturbation ``delta`` of the current features; every
    Q head is then regressed onto ``y`` at ``f + delta``.

    Actor side (eqs. 10-12): PGD maximises ``-Q_0(f + delta, pi(f + delta))`` with actor and
    critic frozen; the actor loss ``-Q_0(f + delta, pi_theta(f + delta))`` is then taken at the
    perturbed features (critic parameters detached, as in TD3Loss).

    The feature is the entry both networks read (``tensor_keys.feature``): by default the one
    input key the actor and the critic share, e.g. ``"observation"``. With ``encoder`` (a
    `tensordict.nn.TensorDictModule` writing the feature from the observation), the
    encoder output is perturbed instead; the encoder is trained by the critic loss only (the
    actor sees detached features, the SAC-AE / DrQ rule) and next-state features come from a
    target encoder that `torchrl.objectives.SoftUpdate` updates with the other targets.

    Args:
        actor_network: the deterministic actor, as `torchrl.objectives.TD3Loss`.
        qvalue_network: the Q network (or list of them), as
            `torchrl.objectives.TD3Loss`.

    Keyword Args:
        frm_side: ``"none"``, ``"actor"``, ``"critic"`` or ``"both"`` (default, the paper).
        eps: l_inf radius in feature units (0.05). Schedulable: ``loss.eps = 0.02``.
        step_size: PGD step, the paper's alpha (0.01).
        num_steps: PGD steps K (3).
        step_rule: ``"sign"`` (l_inf PGD, default) or ``"gradient"`` (eq. 5 literally).
        start: ``"zero"`` (the paper) or ``"random"``.
        kappa: weight of the adversarial loss, ``kappa * L_adv + (1 - kappa) * L_clean``
            (1.0: the paper, adversarial loss only), for the ``worst`` objectives.
        encoder: optional learned encoder whose output is the feature.
        feature_key: the feature entry, when it cannot be inferred.
        norm: the ball, ``"linf"`` (the paper) or ``"l2"`` (normalised-gradient steps, l2
            projection); ``eps`` is its radius.
        feature_mask: optional boolean tensor ``[feature_dim]``: the features FRM may perturb
            (the others stay clean); ``None``: all.
        critic_objective: ``"worst"`` (the paper: the TD loss at the worst ``f + delta``) or
            ``"smooth"``: ``L_TD(Q(f), y) + critic_beta * max_delta mean_i (Q_i(f + delta) -
            Q_i(f))^2`` (TRADES / SA-DDPG style; a constant shift of Q leaves the penalty
            unchanged). Needs ``start="random"``.
        actor_objective: ``"worst"`` (the paper: ``-Q_0`` at the worst ``f + delta``) or
            ``"smooth"`` (SA-DDPG): ``-Q_0(f, mu(f)) + actor_beta * max_delta |mu(f + delta) -
            mu(f)|_2^2``, the critic read at clean features. Needs ``start="random"``.
        critic_beta: weight of the smooth critic penalty (1.0).
        actor_beta: weight of the smooth actor penalty (1.0).
        **kwargs: every other `torchrl.objectives.TD3Loss` keyword argument, e.g.
            ``loss_function`` (TorchRL's default ``"smooth_l1"``, Huber; ``"l2"`` is CAT's and
            Fujimoto's).

    With ``frm_side="none"`` or ``eps=0`` every output equals TD3Loss's exactly. Otherwise the
    output also holds, per active side (``actor`` / ``qvalue``), ``frm_gap_<side>`` (the loss
    minus the clean loss: adversarial minus clean for ``worst``, the weighted penalty for
    ``smooth``) and ``frm_delta_linf_<side>`` (mean l_inf norm of delta).
    """

    @dataclass
    class _AcceptedKeys(TD3Loss._AcceptedKeys):
        """TD3Loss's keys plus ``feature``: the entry FRM perturbs."""

        feature: NestedKey = "observation"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    encoder_network: TensorDictModule | None
    encoder_network_params: TensorDictParams
    target_encoder_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule,
        *,
        frm_side: FRMSide = "both",
        eps: float = 0.05,
        step_size: float = 0.01,
        num_steps: int = 3,
        step_rule: StepRule = "sign",
        start: Start = "zero",
        kappa: float = 1.0,
        encoder: TensorDictModule | None = None,
        feature_key: NestedKey | None = None,
        norm: Norm = "linf",
        feature_mask: Tensor | None = None,
        critic_objective: Objective = "worst",
        actor_objective: Objective = "worst",
        critic_beta: float = 1.0,
        actor_beta: float = 1.0,
        **kwargs,
    ) -> None:
        super().__init__(actor_network, qvalue_network, **kwargs)
        self._init_frm(
            actor_network=actor_network,
            qvalue_network=qvalue_network,
            frm_side=frm_side,
            eps=eps,
            step_size=step_size,
            num_steps=num_steps,
            step_rule=step_rule,
            start=start,
            kappa=kappa,
            encoder=encoder,
            feature_key=feature_key,
            norm=norm,
            feature_mask=feature_mask,
            critic_objective=critic_objective,
            actor_objective=actor_objective,
            critic_beta=critic_beta,
            actor_beta=actor_beta,
        )

    _frm_out_keys: list | None = None  # set by select_out_keys (tensordict's out-keys hook)

    @property
    def out_keys(self) -> list:
        """TD3Loss's output keys, then the ``frm_*`` diagnostics of the sides active now.

        TD3Loss's contract: a keyword call returns the value of every entry of its output
        TensorDict (TorchRL's ``test_td3_notensordict`` rebuilds the output from it), so the
        diagnostics come after TD3Loss's own values, in this order; they follow ``eps`` (none
        while it is 0, e.g. in a warm-up). SACLoss's contract is its five losses only, and
        `FRMSACLoss` keeps exactly those.
        """
        if self._frm_out_keys is not None:
            return self._frm_out_keys
        keys = list(super().out_keys)
        if hasattr(self, "pgd_config"):  # the parent's __init__ may ask before FRM is set up
            for side, name in (("actor", "actor"), ("critic", "qvalue")):
                if self._side_active(side):
                    keys += [f"frm_gap_{name}", f"frm_delta_linf_{name}"]
        return keys

    @out_keys.setter
    def out_keys(self, values: list) -> None:
        self._frm_out_keys = values

    @property
    def _frozen_qvalue_params(self) -> TensorDictParams:
        return self._cached_detach_qvalue_network_params

    def _mean_action(self, tensordict: TensorDictBase, feature: Tensor, params) -> Tensor:
        """The actor's action ``mu(feature)`` with ``params``, ``[*batch, action_dim]``."""
        td = self._with_feature(tensordict, feature)
        with params.to_module(self.actor_network, preserve_module_state=False):
            return self.actor_network(td).get(self.tensor_keys.action)

    def _frozen_actor_loss(self, tensordict: TensorDictBase, feature: Tensor) -> Tensor:
        """Per-sample ``-Q_0(f, pi(f))`` with every parameter frozen (the PGD objective)."""
        td = self._with_feature(tensordict, feature)
        with self._cached_detach_actor_network_params.to_module(
            self.actor_network, preserve_module_state=False
        ):
            td = self.actor_network(td)
        with self._cached_detach_qvalue_network_params[0].to_module(
            self.qvalue_network, preserve_module_state=False
        ):
            td = self.qvalue_network(td)
        return -td.get(self.tensor_keys.state_action_value).squeeze(-1)

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict]:
        """TD3's actor loss, taken at actor-side adversarial features when that side is on."""
        tensordict = self._encoded(tensordict, train_encoder=False)
        if not self._side_active("actor"):
            return super().actor_loss(tensordict)
        if self.actor_objective == "smooth":
            loss, metadata = super().actor_loss(tensordict)
            penalty, diagnostics = self._smooth_actor_penalty(tensordict)
            metadata.update(diagnostics)
            return loss + penalty, metadata
        keys = {*self.actor_network.in_keys, *self.qvalue_network.in_keys}
        keys.discard(self.tensor_keys.action)
        base = tensordict.select(*keys, strict=False)
        features = base.get(self.tensor_keys.feature)

        def objective(feature: Tensor) -> Tensor:
            return self._frozen_actor_loss(base, feature)

        result = self._run_pgd(objective, features)
        adversarial = self._with_feature(tensordict, features + result.delta)
        loss_adv, metadata = super().actor_loss(adversarial)
        loss, diagnostics = self._mix_with_clean(
            "actor",
            loss_adv,
            lambda: super(FRMTD3Loss, self).actor_loss(tensordict)[0],
            result,
            objective,
            features,
            tensordict,
        )
        metadata.update(diagnostics)
        return loss, metadata

    def _td_target(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        """TD3's target ``y`` from clean next features: drawn and computed once per update.

        Mirrors `TD3Loss.value_loss` step for step, so the random draws match. Writes the
        next-state value into ``tensordict`` and returns ``(target_value, next_target_qvalue)``.
        """
        action = tensordict.get(self.tensor_keys.action)
        noise = (torch.randn_like(action) * self.policy_noise).clamp(
            -self.noise_clip, self.noise_clip
        )
        with torch.no_grad():
            next_td = step_mdp(tensordict).select(*self.actor_network.in_keys, strict=False)
            with self.target_actor_network_params.to_module(
                self.actor_network, preserve_module_state=False
            ):
                next_td = self.actor_network(next_td)
            next_action = (next_td.get(self.tensor_keys.action) + noise).clamp(
                self.min_action, self.max_action
            )
            next_td.set(self.tensor_keys.action, next_action)
            next_val_td = next_td.select(*self.qvalue_network.in_keys, strict=False).expand(
                self.num_qvalue_nets, *next_td.batch_size
            )
            next_target_qvalue = (
                self._vmap_qvalue_network00(next_val_td, self.target_qvalue_network_params)
                .get(self.tensor_keys.state_action_value)
                .squeeze(-1)
                .min(0)[0]
            )
            tensordict.set(
                ("next", self.tensor_keys.state_action_value), next_target_qvalue.unsqueeze(-1)
            )
            target_value = self.value_estimator.value_estimate(tensordict).squeeze(-1)
        return target_value, next_target_qvalue

    def _qvalues(self, tensordict: TensorDictBase, feature: Tensor, params) -> Tensor:
        """Q ensemble at ``(feature, action)``: shape ``[num_qvalue_nets, *batch]``."""
        td = self._with_feature(tensordict, feature)
        td = td.expand(self.num_qvalue_nets, *td.batch_size)
        return (
            self._vmap_qvalue_network00(td, params)
            .get(self.tensor_keys.state_action_value)
            .squeeze(-1)
        )

    def value_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict]:
        """TD3's critic loss, taken at critic-side adversarial features when that side is on."""
        tensordict = self._encoded(tensordict, train_encoder=True)
        if not self._side_active("critic"):
            return super().value_loss(tensordict)
        weights = self._maybe_get_priority_weight(tensordict)
        tensordict = tensordict.clone(False)
        target_value, next_target_qvalue = self._td_target(tensordict)
        base = tensordict.select(*self.qvalue_network.in_keys, strict=False)
        if self.critic_objective == "smooth":
            loss, qvalues, diagnostics = self._smooth_critic_loss(
                tensordict, base, target_value, weights
            )
            return loss, self._critic_metadata(
                qvalues, target_value, next_target_qvalue, diagnostics
            )
        features = base.get(self.tensor_keys.feature)
        frozen = self._cached_detach_qvalue_network_params

        def objective(feature: Tensor) -> Tensor:
            return self._td_loss(self._qvalues(base, feature, frozen), target_value)

        result = self._run_pgd(objective, features)
        qvalues = self._qvalues(base, features + result.delta, self.qvalue_network_params)
        loss_adv = self._reduce_loss(
            self._td_loss(qvalues, target_value), tensordict=tensordict, weights=weights
        )

        def clean_loss() -> Tensor:
            clean_q = self._qvalues(base, features, self.qvalue_network_params)
            return self._reduce_loss(
                self._td_loss(clean_q, target_value), tensordict=tensordict, weights=weights
            )

        loss, diagnostics = self._mix_with_clean(
            "qvalue", loss_adv, clean_loss, result, objective, features, tensordict
        )
        return loss, self._critic_metadata(qvalues, target_value, next_target_qvalue, diagnostics)

    @staticmethod
    def _critic_metadata(
        qvalues: Tensor, target_value: Tensor, next_target_qvalue: Tensor, diagnostics: dict
    ) -> dict:
        """TD3Loss.value_loss's metadata for the Q values the loss regressed."""
        return {
            "td_error": (qvalues - target_value).pow(2),
            "next_state_value": next_target_qvalue,
            "pred_value": qvalues.detach(),
            "target_value": target_value,
            **diagnostics,
        }
