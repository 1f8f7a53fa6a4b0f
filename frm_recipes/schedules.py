"""The schedules of a run: eps and PGD step, learning rate and the adversary's probability."""

from __future__ import annotations

import torch
from torch import Tensor

from frm_recipes.config import adversary_training_on
from torchrl_frm.envs import adversarial_probability


def step_size_at(cfg: dict, eps: float) -> float:
    """The PGD step at radius ``eps``: ``loss.step_size``, or ``eps / loss.step_ratio`` if set.

    A zero ``eps`` (the warm-up's start) keeps the step of the final eps: PGD does not run then.
    """
    loss = cfg["loss"]
    ratio = loss.get("step_ratio")  # records made before the key existed lack it
    radius = eps if eps > 0 else float(loss["eps"])
    return float(loss["step_size"]) if ratio is None or radius == 0 else radius / ratio


def eps_at(cfg: dict, frames: int) -> float:
    """Eps under the optional linear warm-up."""
    warmup = cfg["loss"]["eps_warmup_frames"]
    scale = 1.0 if warmup == 0 else min(1.0, frames / warmup)
    return float(cfg["loss"]["eps"]) * scale


def lr_at(cfg: dict, frames: int) -> float:
    """The learning rate at ``frames`` collected.

    ``optim.lr`` through the random warm-up, then linear to ``optim.lr * optim.lr_end_factor`` at
    ``collector.total_frames`` (factor 1.0: constant, CAT's).
    """
    col, optim = cfg["collector"], cfg["optim"]
    start, end = col["init_random_frames"], col["total_frames"]
    progress = min(1.0, max(0.0, (frames - start) / (end - start)))
    return float(optim["lr"]) * (1.0 - (1.0 - optim["lr_end_factor"]) * progress)


def set_lr(optimizers: dict[str, torch.optim.Optimizer], lr: float) -> None:
    """Set every parameter group of ``optimizers`` to ``lr`` (a tensor lr is filled in place)."""
    for optimizer in optimizers.values():
        for group in optimizer.param_groups:
            if isinstance(group["lr"], Tensor):
                group["lr"].fill_(lr)
            else:
                group["lr"] = lr


def adversary_probability_at(cfg: dict, frames: int) -> float:
    """CAT's schedule at ``frames`` collected."""
    col = cfg["collector"]
    return adversarial_probability(
        frames, col["total_frames"], col["adversary_slope"], col["adversary_cap"]
    )


PHASES = ("both", "victim", "adversary")
"""Who learns from a batch in adversarial training (`training_phase`)."""


def training_phase(cfg: dict, frames: int) -> str:
    """Who learns from the batch collected after ``frames`` frames: one of `PHASES`.

    ``adversary_training.schedule``: ``simultaneous`` (``"both"``, every batch) or
    ``alternating`` (ATLA's phases: ``victim_phase_frames`` in which only the victim learns, then
    ``adversary_phase_frames`` in which only the adversary does, repeated from frame 0). A batch
    belongs to the phase its first frame falls in. Without adversary training: ``"victim"``.
    """
    if not adversary_training_on(cfg):
        return "victim"
    adv = cfg["adversary_training"]
    if adv["schedule"] == "simultaneous":
        return "both"
    victim, adversary = adv["victim_phase_frames"], adv["adversary_phase_frames"]
    return "victim" if frames % (victim + adversary) < victim else "adversary"
