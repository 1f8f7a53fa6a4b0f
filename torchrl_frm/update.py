"""One gradient update of a TorchRL TD3 or SAC loss: the recipes' and the learned adversaries'."""

from __future__ import annotations

import contextlib

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl._utils import timeit

CUDA_GRAPH_MODES = ("reduce-overhead", "max-autotune")
"""The ``torch.compile`` modes that capture CUDA graphs."""


class UpdateStep:
    """One gradient update of a TD3 or SAC loss: ``step(batch, update) -> {name: 0-dim tensor}``.

    TD3: the critic every update, the actor and the target networks every ``policy_delay``
    updates (``update`` counts from 1). SAC: actor, critic and temperature every update, then the
    targets. Each optimiser's loss, backward and step form one function, compiled with
    ``torch.compile`` when ``compile`` (the target update stays eager: an in-place lerp).
    Nothing here reads a value back to the host; the outputs include each optimiser's gradient
    norm (``grad_norm_<name>``). ``timer``: the prefix of its ``timeit`` sections
    (``<timer>/loss``, ``<timer>/target``).

    Args:
        loss: a TorchRL ``TD3Loss`` / ``SACLoss`` (or an FRM subclass).
        optimizers: TD3: ``{"actor": ..., "critic": ...}``; SAC: every optimiser of the loss.
        target_updater: TorchRL's ``SoftUpdate`` / ``HardUpdate`` of the loss.
        algorithm: ``"td3"`` or ``"sac"``.
        policy_delay: TD3's actor delay in updates.
        compile: compile each optimiser's step; ``compile_mode``: ``torch.compile``'s mode.
        device: where the loss lives (a GPU's timed sections synchronise it).
    """

    def __init__(
        self,
        loss,
        optimizers: dict,
        target_updater,
        *,
        algorithm: str = "td3",
        policy_delay: int = 2,
        compile: bool = False,
        compile_mode: str | None = None,
        device: torch.device | str = "cpu",
        timer: str = "update",
    ) -> None:
        if algorithm not in ("td3", "sac"):
            raise ValueError(f"algorithm must be 'td3' or 'sac', got {algorithm!r}.")
        if policy_delay < 1:
            raise ValueError(f"policy_delay must be >= 1, got {policy_delay}.")
        self.loss, self.optimizers, self.target_updater = loss, optimizers, target_updater
        self.timer = timer
        self.device = torch.device(device)
        self.algorithm = algorithm
        self.policy_delay = policy_delay
        steps = (
            {"sac": self._sac_step}
            if self.algorithm == "sac"
            else {
                "critic": self._critic_step,
                "actor": self._actor_step,
            }
        )
        if compile:
            # draw random numbers as eager torch does (TD3's target noise, SAC's samples), so
            # a compiled run computes the eager run's losses up to rounding
            torch._inductor.config.fallback_random = True
            # trace the backward too: the loss, FRM's PGD (torch.func) and the backward are one
            # graph; torch.optim breaks the graph around each optimiser step by design
            torch._dynamo.config.trace_autograd_ops = True
            steps = {name: torch.compile(fn, mode=compile_mode) for name, fn in steps.items()}
        # CUDA graphs (these modes) replay into static buffers: each step is marked as a new
        # iteration, and what it returns is copied out before the next replay overwrites it
        self._cuda_graphs = compile and compile_mode in CUDA_GRAPH_MODES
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
