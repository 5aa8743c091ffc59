"""``agents.cpu_linalg``: batched Cholesky factors and triangular solves run as XLA's own
algorithms on CPU (jaxlib's LAPACK kernels can deadlock the intra-op pool), unbatched ones
stay on LAPACK, and both give the same numbers and gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import agents  # noqa: F401  installs the lowerings

BATCHED_SOLVE = jax.vmap(lambda a, b: jax.scipy.linalg.solve_triangular(a, b, lower=True))


def _spd(count: int, size: int, seed: int = 0) -> np.ndarray:
    a = np.random.default_rng(seed).normal(size=(count, size, size))
    return a @ a.transpose(0, 2, 1) + size * np.eye(size)


def test_only_unbatched_factorisations_call_lapack():
    single = jax.jit(jnp.linalg.cholesky).lower(jnp.eye(4)).as_text()
    batched = jax.jit(jax.vmap(jnp.linalg.cholesky)).lower(jnp.ones((3, 4, 4))).as_text()
    solve = jax.jit(BATCHED_SOLVE).lower(jnp.ones((3, 4, 4)), jnp.ones((3, 4, 2))).as_text()
    assert "lapack" in single
    assert "lapack" not in batched and "lapack" not in solve


def test_batched_and_unbatched_agree_in_value_and_gradient():
    spd = jnp.asarray(_spd(5, 6), jnp.float32)
    rhs = jnp.asarray(np.random.default_rng(1).normal(size=(5, 6, 2)), jnp.float32)

    def loss(matrix, b):
        chol = jnp.linalg.cholesky(matrix)
        return jnp.sum(jax.scipy.linalg.solve_triangular(chol, b, lower=True) ** 2)

    batched = jax.vmap(jax.value_and_grad(loss))(spd, rhs)
    one_by_one = jax.lax.map(lambda args: jax.value_and_grad(loss)(*args), (spd, rhs))
    np.testing.assert_allclose(batched[0], one_by_one[0], rtol=1e-5)
    np.testing.assert_allclose(batched[1], one_by_one[1], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(
        jax.vmap(jnp.linalg.cholesky)(spd), np.linalg.cholesky(_spd(5, 6)), atol=1e-4
    )
