"""Bootstrap summaries: BCa intervals cover the truth, degenerate samples are handled."""

import warnings

import numpy as np
import pytest

from benchmarks import stats

REPLICATES, SIZE, RESAMPLES = 200, 40, 1000


def _intervals(statistic, draw):
    rng = np.random.default_rng(7)
    return np.array(
        [
            stats.bootstrap_interval(draw(rng), statistic, resamples=RESAMPLES, seed=i)
            for i in range(REPLICATES)
        ]
    )


@pytest.mark.parametrize(
    ("statistic", "truth"), [(np.mean, 1.0), (np.median, np.log(2.0))], ids=["mean", "median"]
)
def test_bca_interval_covers_the_truth_of_a_skewed_distribution(statistic, truth):
    intervals = _intervals(statistic, lambda rng: rng.exponential(size=SIZE))
    _, lo, hi = intervals.T
    assert np.mean((lo <= truth) & (truth <= hi)) >= 0.95  # nominal 0.99, binomial sd ~0.01
    # ... and is informative: both statistics have a standard error of about 0.16 here, so a
    # 99% interval is about 2 x 2.58 x 0.16 = 0.8 wide.
    assert 0.5 < np.median(hi - lo) < 1.2


def test_constant_sample_gets_the_point_interval_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert stats.bootstrap_interval(np.full(30, 0.25)) == (0.25, 0.25, 0.25)
        assert stats.median_summary(np.zeros(5)) == {"median": 0.0, "lo": 0.0, "hi": 0.0}
        assert stats.bootstrap_interval(np.array([3.0]), np.mean) == (3.0, 3.0, 3.0)


def test_median_inside_ties_falls_back_to_a_finite_interval():
    # 20 zeros and 10 positives: every jackknife median is 0, so BCa is undefined.
    sample = np.concatenate([np.zeros(20), np.linspace(0.1, 1.0, 10)])
    median, lo, hi = stats.bootstrap_interval(sample, np.median)
    assert median == 0.0
    assert np.isfinite([lo, hi]).all() and lo <= median <= hi < 1.0


def test_standard_error_and_mean_summaries():
    sample = np.array([1.0, 2.0, 3.0, 4.0])
    assert stats.standard_error(sample) == pytest.approx(np.std(sample, ddof=1) / 2.0)
    assert stats.standard_error(np.array([5.0])) == 0.0
    assert stats.mean_se(sample) == {"mean": 2.5, "se": pytest.approx(0.6454972)}
    summary = stats.mean_summary(np.arange(50.0))
    assert summary["lo"] < summary["mean"] == 24.5 < summary["hi"]
    assert stats.intervals_overlap({"lo": 0, "hi": 1}, {"lo": 1, "hi": 2})
    assert not stats.intervals_overlap({"lo": 0, "hi": 1}, {"lo": 1.5, "hi": 2})
    with pytest.raises(ValueError, match="empty"):
        stats.bootstrap_interval(np.array([]))


def test_auroc_counts_ties_half_and_its_interval_covers_it():
    rng = np.random.default_rng(0)
    in_prior, out_of_prior = rng.integers(0, 5, 40).astype(float), rng.integers(1, 6, 30) * 1.0
    pairs = out_of_prior[None, :] - in_prior[:, None]
    expected = (pairs > 0).mean() + 0.5 * (pairs == 0).mean()
    assert stats.auroc(in_prior, out_of_prior) == pytest.approx(expected)
    interval = stats.auroc_interval(in_prior, out_of_prior)
    assert interval.lo < interval.estimate < interval.hi
    assert stats.auroc(in_prior, in_prior + 10.0) == 1.0
