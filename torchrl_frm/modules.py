"""TensorDict transforms built on the PGD routine."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor

from torchrl_frm.pgd import PGDConfig


class FeaturePerturbation(TensorDictModuleBase):
    """Replace a feature entry by its worst case in a ball (l_inf or l2), against an objective.

    Reads ``in_key`` (shape ``[*batch, feature_dim]``), runs
    [`feature_pgd`][torchrl_frm.pgd.feature_pgd]
    on ``objective`` and writes ``f + delta`` to ``out_key`` (``in_key`` itself by default:
    in place). Optionally writes ``delta`` to ``delta_key``. Usable inside a
    `tensordict.nn.TensorDictSequential`, e.g. in front of a policy to attack what it
    acts on.

    Args:
        objective: maps a TensorDict (a shallow copy of the input whose ``in_key`` holds the
            candidate feature) to the values to *maximise*: a scalar or one value per sample,
            shape ``[*batch]``. E.g. ``lambda td: -critic(td)["state_action_value"].squeeze(-1)``.
        in_key: the feature entry.
        out_key: where the perturbed feature goes; defaults to ``in_key``.
        config: PGD settings (the paper's training attack by default).
        objective_in_keys: other entries the objective reads, declared for
            ``TensorDictSequential``'s key bookkeeping.
        delta_key: if given, the perturbation is written there too.
        mask: optional boolean tensor ``[feature_dim]``: the features that may be perturbed
            (``config.norm`` picks the ball).

    The parameters behind ``objective`` receive no gradient and no graph is left behind.
    """

    def __init__(
        self,
        objective: Callable[[TensorDictBase], Tensor],
        *,
        in_key: NestedKey = "observation",
        out_key: NestedKey | None = None,
        config: PGDConfig | None = None,
        objective_in_keys: Sequence[NestedKey] = (),
        delta_key: NestedKey | None = None,
        mask: Tensor | None = None,
    ) -> None:
        super().__init__()
        if not callable(objective):
            raise ValueError(f"objective must be callable, got {type(objective).__name__}.")
        self.objective = objective
        self.in_key = in_key
        self.out_key = in_key if out_key is None else out_key
        self.delta_key = delta_key
        self.config = PGDConfig() if config is None else config
        self.mask = mask
        self.in_keys = list(dict.fromkeys([in_key, *objective_in_keys]))
        self.out_keys = [self.out_key] + ([delta_key] if delta_key is not None else [])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the perturbed feature (and ``delta``) into ``tensordict`` and return it."""
        features = tensordict.get(self.in_key)
        scratch = tensordict.clone(False)

        def objective(feature: Tensor) -> Tensor:
            scratch.set(self.in_key, feature)
            return self.objective(scratch)

        delta = self.config.run(objective, features, mask=self.mask).delta
        tensordict.set(self.out_key, features + delta)
        if self.delta_key is not None:
            tensordict.set(self.delta_key, delta)
        return tensordict
