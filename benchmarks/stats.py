"""Summaries the benchmarks report: medians and means with 99% BCa bootstrap intervals.

The source protocol (ALGORITHMS.md section 8) uses two-sided 99% BCa intervals from
``scipy.stats.bootstrap``. BCa is undefined when the jackknife values of the statistic are
all equal (for example a median inside a run of ties, common with bandit regrets); then the
percentile interval is reported instead, and a constant sample gets the point interval.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from scipy import stats

CONFIDENCE = 0.99
RESAMPLES = 9999

Statistic = Callable[..., np.ndarray]


class Interval(NamedTuple):
    estimate: float
    lo: float
    hi: float


def bootstrap_interval(
    sample: np.ndarray,
    statistic: Statistic = np.median,
    confidence: float = CONFIDENCE,
    resamples: int = RESAMPLES,
    seed: int = 0,
) -> Interval:
    """``statistic`` of ``sample`` with its two-sided BCa interval (percentile as fallback).

    ``statistic`` must accept ``axis=`` (``np.median``, ``np.mean``) so scipy can vectorise.
    """
    sample = np.asarray(sample, dtype=float).ravel()
    if sample.size == 0:
        raise ValueError("cannot summarise an empty sample")
    estimate = float(statistic(sample, axis=-1))
    if sample.size < 2 or np.ptp(sample) == 0.0:
        return Interval(estimate, estimate, estimate)
    for method in ("BCa", "percentile"):
        with warnings.catch_warnings():
            # scipy warns (and returns NaN) exactly when BCa is undefined; we fall back.
            warnings.simplefilter("ignore", stats.DegenerateDataWarning)
            warnings.simplefilter("ignore", RuntimeWarning)
            result = stats.bootstrap(
                (sample,),
                statistic,
                method=method,
                confidence_level=confidence,
                n_resamples=resamples,
                vectorized=True,
                rng=np.random.default_rng(seed),
            )
        lo, hi = result.confidence_interval
        if np.isfinite(lo) and np.isfinite(hi):
            return Interval(estimate, float(lo), float(hi))
    return Interval(estimate, estimate, estimate)


def median_summary(sample: np.ndarray, seed: int = 0) -> dict[str, float]:
    median, lo, hi = bootstrap_interval(sample, np.median, seed=seed)
    return {"median": median, "lo": lo, "hi": hi}


def mean_summary(sample: np.ndarray, seed: int = 0) -> dict[str, float]:
    mean, lo, hi = bootstrap_interval(sample, np.mean, seed=seed)
    return {"mean": mean, "lo": lo, "hi": hi}


def standard_error(sample: np.ndarray) -> float:
    """Standard error of the mean (0 for a single value)."""
    sample = np.asarray(sample, dtype=float).ravel()
    if sample.size < 2:
        return 0.0
    return float(np.std(sample, ddof=1) / np.sqrt(sample.size))


def mean_se(sample: np.ndarray) -> dict[str, float]:
    return {"mean": float(np.mean(sample)), "se": standard_error(sample)}


def intervals_overlap(a: dict[str, float], b: dict[str, float]) -> bool:
    """Whether two summaries' [lo, hi] intervals intersect (the comparison target)."""
    return a["lo"] <= b["hi"] and b["lo"] <= a["hi"]


def auroc(in_prior: np.ndarray, out_of_prior: np.ndarray, axis: int = -1) -> np.ndarray:
    """P(score_out > score_in), ties counted half: the Mann-Whitney U over n m, from ranks
    (vectorised over leading axes for the bootstrap)."""
    n, m = in_prior.shape[axis], out_of_prior.shape[axis]
    ranks = stats.rankdata(np.concatenate([in_prior, out_of_prior], axis=axis), axis=axis)
    out_ranks = np.take(ranks, np.arange(n, n + m), axis=axis).sum(axis=axis)
    return (out_ranks - m * (m + 1) / 2) / (n * m)


def auroc_interval(
    in_prior: np.ndarray, out_of_prior: np.ndarray, confidence: float = CONFIDENCE
) -> Interval:
    """``auroc`` with its BCa interval, both samples resampled independently."""
    result = stats.bootstrap(
        (np.asarray(in_prior, float), np.asarray(out_of_prior, float)),
        auroc,
        confidence_level=confidence,
        n_resamples=2000,
        vectorized=True,
        rng=np.random.default_rng(0),
    )
    lo, hi = result.confidence_interval
    estimate = auroc(np.asarray(in_prior), np.asarray(out_of_prior))
    return Interval(float(estimate), float(lo), float(hi))
