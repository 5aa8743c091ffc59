"""The asynchronous lab: out-of-order delivery, failures, noise, determinism."""

import jax
import numpy as np

from simulators.fourier import Fourier
from simulators.lab import Lab, sample_run

PRIOR = Fourier(dims=2)


def run_all(lab, points, now=0.0):
    for i, x in enumerate(points):
        lab.submit(f"e{i}", x, now)
    return lab.poll(float("inf"))


def test_results_come_back_in_completion_order_not_submission_order():
    lab = Lab(PRIOR, jax.random.key(0), failure_rate=0.0)
    points = np.random.default_rng(0).uniform(size=(30, 2))
    done_at = [lab.submit(f"e{i}", x, now=float(i) * 0.1) for i, x in enumerate(points)]
    assert lab.pending == 30
    early = lab.poll(now=float(np.median(done_at)))
    assert 0 < len(early) < 30 and lab.pending == 30 - len(early)
    late = lab.poll(now=float("inf"))
    order = [int(eid[1:]) for eid, _ in early + late]
    assert sorted(order) == list(range(30)) and order != list(range(30))
    assert order == list(np.argsort(done_at, kind="stable")) and lab.pending == 0
    assert lab.poll(now=float("inf")) == []


def test_noise_free_results_are_the_task_values():
    lab = Lab(PRIOR, jax.random.key(1), failure_rate=0.0, noise=0.0)
    points = np.random.default_rng(1).uniform(size=(5, 2)).astype(np.float32)
    results = dict(run_all(lab, points))
    for i, x in enumerate(points):
        assert abs(results[f"e{i}"] - float(PRIOR.value(lab.task, x))) < 1e-6
    x_star, y_star = lab.optimum()
    assert x_star.shape == (2,) and y_star >= max(results.values())


def test_failure_fraction_and_noise_level():
    lab = Lab(PRIOR, jax.random.key(2), failure_rate=0.3, noise=0.1)
    x = np.full(2, 0.4, np.float32)
    results = [y for _, y in run_all(lab, [x] * 2000)]
    failed = sum(y is None for y in results) / 2000
    assert abs(failed - 0.3) < 4 * np.sqrt(0.3 * 0.7 / 2000)
    residual = np.array([y for y in results if y is not None]) - float(PRIOR.value(lab.task, x))
    assert abs(residual.std() - 0.1) < 0.01 and abs(residual.mean()) < 0.01


def test_same_key_same_results_other_key_other_results():
    points = np.random.default_rng(3).uniform(size=(20, 2))
    first = run_all(Lab(PRIOR, jax.random.key(3), noise=0.05), points)
    again = run_all(Lab(PRIOR, jax.random.key(3), noise=0.05), points)
    other = run_all(Lab(PRIOR, jax.random.key(4), noise=0.05), points)
    assert first == again and first != other


def test_sample_run_is_pure_and_vmaps():
    runs = jax.jit(jax.vmap(lambda k: sample_run(k, 1.0, 0.25, 0.0, 3.0)))(
        jax.random.split(jax.random.key(5), 20_000)
    )
    assert (runs.duration > 0).all() and abs(float(runs.duration.mean()) - 3.0) < 0.1
    assert abs(float(runs.failed.mean()) - 0.25) < 0.015
    np.testing.assert_allclose(runs.outcome, 1.0)
