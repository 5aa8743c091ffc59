"""Candidate pools (sampled from a prior, or read from a CSV) and the prior registry."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import simulators
from simulators.fourier import Fourier, value
from simulators.pool import Pool, optimum

KEY = jax.random.key(0)


def test_sampled_pool_holds_the_base_task_values_and_its_best_member():
    pool = Pool(base=Fourier(dims=3), size=50, horizon=5)
    task = jax.jit(pool.sample_task)(KEY)
    assert task.candidates.shape == (50, 3) and task.values.dtype == jnp.float32
    assert ((task.candidates >= 0) & (task.candidates <= 1)).all()
    base_task = Fourier(dims=3).sample_task(jax.random.split(KEY)[0])
    expected = jax.vmap(value, (None, 0))(base_task, task.candidates)
    np.testing.assert_allclose(task.values, expected, atol=1e-6)  # jit vs eager rounding
    best, best_value = optimum(task)
    assert int(best) == int(np.argmax(task.values)) and float(best_value) == task.values.max()
    state, _ = pool.reset(KEY, task)
    _, ts = jax.lax.scan(
        lambda s, a: pool.step(KEY, s, a, task), state, jnp.arange(6, dtype=jnp.int32)
    )
    np.testing.assert_array_equal(ts.reward, task.values[:6])
    assert ts.task_end.tolist() == [False] * 4 + [True] * 2


def test_sampled_pools_vmap_and_depend_only_on_the_key():
    pool = simulators.make("pool", base="gp", size=32, dims=2, features=32)
    tasks = jax.jit(jax.vmap(pool.sample_task))(jax.random.split(KEY, 4))
    assert tasks.candidates.shape == (4, 32, 2)
    sample = jax.jit(pool.sample_task)
    np.testing.assert_array_equal(sample(KEY).values, sample(KEY).values)


def test_csv_pool_scales_parameters_and_reads_the_outcome(tmp_path):
    path = tmp_path / "pool.csv"
    path.write_text("temp,ratio,yield\n20,0.5,1.5\n40,0.5,2.5\n30,0.5,0.5\n")
    pool = simulators.make("pool", csv=path, horizon=3)
    task = pool.sample_task(KEY)
    assert pool.names == ("temp", "ratio") and pool.dims == 2 and pool.num_actions == 3
    np.testing.assert_allclose(task.candidates, [[0, 0], [1, 0], [0.5, 0]])
    np.testing.assert_allclose(task.values, [1.5, 2.5, 0.5])
    assert int(optimum(task)[0]) == 1
    by_name = Pool.from_csv(path, outcome="temp")
    assert by_name.names == ("ratio", "yield") and float(by_name.table.values.max()) == 40


def test_csv_pool_rejects_a_missing_outcome_and_empty_cells(tmp_path):
    path = tmp_path / "pool.csv"
    path.write_text("a,b\n1,2\n3,\n")
    with pytest.raises(ValueError, match="finite"):
        Pool.from_csv(path)
    with pytest.raises(ValueError, match="no outcome column"):
        Pool.from_csv(path, outcome="c")


@pytest.mark.parametrize("name", ["fourier", "gp", "bandit", "gridworld"])
def test_registry_makes_every_prior(name):
    prior = simulators.make(name)
    task = prior.sample_task(KEY)
    state, first = prior.reset(KEY, task)
    assert first.reward.dtype == jnp.float32 and prior.horizon > 0
    assert name in simulators.names() and "pool" in simulators.names()


def test_registry_rejects_unknown_priors_and_discrete_pool_bases():
    with pytest.raises(KeyError, match="unknown prior"):
        simulators.make("maze")
    with pytest.raises(ValueError, match="continuous prior"):
        simulators.make("pool", base="bandit")
