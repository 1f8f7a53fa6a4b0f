"""The one feature-space PGD routine of torchrl_frm.

Every perturbation in the package (the FRM losses, the TensorDict transform, the robustness
metrics and the closed-loop attacks) calls [`feature_pgd`][torchrl_frm.pgd.feature_pgd]. It is pure
torch: it knows nothing
of TorchRL, networks or keys, only an objective of a feature tensor and a ball around it: the
paper's l_inf ball or an l2 ball, optionally restricted to a subset of the features (a mask).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import torch
from torch import Tensor

StepRule = Literal["sign", "gradient"]
Start = Literal["zero", "random"]
Norm = Literal["linf", "l2"]

_STEP_RULES = ("sign", "gradient")
_STARTS = ("zero", "random")
_NORMS = ("linf", "l2")


class PGDResult(NamedTuple):
    """What [`feature_pgd`][torchrl_frm.pgd.feature_pgd] returns.

    Attributes:
        delta: the perturbation, shape of ``features``, detached, ``|delta|_inf <= eps``.
        objective_at_start: the objective evaluated at the starting point (per sample when the
            objective returns per-sample values), detached; ``None`` when no step was taken.
            With ``start="zero"`` it is the clean objective, obtained at no extra cost.
        objective_at_end: the objective at ``features + delta`` when ``restarts > 0`` (it is
            needed to pick the best restart), else ``None``.

    ``|delta|_inf <= eps`` reads ``|delta|_2 <= eps`` for ``norm="l2"``; masked-out features of
    ``delta`` are exactly zero.
    """

    delta: Tensor
    objective_at_start: Tensor | None
    objective_at_end: Tensor | None


def check_pgd_args(
    eps: float,
    step_size: float,
    num_steps: int,
    step_rule: str = "sign",
    start: str = "zero",
    restarts: int = 0,
    norm: str = "linf",
) -> None:
    """Raise ``ValueError`` unless the PGD settings are valid.

    Valid means: ``eps`` finite and ``>= 0``, ``step_size`` finite and ``> 0``, ``num_steps`` and
    ``restarts`` non-negative integers, ``step_rule`` in ``{"sign", "gradient"}``, ``start`` in
    ``{"zero", "random"}`` and ``norm`` in ``{"linf", "l2"}``.
    """
    for name, value in (("eps", eps), ("step_size", step_size)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{name} must be a real number, got {value!r}.")
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}.")
    if eps < 0:
        raise ValueError(f"eps must be >= 0, got {eps}.")
    if step_size <= 0:
        raise ValueError(f"step_size must be > 0, got {step_size}.")
    for name, value in (("num_steps", num_steps), ("restarts", restarts)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {value!r}.")
    if step_rule not in _STEP_RULES:
        raise ValueError(f"step_rule must be one of {_STEP_RULES}, got {step_rule!r}.")
    if start not in _STARTS:
        raise ValueError(f"start must be one of {_STARTS}, got {start!r}.")
    if norm not in _NORMS:
        raise ValueError(f"norm must be one of {_NORMS}, got {norm!r}.")


def _check_features(features: Tensor, check_finite: bool) -> None:
    if not isinstance(features, Tensor):
        raise ValueError(f"features must be a torch.Tensor, got {type(features).__name__}.")
    if not features.is_floating_point():
        raise ValueError(f"features must have a floating dtype, got {features.dtype}.")
    if features.ndim == 0:
        raise ValueError("features must have at least one dimension (the feature dimension).")
    if check_finite and not bool(torch.isfinite(features).all()):
        raise ValueError("features contain NaN or infinite values.")


def check_feature_mask(mask: Tensor | None, features: Tensor) -> Tensor | None:
    """``mask`` as a float tensor on ``features``' device (1: perturbable, 0: fixed), or None.

    Raises ``ValueError`` unless ``mask`` is a boolean tensor of shape ``[feature_dim]``. (A mask
    that keeps no feature is valid here and gives ``delta = 0``; the FRM losses refuse one.)
    """
    if mask is None:
        return None
    if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
        raise ValueError(f"mask must be a boolean tensor, got {mask!r}.")
    if mask.shape != features.shape[-1:]:
        raise ValueError(
            f"mask must have shape [feature_dim] = {tuple(features.shape[-1:])}, "
            f"got {tuple(mask.shape)}."
        )
    return mask.to(device=features.device, dtype=features.dtype)


def _l2_norm(x: Tensor) -> Tensor:
    return x.norm(dim=-1, keepdim=True)


def _project(delta: Tensor, eps: float | Tensor, norm: str) -> Tensor:
    if norm == "linf":
        return delta.clamp_(-eps, eps)
    # reciprocal() * eps is what ``float / Tensor`` computes: a 0-dim eps gives the same bits
    return delta * (_l2_norm(delta).clamp_min(eps).reciprocal() * eps)


def _random_start(
    features: Tensor,
    eps: float,
    norm: str,
    mask: Tensor | None,
    generator: torch.Generator | None,
) -> Tensor:
    """Uniform in the (masked) l_inf ball; for l2 a uniform direction at radius ``eps U^(1/d)``."""
    shape, kwargs = features.shape, {"device": features.device, "dtype": features.dtype}
    if norm == "linf":
        start = (2.0 * torch.rand(shape, generator=generator, **kwargs) - 1.0) * eps
        return start if mask is None else start * mask
    direction = torch.randn(shape, generator=generator, **kwargs)
    if mask is not None:
        direction = direction * mask
    dim = shape[-1] if mask is None else mask.sum()
    radius = eps * torch.rand((*shape[:-1], 1), generator=generator, **kwargs) ** (1.0 / dim)
    return direction / _l2_norm(direction).clamp_min(1e-12) * radius


def _direction(grad: Tensor, step_rule: str, norm: str, mask: Tensor | None) -> Tensor:
    """The ascent step direction: the ball's steepest ascent (``sign``) or the raw gradient."""
    if mask is not None:
        grad = grad * mask
    if step_rule == "gradient":
        return grad
    if norm == "linf":
        return grad.sign()
    return grad / _l2_norm(grad).clamp_min(1e-12)


def _single_run(
    objective: Callable[[Tensor], Tensor],
    features: Tensor,
    delta: Tensor,
    eps: float,
    step_size: float,
    num_steps: int,
    step_rule: str,
    norm: str,
    mask: Tensor | None,
) -> tuple[Tensor, Tensor | None]:
    def summed(delta: Tensor) -> tuple[Tensor, Tensor]:
        value = objective(features + delta)
        return value.sum(), value.detach()

    # torch.func's gradient, not torch.autograd.grad: it traces into one torch.compile graph
    grad_and_value = torch.func.grad_and_value(summed, has_aux=True)
    objective_at_start = None
    for step in range(num_steps):
        grad, (_, value) = grad_and_value(delta)
        if step == 0:
            objective_at_start = value
        direction = _direction(grad, step_rule, norm, mask)
        delta = _project(delta + step_size * direction, eps, norm)
    return delta.detach(), objective_at_start


def feature_pgd(
    objective: Callable[[Tensor], Tensor],
    features: Tensor,
    *,
    eps: float,
    step_size: float,
    num_steps: int,
    step_rule: StepRule = "sign",
    start: Start = "zero",
    restarts: int = 0,
    norm: Norm = "linf",
    mask: Tensor | None = None,
    generator: torch.Generator | None = None,
    check_finite: bool = True,
) -> PGDResult:
    """Approximately maximise ``objective(features + delta)`` over ``|delta| <= eps``.

    Projected gradient ascent (the paper's eq. 5): ``delta <- clip(delta + step_size * d, -eps,
    eps)`` for ``num_steps`` steps, with ``d = sign(grad)`` (``step_rule="sign"``, standard
    l_inf PGD) or ``d = grad`` (``step_rule="gradient"``, eq. 5 literally). With ``norm="l2"``
    the ball is ``|delta|_2 <= eps``, ``"sign"`` steps along ``grad / |grad|_2`` (the l2 ball's
    steepest ascent, as sign is l_inf's) and the projection rescales ``delta`` onto the ball.
    With ``mask``, only the features where it is ``True`` move (gradient, start and steps are
    masked; the l2 ball is the masked subspace's). Samples are independent: the gradient of
    ``objective(...).sum()`` is taken, so a per-sample objective gives each sample its own
    ascent direction (and, for l2, its own normalisation over the last dimension).

    Only the gradient with respect to ``delta`` is asked of autograd: parameters never receive
    ``.grad``, and no graph outlives the call. Works under ``torch.no_grad()`` and on any device.

    Args:
        objective: maps a feature tensor of the shape of ``features`` to either a scalar or
            per-sample values of shape ``features.shape[:-1]``. Larger is "worse" (it is maximised).
        features: the clean features, any float dtype, shape ``[*batch, feature_dim]``.
        eps: the ball's radius (l_inf or l2), in feature units. ``eps == 0`` returns zeros at once.
        step_size: PGD step size (the paper's alpha; 0.01 in the paper).
        num_steps: number of ascent steps K (3 in the paper).
        step_rule: ``"sign"`` (default) or ``"gradient"``.
        start: ``"zero"`` (the paper: ``delta_0 = 0``) or ``"random"`` (uniform in the ball).
        restarts: extra runs from random starts; the per-sample best run is kept. Needs a
            per-sample objective.
        norm: ``"linf"`` (default, the paper) or ``"l2"``.
        mask: optional boolean tensor ``[feature_dim]``: the features that may be perturbed.
        generator: optional random generator for the random starts.
        check_finite: raise on NaN or infinite features. The check reads a value back to the
            host (a device sync); the FRM losses turn it off inside a training step, where a
            non-finite feature shows as a non-finite loss.

    Returns:
        A [`PGDResult`][torchrl_frm.pgd.PGDResult] ``(delta, objective_at_start,
        objective_at_end)``.

    Raises:
        ValueError: on invalid settings, non-float or non-finite features, a bad mask, or a
            restart request with an objective that is not per-sample.
    """
    config = PGDConfig(eps, step_size, num_steps, step_rule, start, restarts, norm)  # validates
    return config.run(objective, features, generator, check_finite, mask)


def _checked_pgd(
    objective: Callable[[Tensor], Tensor],
    features: Tensor,
    eps: float,
    step_size: float,
    num_steps: int,
    step_rule: str,
    start: str,
    restarts: int,
    norm: str,
    mask: Tensor | None,
    generator: torch.Generator | None,
    check_finite: bool,
    zero_radius: bool,
) -> PGDResult:
    """`feature_pgd` once its settings are known to be valid (a `PGDConfig` validated them).

    No Python test of a float setting here (``zero_radius`` is ``eps == 0``, read by the
    config): under torch.compile a scheduled eps is a symbolic float, which a Python test would
    turn into a constant of the graph, and every new eps into a recompile.
    """
    _check_features(features, check_finite)
    mask = check_feature_mask(mask, features)
    features = features.detach()
    if zero_radius:
        return PGDResult(torch.zeros_like(features), None, None)

    with torch.enable_grad():
        first_start = (
            torch.zeros_like(features)
            if start == "zero"
            else _random_start(features, eps, norm, mask, generator)
        )
        delta, objective_at_start = _single_run(
            objective, features, first_start, eps, step_size, num_steps, step_rule, norm, mask
        )
    if restarts == 0:
        return PGDResult(delta, objective_at_start, None)

    batch_shape = features.shape[:-1]
    with torch.no_grad():
        best_value = objective(features + delta)
    if best_value.shape != batch_shape:
        raise ValueError(
            "restarts need a per-sample objective of shape "
            f"{tuple(batch_shape)}, got {tuple(best_value.shape)}."
        )
    for _ in range(restarts):
        with torch.enable_grad():
            candidate, _ = _single_run(
                objective,
                features,
                _random_start(features, eps, norm, mask, generator),
                eps,
                step_size,
                num_steps,
                step_rule,
                norm,
                mask,
            )
        with torch.no_grad():
            value = objective(features + candidate)
        better = value > best_value
        delta = torch.where(better.unsqueeze(-1), candidate, delta)
        best_value = torch.where(better, value, best_value)
    return PGDResult(delta, objective_at_start, best_value)


@dataclass(frozen=True)
class PGDConfig:
    """Validated settings of one PGD attack; see `feature_pgd` for their meaning.

    The defaults are the paper's training attack (eps 0.05, step 0.01, 3 steps, zero start).
    `evaluation` builds the stronger attack used to *measure* robustness.
    """

    eps: float = 0.05
    step_size: float = 0.01
    num_steps: int = 3
    step_rule: StepRule = "sign"
    start: Start = "zero"
    restarts: int = 0
    norm: Norm = "linf"
    zero_radius: bool = field(init=False, repr=False, compare=False)
    """``eps == 0``, read once here: a compiled step tests this flag, not the scheduled float."""

    def __post_init__(self) -> None:
        check_pgd_args(
            self.eps,
            self.step_size,
            self.num_steps,
            self.step_rule,
            self.start,
            self.restarts,
            self.norm,
        )
        object.__setattr__(self, "zero_radius", self.eps == 0)

    @classmethod
    def evaluation(
        cls, eps: float = 0.05, num_steps: int = 20, restarts: int = 2, norm: Norm = "linf"
    ) -> PGDConfig:
        """A strong attack for evaluation: step ``eps / 4``, random start, ``restarts`` restarts.

        Random starts matter: objectives minimised at ``delta = 0`` (a KL, an action deviation)
        have a zero gradient there, so a zero start never moves.
        """
        step = eps / 4 if eps > 0 else 1.0
        return cls(eps, step, num_steps, "sign", "random", restarts, norm)

    def run(
        self,
        objective: Callable[[Tensor], Tensor],
        features: Tensor,
        generator: torch.Generator | None = None,
        check_finite: bool = True,
        mask: Tensor | None = None,
        eps: Tensor | None = None,
        step_size: Tensor | None = None,
    ) -> PGDResult:
        """Run `feature_pgd` with these settings (``mask``: the perturbable features).

        ``eps`` / ``step_size``: tensors holding the fields' values, read instead of the floats
        (a compiled step's scheduled values: a float would be a constant of its graph).
        """
        # the fields one by one: asdict deep-copies them, and under torch.compile a guard on
        # each float's identity would recompile for every new eps
        return _checked_pgd(
            objective,
            features,
            self.eps if eps is None else eps,
            self.step_size if step_size is None else step_size,
            self.num_steps,
            self.step_rule,
            self.start,
            self.restarts,
            self.norm,
            mask,
            generator,
            check_finite,
            self.zero_radius,
        )
