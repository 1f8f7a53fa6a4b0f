"""FRMSACLoss: TorchRL's SACLoss with feature-space PGD on the actor and/or critic side."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase, TensorDictParams
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import Tensor
from torch import distributions as D
from torch.distributions.utils import _sum_rightmost
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TanhNormal
from torchrl.objectives import SACLoss
from torchrl.objectives.sac import compute_rsample_log_prob

from torchrl_frm.objectives._frm import FRMMixin, FRMSide, Objective
from torchrl_frm.pgd import Norm, Start, StepRule


class FRMSACLoss(FRMMixin, SACLoss):
    """SAC (v2, no state-value network) loss with the Feature-Space Robustness Module.

    Critic side (eqs. 6-9): the soft TD target is computed once per update from clean next
    features (`SACLoss._compute_target_v2`); PGD maximises the TD loss of the Q ensemble over
    the current features; the Q heads are regressed at ``f + delta``.

    Actor side (eqs. 10-12, with SAC's entropy term): PGD maximises the per-sample actor loss
    ``alpha * log pi(a~|f + delta) - min_i Q_i(f + delta, a~)``, ``a~`` the reparameterised action,
    with actor and critic frozen and the reparameterisation noise fixed: one standard normal draw,
    taken from the global RNG as SACLoss's ``rsample`` takes it, serves every PGD step and the final
    loss, so the RNG ends where one SACLoss call leaves it and the whole update traces into one
    ``torch.compile`` graph (for an action distribution built on one Normal; any other rewinds the
    RNG before each draw, eagerly). The actor loss is then taken at ``f + delta``. A keyword call
    returns SACLoss's five values; the ``frm_*`` diagnostics are in the output TensorDict.

    ``critic_objective="smooth"`` regresses the clean Q onto the soft target and adds
    ``critic_beta * max_delta mean_i (Q_i(f + delta) - Q_i(f))^2``; ``actor_objective="smooth"``
    keeps SAC's clean actor loss and adds ``actor_beta * max_delta |mu(f + delta) - mu(f)|_2^2``
    with ``mu`` the deterministic action (the tanh of the Normal's mean, at the action bounds).

    Feature entry, encoder rule, FRM keyword arguments (ball, mask, objectives) and diagnostics
    are those of [`FRMTD3Loss`][torchrl_frm.objectives.td3.FRMTD3Loss]; every other keyword goes to
    `torchrl.objectives.SACLoss`. With ``frm_side="none"`` or ``eps=0`` every output
    equals SACLoss's exactly.
    """

    @dataclass
    class _AcceptedKeys(SACLoss._AcceptedKeys):
        """SACLoss's keys plus ``feature``: the entry FRM perturbs."""

        feature: NestedKey = "observation"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    encoder_network: TensorDictModule | None
    encoder_network_params: TensorDictParams
    target_encoder_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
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
        if kwargs.get("value_network") is not None:
            raise ValueError("FRMSACLoss supports SAC v2 only (value_network=None).")
        super().__init__(actor_network, qvalue_network, **kwargs)
        self._init_frm(  # a list of critics: SACLoss keeps the first as the functional module
            actor_network=actor_network,
            qvalue_network=self.qvalue_network,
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
        self._frm_diagnostics: dict[str, Tensor] = {}

    @property
    def _frozen_qvalue_params(self) -> TensorDictParams:
        return self._cached_detached_qvalue_params

    def _mean_action(self, tensordict: TensorDictBase, feature: Tensor, params) -> Tensor:
        """The deterministic action (the mode of the TanhNormal) with ``params``."""
        td = self._with_feature(tensordict, feature)
        with (
            params.to_module(self.actor_network, preserve_module_state=False),
            set_exploration_type(ExplorationType.DETERMINISTIC),
        ):
            return self.actor_network.get_dist(td).deterministic_sample

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """SACLoss's output plus the FRM diagnostics of the active sides."""
        self._frm_diagnostics = {}
        out = super().forward(tensordict)
        for key, value in self._frm_diagnostics.items():
            out.set(key, value)
        self._frm_diagnostics = {}
        return out

    def _qvalues(self, tensordict: TensorDictBase, feature: Tensor, params) -> Tensor:
        """Q ensemble at ``(feature, action)``: shape ``[num_qvalue_nets, *batch]``."""
        td = self._with_feature(tensordict, feature)
        return (
            self._vmap_qnetworkN0(td, params).get(self.tensor_keys.state_action_value).squeeze(-1)
        )

    def qvalue_v2_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict]:
        """SAC's Q loss, taken at critic-side adversarial features when that side is on."""
        tensordict = self._encoded(tensordict, train_encoder=True)
        if not self._side_active("critic"):
            return super().qvalue_v2_loss(tensordict)
        weights = self._maybe_get_priority_weight(tensordict)
        target_value = self._compute_target_v2(tensordict)
        base = tensordict.select(*self.qvalue_network.in_keys, strict=False)
        if self.critic_objective == "smooth":
            loss, qvalues, diagnostics = self._smooth_critic_loss(
                tensordict, base, target_value, weights
            )
            self._frm_diagnostics.update(diagnostics)
            return loss, {"td_error": (qvalues - target_value).abs().detach().max(0)[0]}
        features = base.get(self.tensor_keys.feature)
        frozen = self._cached_detached_qvalue_params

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
        self._frm_diagnostics.update(diagnostics)
        td_error = (qvalues - target_value).abs().detach().max(0)[0]
        return loss, {"td_error": td_error}

    def _sampled_actor_loss(
        self, tensordict: TensorDictBase, feature: Tensor, params, noise: Tensor | RNGSnapshot
    ) -> tuple[Tensor, Tensor]:
        """Per-sample ``alpha log pi(a~|f) - min_i Q_i(f, a~)`` and ``log pi``, ``a~`` by ``noise``.

        SACLoss.actor_loss's arithmetic, critic parameters detached as there. ``noise``: the
        standard normal draw (`_fixed_noise`), or a snapshot the global RNG is rewound to.
        """
        td = self._with_feature(tensordict, feature)
        with (
            set_exploration_type(ExplorationType.RANDOM),
            params.to_module(self.actor_network, preserve_module_state=False),
        ):
            dist = self.actor_network.get_dist(td)
            if isinstance(noise, RNGSnapshot):
                noise.restore()
                action, log_prob = compute_rsample_log_prob(dist)
            else:
                action, log_prob = _reparameterised_sample(dist, noise)
        td_q = td.select(*self.qvalue_network.in_keys, strict=False)
        td_q.set(self.tensor_keys.action, action)
        min_q = (
            self._vmap_qnetworkN0(td_q, self._cached_detached_qvalue_params)
            .get(self.tensor_keys.state_action_value)
            .min(0)[0]
            .squeeze(-1)
        )
        return self._alpha * log_prob - min_q, log_prob

    def _fixed_noise(self, tensordict: TensorDictBase, features: Tensor) -> Tensor | RNGSnapshot:
        """The reparameterisation noise every PGD step and the final loss share.

        For an action distribution built on one Normal (TanhNormal, IndependentNormal): the
        standard normal draw SACLoss's ``rsample`` would take now, drawn once from the global RNG
        as ``Normal.rsample`` draws it, so the RNG ends where one SACLoss call leaves it and the
        update stays one ``torch.compile`` graph. For any other (a composite action, say): a
        snapshot of the global RNG, rewound before each draw (a host-side step: eager only).
        """
        with self._cached_detach_actor_network_params.to_module(
            self.actor_network, preserve_module_state=False
        ):
            dist = self.actor_network.get_dist(self._with_feature(tensordict, features))
        root = _normal_root(dist)
        if root is None:
            return RNGSnapshot(features.device)
        return torch.empty_like(root.loc).normal_()

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict]:
        """SAC's actor loss, taken at actor-side adversarial features when that side is on."""
        tensordict = self._encoded(tensordict, train_encoder=False)
        if not self._side_active("actor"):
            return super().actor_loss(tensordict)
        if self.actor_objective == "smooth":
            loss, metadata = super().actor_loss(tensordict)
            penalty, diagnostics = self._smooth_actor_penalty(tensordict)
            self._frm_diagnostics.update(diagnostics)
            return loss + penalty, metadata
        keys = {*self.actor_network.in_keys, *self.qvalue_network.in_keys}
        keys.discard(self.tensor_keys.action)
        base = tensordict.select(*keys, strict=False)
        features = base.get(self.tensor_keys.feature)
        noise = self._fixed_noise(base, features)
        frozen = self._cached_detach_actor_network_params

        def objective(feature: Tensor) -> Tensor:
            return self._sampled_actor_loss(base, feature, frozen, noise)[0]

        result = self._run_pgd(objective, features)
        adversarial = self._with_feature(tensordict, features + result.delta)
        if isinstance(noise, RNGSnapshot):  # SACLoss's own loss, at the rewound RNG
            noise.restore()
            loss_adv, metadata = super().actor_loss(adversarial)

            def clean_loss() -> Tensor:
                noise.restore()
                return super(FRMSACLoss, self).actor_loss(tensordict)[0]

        else:
            weights = self._maybe_get_priority_weight(tensordict)
            params = self.actor_network_params
            per_sample, log_prob = self._sampled_actor_loss(
                base, features + result.delta, params, noise
            )
            loss_adv = self._reduce_loss(per_sample, tensordict=tensordict, weights=weights)
            metadata = {"log_prob": log_prob.detach()}

            def clean_loss() -> Tensor:
                clean = self._sampled_actor_loss(base, features, params, noise)[0]
                return self._reduce_loss(clean, tensordict=tensordict, weights=weights)

        loss, diagnostics = self._mix_with_clean(
            "actor", loss_adv, clean_loss, result, objective, features, tensordict
        )
        self._frm_diagnostics.update(diagnostics)
        return loss, metadata


class RNGSnapshot:
    """The global RNG state (CPU, and the CUDA device of ``device``) at construction.

    `restore` rewinds to it, so that every PGD step and the final loss draw the same
    reparameterisation noise, and the RNG ends where one plain loss call would leave it.
    Host-side: the fallback for action distributions not built on one Normal.
    """

    def __init__(self, device: torch.device) -> None:
        self._device = device
        self._cpu = torch.get_rng_state()
        self._cuda = torch.cuda.get_rng_state(device) if device.type == "cuda" else None

    def restore(self) -> None:
        """Rewind the global RNG to the snapshot."""
        torch.set_rng_state(self._cpu)
        if self._cuda is not None:
            torch.cuda.set_rng_state(self._cuda, self._device)


def _normal_root(dist: D.Distribution) -> D.Normal | None:
    """The Normal under ``dist``'s transforms and ``Independent`` wrappers (TanhNormal's too).

    None for a distribution not built on one Normal (a composite one, a Delta, ...).
    """
    root = dist.base_dist if isinstance(dist, D.TransformedDistribution) else dist
    while isinstance(root, D.Independent):
        root = root.base_dist
    return root if isinstance(root, D.Normal) else None


def _reparameterised_sample(dist: D.Distribution, noise: Tensor) -> tuple[Tensor, Tensor]:
    """``compute_rsample_log_prob(dist)`` when its standard normal draw is ``noise``.

    The same arithmetic as ``Normal.rsample`` (``loc + noise * scale``) and, for a TanhNormal,
    its ``rsample_and_log_prob`` (the log-prob scored at the pre-tanh value), so a draw of
    ``noise`` equal to the one ``rsample`` takes gives SACLoss's action and log-prob bit for bit.
    Returns ``(action [*batch, action], log_prob [*batch])``.
    """
    root = _normal_root(dist)
    if root is None:
        raise ValueError(
            "a fixed-noise sample needs an action distribution built on a Normal "
            f"(TanhNormal, IndependentNormal, Normal), got {type(dist).__name__}."
        )
    preimage = root.loc + noise * root.scale
    if isinstance(dist, TanhNormal):
        transform = dist.transforms[0]
        action = transform(preimage)
        jacobian = transform.log_abs_det_jacobian(preimage, action)
        return action, dist.base_dist.log_prob(preimage) - _sum_rightmost(
            jacobian, len(dist.event_shape)
        )
    action = preimage
    if isinstance(dist, D.TransformedDistribution):
        for transform in dist.transforms:
            action = transform(action)
    return action, dist.log_prob(action)
