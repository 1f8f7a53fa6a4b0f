"""One gradient update of the FRM losses, and the guard that stops a run on non-finite numbers."""

from __future__ import annotations

import contextlib

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl._utils import timeit

from frm_recipes.config import CUDA_GRAPH_MODES, resolve_device


class UpdateStep:
    """The recipe's gradient step: ``step(batch, update) -> {name: 0-dim detached tensor}``.

    TD3: the critic every update, the actor and the target networks every ``optim.policy_delay``
    updates (``update`` counts from 1). SAC: actor, critic and temperature every update, then the
    targets. Each optimiser's loss, backward and step form one function, compiled with
    ``torch.compile`` when ``compile.compile`` (the target update stays eager: an in-place lerp).
    Nothing here reads a value back to the host; the outputs include each optimiser's gradient
    norm (``grad_norm_<name>``) for `NonFiniteGuard`. ``timer``: the prefix of its ``timeit``
    sections (``<timer>/loss``, ``<timer>/target``).
    """

    def __init__(
        self, cfg: dict, loss, optimizers: dict, target_updater, timer: str = "update"
    ) -> None:
        self.loss, self.optimizers, self.target_updater = loss, optimizers, target_updater
        self.timer = timer
        self.device = resolve_device(cfg["env"]["device"])
        self.algorithm = cfg["loss"]["algorithm"]
        self.policy_delay = cfg["optim"]["policy_delay"]
        steps = (
            {"sac": self._sac_step}
            if self.algorithm == "sac"
            else {
                "critic": self._critic_step,
                "actor": self._actor_step,
            }
        )
        if cfg["compile"]["compile"]:
            # draw random numbers as eager torch does (TD3's target noise, SAC's samples), so
            # a compiled run computes the eager run's losses up to rounding
            torch._inductor.config.fallback_random = True
            # trace the backward too: the loss, FRM's PGD (torch.func) and the backward are one
            # graph; torch.optim breaks the graph around each optimiser step by design
            torch._dynamo.config.trace_autograd_ops = True
            mode = cfg["compile"]["compile_mode"]
            steps = {name: torch.compile(fn, mode=mode) for name, fn in steps.items()}
        # CUDA graphs (these modes) replay into static buffers: each step is marked as a new
        # iteration, and what it returns is copied out before the next replay overwrites it
        self._cuda_graphs = cfg["compile"]["compile"] and cfg["compile"]["compile_mode"] in (
            CUDA_GRAPH_MODES
        )
        self._steps = steps

    def __call__(self, batch: TensorDictBase, update: int) -> dict[str, Tensor]:
        """One update on ``batch``; the targets move when the actor does."""
        sac = self.algorithm == "sac"
        moves_actor = sac or update % self.policy_delay == 0
        with timed(f"{self.timer}/loss", self.device):
            if sac:
                metrics = self._run("sac", batch, *self.optimizers)
            else:
                metrics = self._run("critic", batch, "critic")
                if moves_actor:
                    metrics.update(self._run("actor", batch, "actor"))
        if moves_actor:
            with timed(f"{self.timer}/target", self.device):
                self.target_updater.step()
        return metrics

    def _run(self, name: str, batch: TensorDictBase, *optimizers: str) -> dict[str, Tensor]:
        for key in optimizers:  # outside the compiled function: dynamo skips zero_grad
            self.optimizers[key].zero_grad(set_to_none=True)
        if not self._cuda_graphs:
            return self._steps[name](batch)
        torch.compiler.cudagraph_mark_step_begin()
        return {key: value.clone() for key, value in self._steps[name](batch).items()}

    def _backward_and_step(self, value: Tensor, *names: str) -> dict[str, Tensor]:
        value.backward()
        norms = {}
        for name in names:
            optimizer = self.optimizers[name]
            grads = [p.grad for group in optimizer.param_groups for p in group["params"]]
            norms[f"grad_norm_{name}"] = torch.nn.utils.get_total_norm(
                [g for g in grads if g is not None]
            )
            optimizer.step()
        return norms

    def _critic_step(self, batch: TensorDictBase) -> dict[str, Tensor]:
        value, metadata = self.loss.value_loss(batch)
        norms = self._backward_and_step(value, "critic")
        return {"loss_qvalue": value.detach(), **_scalars(metadata), **norms}

    def _actor_step(self, batch: TensorDictBase) -> dict[str, Tensor]:
        value, metadata = self.loss.actor_loss(batch)
        norms = self._backward_and_step(value, "actor")
        return {"loss_actor": value.detach(), **_scalars(metadata), **norms}

    def _sac_step(self, batch: TensorDictBase) -> dict[str, Tensor]:
        out = self.loss(batch)
        total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
        norms = self._backward_and_step(total, *self.optimizers)
        return {**_scalars(out), **norms}


def _scalars(metadata: dict) -> dict[str, Tensor]:
    return {
        key: value.detach()
        for key, value in metadata.items()
        if torch.is_tensor(value) and value.numel() == 1
    }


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


@contextlib.contextmanager
def timed(name: str, device: torch.device):
    """TorchRL's ``timeit(name)`` around a section, synchronising a GPU at the section's end.

    CUDA kernels run asynchronously: without the sync the timer would measure their launches
    and charge their work to whichever later section first waits for it. On a CPU this is
    ``timeit`` itself. The cost on a GPU: one sync per timed section (3 per update).
    """
    with timeit(name):
        yield
        if device.type == "cuda":
            torch.cuda.synchronize(device)
