"""The recipe's gradient step built from its config, and the guard against non-finite numbers."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor

from frm_recipes.config import resolve_device
from torchrl_frm.update import UpdateStep


def make_update_step(
    cfg: dict, loss, optimizers: dict, target_updater, timer: str = "update"
) -> UpdateStep:
    """`torchrl_frm.update.UpdateStep` as the config sets it.

    Reads ``loss.algorithm``, ``optim.policy_delay``, ``compile.*`` and ``env.device``.
    """
    return UpdateStep(
        loss,
        optimizers,
        target_updater,
        algorithm=cfg["loss"]["algorithm"],
        policy_delay=cfg["optim"]["policy_delay"],
        compile=cfg["compile"]["compile"],
        compile_mode=cfg["compile"]["compile_mode"],
        device=resolve_device(cfg["env"]["device"]),
        timer=timer,
    )


class NonFiniteError(RuntimeError):
    """A loss, gradient or observation became NaN or infinite: the run stops."""


class NonFiniteGuard:
    """Stops a diverging run, at the cost of one host read per collected batch (not per update).

    `watch` notes, on the values' device, the first update at which any watched scalar
    (losses, gradient norms) was not finite; `check` reads that back and raises
    `NonFiniteError` naming the quantity and the update. `check_batch` raises at
    once on a collected batch with a non-finite observation or reward (one host read too).
    """

    def __init__(self) -> None:
        self._first: dict[tuple[str, ...], Tensor] = {}

    def watch(self, values: dict[str, Tensor], update: int) -> None:
        """Record which of ``values`` (0-dim tensors) are non-finite at ``update``."""
        names = tuple(values)
        bad = ~torch.isfinite(torch.stack([v.reshape(()).float() for v in values.values()]))
        first = self._first.get(names)
        if first is None:
            first = torch.full_like(bad, -1, dtype=torch.long)
        self._first[names] = torch.where(bad & (first < 0), update, first)

    def check(self, frames: int) -> None:
        """Raise `NonFiniteError` if any watched value was non-finite so far."""
        found = []
        for names, first in self._first.items():
            found += [(u, n) for u, n in zip(first.tolist(), names, strict=True) if u >= 0]
        if found:
            update, name = min(found)
            raise NonFiniteError(
                f"non-finite {name} at update {update} (checked at {frames} frames)"
            )

    @staticmethod
    def check_batch(batch: TensorDictBase, frames: int) -> None:
        """Raise `NonFiniteError` if a float entry of a collected batch is non-finite."""
        keys = [
            key
            for key in ("observation", ("next", "observation"), ("next", "reward"))
            if batch.get(key, None) is not None
        ]
        finite = torch.stack([torch.isfinite(batch.get(key)).all() for key in keys]).tolist()
        for key, ok in zip(keys, finite, strict=True):
            if not ok:
                name = key if isinstance(key, str) else "/".join(key)
                raise NonFiniteError(
                    f"non-finite {name} in the batch collected up to {frames} frames"
                )
