"""Out-of-distribution score of a campaign: how unlike the training prior its recent data are.

A belief keeps its last ``window`` observations (frame point, outcome) in a ring of fixed
shape (``remember``). Their surprise is the negative log marginal likelihood per observation
under an isotropic squared-exponential GP whose length-scale is one of the training prior's,
best over a small grid of length-scale, signal and noise scale (``surprise``). Outcomes are
standardised within the window first, so a lab's unit of measurement does not move the
score. The score is that surprise standardised against in-prior held-out campaigns at the
same step (``statistics``, kept in the model card): about 0 in prior, large when not.

Why not the agent's own predictive NLL: on held-out campaigns it separated a rougher GP prior
from the training priors with AUROC 0.81 after 20 observations, where this evidence reached
0.98 (``benchmarks/laplace.py``); the network's decoder is smooth where the data are not.
"""

from __future__ import annotations

import numpy as np

from simulators.gp import GaussianProcess

RING_KEYS = ("recent_x", "recent_y")
WINDOW = 20  # observations scored: a whole campaign of the training horizon
LENGTHSCALE_STEPS = 4  # training length-scales tried, geometric between the prior's bounds
SIGNAL_SCALES = (0.5, 1.0, 2.0)  # relative to the window's own outcome spread
NOISE_SCALES = (0.01, 0.1)


def empty_ring(action_dim: int, window: int = WINDOW) -> dict[str, np.ndarray]:
    # Raw outcomes in float64, as in ``agents.outcome_scale``: the score is unit-free only
    # if an offset far from zero does not round the outcomes' variation away.
    ring = (np.zeros((window, action_dim), np.float32), np.zeros((window,), np.float64))
    return dict(zip(RING_KEYS, ring, strict=True))


def remember(belief: dict, t: int, x: np.ndarray, y: float) -> dict[str, np.ndarray]:
    """The ring with observation ``t`` (0-based) in slot ``t % window``; the GP evidence is
    invariant to the order of its points, so the ring is never rotated."""
    recent_x, recent_y = (np.array(belief[k]) for k in RING_KEYS)
    recent_x[t % len(recent_y)], recent_y[t % len(recent_y)] = x, y
    return dict(zip(RING_KEYS, (recent_x, recent_y), strict=True))


def surprise(x: np.ndarray, y: np.ndarray, lengthscales: np.ndarray) -> np.ndarray:
    """Negative log marginal likelihood per observation of ``y`` [..., n] at ``x`` [..., n, A]
    (batched over leading axes), maximised over the grid of scales."""
    n = y.shape[-1]
    spread = y.std(axis=-1, keepdims=True) + 1e-6
    y = (y - y.mean(axis=-1, keepdims=True)) / spread
    grid = np.array(np.meshgrid(lengthscales, SIGNAL_SCALES, NOISE_SCALES)).reshape(3, -1).T
    length, signal, noise = (grid[:, i, None, None] for i in range(3))
    sq = ((x[..., :, None, :] - x[..., None, :, :]) ** 2).sum(-1)[..., None, :, :]
    cov = signal**2 * np.exp(-0.5 * sq / length**2) + (noise**2 + 1e-6) * np.eye(n)
    chol = np.linalg.cholesky(cov)  # [..., grid, n, n]
    rhs = np.broadcast_to(y[..., None, :, None], (*chol.shape[:-1], 1))
    white = np.linalg.solve(chol, rhs)[..., 0]
    log_det = np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(-1)
    evidence = -0.5 * (white**2).sum(-1) - log_det - 0.5 * n * np.log(2 * np.pi)
    return -evidence.max(axis=-1) / n


def training_lengthscales(family) -> list[float]:
    """The length-scales tried: geometric over the range of the family's ``gp`` groups, or
    the ``gp`` simulator's default range for a family without one (other priors, e.g.
    ``fourier``, are scored against the same smoothness)."""
    bounds = [g.env.lengthscales for g in family.groups if g.prior == "gp"]
    bounds = bounds or [GaussianProcess.lengthscales]
    low, high = min(b[0] for b in bounds), max(b[1] for b in bounds)
    return np.geomspace(low, high, LENGTHSCALE_STEPS).round(5).tolist()


def surprise_per_step(
    actions: np.ndarray, outcomes: np.ndarray, lengthscales: list[float], window: int = WINDOW
) -> np.ndarray:
    """``surprise`` [B, T] of campaigns (``actions`` [B, T, A], ``outcomes`` [B, T]) at every
    step t = 1..T, over their last ``window`` observations."""
    scales, steps = np.asarray(lengthscales), range(1, outcomes.shape[1] + 1)
    windows = [slice(max(0, t - window), t) for t in steps]
    return np.stack([surprise(actions[:, w], outcomes[:, w], scales) for w in windows], axis=1)


def statistics(
    actions: np.ndarray, outcomes: np.ndarray, lengthscales: list[float], window: int = WINDOW
) -> dict:
    """The calibration: per step, the mean and std of ``surprise_per_step`` over in-prior
    campaigns."""
    values = surprise_per_step(actions, outcomes, lengthscales, window)
    return {
        "score": "gp-evidence",
        "window": window,
        "lengthscales": list(lengthscales),
        "mean": values.mean(axis=0).round(5).tolist(),
        "std": np.maximum(values.std(axis=0), 1e-3).round(5).tolist(),
    }


def _standardised(calibration: dict, value: np.ndarray, t: np.ndarray) -> np.ndarray:
    """0 before two observations: one has no spread."""
    step = np.minimum(t, len(calibration["mean"])) - 1
    z = (value - np.asarray(calibration["mean"])[step]) / np.asarray(calibration["std"])[step]
    return np.where(t < 2, 0.0, z)


def trace_scores(calibration: dict, actions: np.ndarray, outcomes: np.ndarray) -> np.ndarray:
    """The score [B, T] a belief would report after each step of these campaigns."""
    value = surprise_per_step(actions, outcomes, calibration["lengthscales"], calibration["window"])
    return _standardised(calibration, value, np.arange(1, outcomes.shape[1] + 1))


def score(calibration: dict, belief: dict) -> float:
    """The standardised surprise of the belief's ring."""
    t = int(belief["t"])
    if t < 2:
        return 0.0
    seen = min(t, calibration["window"])
    x, y = np.asarray(belief["recent_x"])[:seen], np.asarray(belief["recent_y"])[:seen]
    value = surprise(x, y, np.asarray(calibration["lengthscales"]))
    return float(_standardised(calibration, value, np.asarray(t)))
