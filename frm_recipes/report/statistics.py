"""The page's statistics: mean +- std, the seed bootstrap and its verdicts, rank correlation.

Resampling is scipy's (``scipy.stats.bootstrap``, percentile intervals, 10,000 resamples): the
seeds of each variant are resampled independently, a statistic of the variants' resampled means
is computed per resample, and its 2.5 and 97.5 percentiles bound the 95% interval.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numpy as np
from scipy import stats

from frm_recipes.report.formatting import bounds, number, signed

RESAMPLES = 10_000
SEED = 0
"""The generator seed of every resampling: the same records give the same page."""


def mean_std(values: list[float]) -> str:
    """``mean +- sample std`` (``-`` without values, no std with one)."""
    if not values:
        return "-"
    if len(values) == 1:
        return f"{number(values[0])} (1 seed)"
    return f"{number(np.mean(values))} +- {number(np.std(values, ddof=1))}"


def enough(samples: dict[str, list[float]]) -> bool:
    """At least two seeds of every variant involved."""
    return all(len(values) >= 2 for values in samples.values())


def bootstrap(
    samples: dict[str, list[float]],
    statistic: Callable[[dict[str, np.ndarray]], np.ndarray],
    rng: np.random.Generator,
) -> np.ndarray:
    """``RESAMPLES`` draws of ``statistic({variant: resampled mean})``, seeds drawn per variant."""
    names = list(samples)

    def of_means(*resampled: np.ndarray, axis: int = -1) -> np.ndarray:
        return statistic({n: r.mean(axis) for n, r in zip(names, resampled, strict=True)})

    data = tuple(np.asarray(samples[n], dtype=float) for n in names)
    return _resample(data, of_means, rng, paired=False)


def _resample(
    data: tuple[np.ndarray, ...], statistic: Callable, rng: np.random.Generator, paired: bool
) -> np.ndarray:
    """``scipy.stats.bootstrap``'s draws of a vectorised ``statistic(*data, axis)``."""
    with warnings.catch_warnings():  # scipy warns of degenerate draws; the caller handles them
        warnings.simplefilter("ignore", stats.DegenerateDataWarning)
        result = stats.bootstrap(
            data,
            statistic,
            n_resamples=RESAMPLES,
            vectorized=True,
            paired=paired,
            method="percentile",
            rng=rng,
        )
    return result.bootstrap_distribution


def interval(draws: np.ndarray) -> tuple[float, float]:
    """The percentile 95% interval of bootstrap draws."""
    low, high = np.percentile(draws, [2.5, 97.5])
    return float(low), float(high)


def verdict_above(low: float, high: float, threshold: float) -> str:
    """The claim "the statistic exceeds ``threshold``" from its 95% interval."""
    if low > threshold:
        return "held"
    if high < threshold:
        return "not held"
    return "inconclusive"


def lowest_of_all(samples: dict[str, list[float]], variant: str, rng: np.random.Generator) -> str:
    """The claim "``variant`` has the lowest mean" of all ``samples``.

    Held when every other variant's 95% CI of (other - variant) lies above 0, not held when one
    lies below 0, inconclusive otherwise.
    """
    intervals = [
        interval(bootstrap(samples, lambda m, o=other: m[o] - m[variant], rng))
        for other in samples
        if other != variant
    ]
    if all(low > 0 for low, _ in intervals):
        return "held"
    return "not held" if any(high < 0 for _, high in intervals) else "inconclusive"


def rank_correlation(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    """Spearman's rho along ``axis``: Pearson's r of the ranks (nan where one side is constant)."""
    rx, ry = stats.rankdata(x, axis=axis), stats.rankdata(y, axis=axis)
    with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
        warnings.simplefilter("ignore", stats.ConstantInputWarning)
        return stats.pearsonr(rx, ry, axis=axis).statistic


def correlation_interval(
    x: list[float], y: list[float], rng: np.random.Generator
) -> tuple[float, float, float]:
    """Spearman's rho of ``x`` and ``y`` and its percentile 95% interval (bootstrap over pairs)."""
    x_arr, y_arr = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    draws = _resample((x_arr, y_arr), rank_correlation, rng, paired=True)
    low, high = np.nanpercentile(draws, [2.5, 97.5])
    return float(stats.spearmanr(x_arr, y_arr).statistic), float(low), float(high)


def correlation_cell(x: list[float], y: list[float], rng: np.random.Generator) -> str:
    """``rho [low, high]`` of :func:`correlation_interval`; ``-`` with fewer than 3 pairs."""
    if len(x) < 3:
        return "-"
    rho, low, high = correlation_interval(x, y, rng)
    return f"{signed(rho, 2)} {bounds(low, high, 2)}"
