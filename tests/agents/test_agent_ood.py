"""The GP-evidence OOD score: invariances, separation of rough from smooth data, the ring."""

import numpy as np
import pytest

from agents.belief import ood

SMOOTH = [0.1, 0.171, 0.2924, 0.5]


def gp_draws(rng, lengthscale: float, campaigns: int, n: int = 20, dims: int = 2):
    """Noise-free GP function values at uniform points: (x [B, n, D], y [B, n])."""
    x = rng.uniform(size=(campaigns, n, dims))
    sq = ((x[:, :, None] - x[:, None]) ** 2).sum(-1)
    chol = np.linalg.cholesky(np.exp(-0.5 * sq / lengthscale**2) + 1e-6 * np.eye(n))
    return x, (chol @ rng.normal(size=(campaigns, n, 1)))[..., 0]


def test_surprise_ignores_the_outcome_unit_and_the_order_of_points():
    rng = np.random.default_rng(0)
    x, y = gp_draws(rng, 0.2, 1)
    base = ood.surprise(x[0], y[0], np.asarray(SMOOTH))
    assert ood.surprise(x[0], 1e3 * y[0] - 7.0, np.asarray(SMOOTH)) == pytest.approx(base, 1e-6)
    order = rng.permutation(len(y[0]))
    assert ood.surprise(x[0, order], y[0, order], np.asarray(SMOOTH)) == pytest.approx(base, 1e-6)


def test_rough_functions_are_more_surprising_than_functions_of_the_training_smoothness():
    rng = np.random.default_rng(1)
    smooth, rough = gp_draws(rng, 0.3, 64), gp_draws(rng, 0.03, 64)
    calibration = ood.statistics(*smooth, SMOOTH)
    in_prior = ood.trace_scores(calibration, *gp_draws(rng, 0.3, 64))[:, -1]
    out_of_prior = ood.trace_scores(calibration, *rough)[:, -1]
    assert abs(np.median(in_prior)) < 1.0  # standardised: in-prior campaigns score about 0
    separated = (out_of_prior[:, None] > in_prior[None, :]).mean()
    assert separated > 0.9, separated


def test_ring_overwrites_the_oldest_slot_and_scores_match_the_batched_trace():
    rng = np.random.default_rng(2)
    x, y = gp_draws(rng, 0.2, 8, n=30)
    calibration = ood.statistics(x, y, SMOOTH, window=10)
    belief = {"t": 0, **ood.empty_ring(2, window=10)}
    trace = ood.trace_scores(calibration, x[:1], y[:1])[0]
    for t in range(30):
        belief = {"t": t + 1, **ood.remember(belief, t, x[0, t], y[0, t])}
        assert belief["recent_y"][t % 10] == y[0, t]  # exactly: float64
        assert ood.score(calibration, belief) == pytest.approx(trace[t], rel=1e-3, abs=1e-3)
    assert ood.score(calibration, {"t": 1, **ood.empty_ring(2, window=10)}) == 0.0
