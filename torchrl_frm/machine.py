"""What a record says it was measured on."""

from __future__ import annotations

import platform

import torch


def machine_label() -> str:
    """``"<architecture>, <torch threads> threads"``: what a record says it was measured on."""
    return f"{platform.machine()}, {torch.get_num_threads()} threads"
