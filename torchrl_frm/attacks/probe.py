"""A frozen view of a trained policy and critic as functions of the feature tensor.

Every attack and every robustness metric reads a trained TorchRL loss module through a
[`PolicyProbe`][torchrl_frm.attacks.PolicyProbe]: the loss holds the trained Q-ensemble
parameters, which the stateful critic module does not.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn
from torchrl.data import TensorSpec
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ValueOperator
from torchrl.objectives import LossModule, SACLoss, TD3Loss

from torchrl_frm.objectives._frm import _infer_feature_key


class PolicyProbe:
    """Frozen functions of the feature tensor, read off a trained TD3 or SAC loss module.

    Args:
        loss: a ``TD3Loss`` / ``SACLoss`` (or FRM subclass) holding the trained parameters.
        feature_key: the feature entry; the loss's own (FRM losses) or inferred by default.
        qvalue_head: which Q head is "the critic" for value metrics.
        td3_sigma: std of TD3's Gaussian exploration policy, used for its KL (CAT: 0.1).

    Attributes:
        stochastic: ``True`` for SAC.
        has_critic: ``False`` for a probe of an actor alone (`from_actor`): the attacks and
            metrics that read a critic refuse it.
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
        self.has_critic = True

    @classmethod
    def from_actor(
        cls,
        actor: TensorDictModuleBase,
        action_spec: TensorSpec,
        feature_dim: int,
        *,
        feature_key="observation",
    ) -> PolicyProbe:
        """A probe of a deterministic actor alone: a saved TD3 or DDPG policy without its critic.

        ``actor`` reads ``feature_key`` (``[*batch, feature_dim]``) and writes the action
        (``action_spec``, unbatched). `qvalue` raises: there is no critic to read.
        """
        placeholder = ValueOperator(
            nn.Linear(feature_dim + action_spec.shape[-1], 1), in_keys=[feature_key, "action"]
        )
        loss = TD3Loss(actor, placeholder, action_spec=action_spec, num_qvalue_nets=1)
        probe = cls(loss, feature_key=feature_key)
        probe.has_critic = False
        return probe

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
        if not self.has_critic:
            raise ValueError("this probe has no critic (PolicyProbe.from_actor): pass the loss.")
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
