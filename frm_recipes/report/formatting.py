"""The one way the pages print a number: rates and their differences, intervals, ratios."""

from __future__ import annotations

DIGITS = 3
"""Decimals of a rate, a route completion or a difference of them."""


def number(value: float | None, digits: int = DIGITS) -> str:
    """``0.245`` (``-`` for None)."""
    return "-" if value is None else f"{value:.{digits}f}"


def signed(value: float, digits: int = DIGITS) -> str:
    """``+0.012``: a difference, with its sign."""
    return f"{value:+.{digits}f}"


def bounds(low: float, high: float, digits: int = DIGITS) -> str:
    """``[-0.042, +0.066]``: a 95% interval of a difference."""
    return f"[{signed(low, digits)}, {signed(high, digits)}]"


def times(value: float, digits: int = 2) -> str:
    """``0.15x``."""
    return f"{value:.{digits}f}x"


def percent(value: float) -> str:
    """``42%``: a share, to the percent."""
    return f"{value:.0%}"


def significant(value: float, digits: int = 3) -> str:
    """``0.0123``: a figure of any size, to ``digits`` significant digits."""
    return f"{value:.{digits}g}"
