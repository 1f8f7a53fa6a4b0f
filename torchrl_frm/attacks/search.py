"""Gradient-free search in the l_inf ball: the check that PGD's gradients are not masked.

If a random search over the ball's corners found larger objective values than PGD, the
policy's gradients would be hiding its worst case (Athalye et al., 2018; Carlini et al., 2019).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor


def corner_search(
    objective: Callable[[Tensor], Tensor],
    features: Tensor,
    eps: float,
    samples: int,
    *,
    mask: Tensor | None = None,
    generator: torch.Generator | None = None,
    chunk: int = 64,
) -> tuple[Tensor, Tensor]:
    """The best of ``samples`` uniformly drawn corners ``eps * s``, ``s in {-1, 1}^d``, per sample.

    Args:
        objective: maps features ``[*B, d]`` to per-sample values ``[*B]`` (maximised).
        features: the clean features ``[*B, d]``.
        eps: the l_inf radius (> 0).
        samples: corners drawn per sample (>= 1).
        mask: optional boolean ``[d]``: masked-out features stay at 0.
        generator: optional, on the features' device.
        chunk: corners evaluated per batched call of ``objective``.

    Returns:
        ``(delta, value)``: the best corner ``[*B, d]`` and its objective ``[*B]``.
    """
    if not eps > 0:
        raise ValueError(f"eps must be > 0, got {eps}.")
    if samples < 1 or chunk < 1:
        raise ValueError(f"samples and chunk must be >= 1, got {samples} and {chunk}.")
    if features.ndim < 2:
        raise ValueError(f"features must be [*batch, d], got shape {tuple(features.shape)}.")
    keep = None if mask is None else mask.to(device=features.device, dtype=features.dtype)
    best_delta = torch.zeros_like(features)
    best_value = None
    with torch.no_grad():
        for start in range(0, samples, chunk):
            count = min(chunk, samples - start)
            bits = torch.randint(
                0, 2, (count, *features.shape), generator=generator, device=features.device
            )
            delta = (2 * bits - 1).to(features.dtype) * eps
            if keep is not None:
                delta = delta * keep
            values = torch.stack([objective(features + d) for d in delta])  # [count, *B]
            value, index = values.max(0)
            chosen = delta.gather(0, index.unsqueeze(0).unsqueeze(-1).expand_as(delta[:1]))[0]
            if best_value is None:
                best_value, best_delta = value, chosen
            else:
                better = value > best_value
                best_delta = torch.where(better.unsqueeze(-1), chosen, best_delta)
                best_value = torch.where(better, value, best_value)
    return best_delta, best_value
