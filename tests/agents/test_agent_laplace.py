"""Laplace VRNN belief: precision against finite differences, variants, divergences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.belief import laplace

STATE, INPUT, FEATURES = 6, 3, 4
update = jax.jit(laplace.update, static_argnums=(0, 4))  # (readout, variant) are static


def _readout(seed: int = 0, features: int = FEATURES):
    """A small tanh cell with a linear feature projection: z = W tanh(A phi + B x)."""
    ka, kb, kw = jax.random.split(jax.random.key(seed), 3)
    a = jax.random.normal(ka, (STATE, STATE)) / np.sqrt(STATE)
    b = jax.random.normal(kb, (STATE, INPUT))
    w = jax.random.normal(kw, (features, STATE)) / np.sqrt(STATE)
    return lambda phi, x: w @ jnp.tanh(a @ phi + b @ x)


def _finite_difference_jacobian(f, phi, x, eps=1e-3):
    columns = []
    for j in range(phi.shape[0]):
        step = np.zeros(phi.shape[0], np.float32)
        step[j] = eps
        columns.append((np.asarray(f(phi + step, x)) - np.asarray(f(phi - step, x))) / (2 * eps))
    return np.stack(columns, axis=-1)  # [m, n]


# Fewer features than state dimensions: reverse mode; more: forward mode.
@pytest.mark.parametrize(("seed", "features"), [(0, FEATURES), (1, FEATURES), (2, 2 * STATE)])
def test_precision_matches_finite_difference_jacobians(seed, features):
    readout = _readout(seed, features)
    key_phi, key_x = jax.random.split(jax.random.key(100 + seed))
    phi = jax.random.normal(key_phi, (STATE,))
    inputs = jax.random.normal(key_x, (5, INPUT))
    state = laplace.init(window=5, input_dim=INPUT, features=features, prior_precision=1.0)
    for x in inputs:
        state = update(readout, state, phi, x, "stationary", 0.0)
    expected = sum(
        j @ j.T for j in (_finite_difference_jacobian(readout, phi, x) for x in np.asarray(inputs))
    )
    np.testing.assert_allclose(state.precision, expected, rtol=2e-3, atol=2e-4)


def _run(variant, window, steps=12, seed=3):
    readout = _readout(seed)
    key_phi, key_x = jax.random.split(jax.random.key(seed))
    phis = jax.random.normal(key_phi, (steps, STATE))
    xs = jax.random.normal(key_x, (steps, INPUT))
    state = laplace.init(window, INPUT, FEATURES, prior_precision=1.0)
    states = []
    for phi, x in zip(phis, xs, strict=True):
        state = update(readout, state, phi, x, variant)
        states.append(state)
    return readout, phis, xs, states


@pytest.mark.parametrize(("variant", "window"), [("stationary", 4), ("markov", 1), ("markov", 3)])
def test_variants_are_symmetric_positive_definite(variant, window):
    _, _, _, states = _run(variant, window)
    for state in states:
        assert state.precision.shape == (FEATURES, FEATURES)
        assert state.inputs.shape == (window, INPUT)
        np.testing.assert_allclose(state.precision, state.precision.T, atol=1e-5)
        assert np.linalg.eigvalsh(np.asarray(state.precision)).min() > 0


def test_stationary_uses_only_the_window_at_the_current_state():
    readout, phis, xs, states = _run("stationary", window=4)
    t = len(states) - 1
    jac = laplace.jacobians(readout, phis[t], xs[t - 3 : t + 1])
    expected = 1e-3 * np.eye(FEATURES) + np.einsum("kmn,kpn->mp", jac, jac)
    np.testing.assert_allclose(states[t].precision, expected, rtol=1e-4, atol=1e-5)


def test_markov_accumulates_information_and_entropy_falls():
    readout, phis, xs, states = _run("markov", window=1)
    for prev, curr, phi, x in zip(states[:-1], states[1:], phis[1:], xs[1:], strict=True):
        jac = laplace.jacobians(readout, phi, x[None])[0]
        np.testing.assert_allclose(curr.precision - prev.precision, jac @ jac.T, atol=1e-4)
    entropies = [
        float(laplace.entropy(laplace.GaussianBelief(jnp.zeros(FEATURES), s.precision)))
        for s in states
    ]
    assert all(b < a for a, b in zip(entropies[:-1], entropies[1:], strict=True))


def test_entropy_kl_and_log_prob_match_closed_forms():
    rng = np.random.default_rng(0)
    root_p, root_q = rng.normal(size=(2, FEATURES, FEATURES))
    prec_p = root_p @ root_p.T + np.eye(FEATURES)
    prec_q = root_q @ root_q.T + np.eye(FEATURES)
    mean_p, mean_q, z = rng.normal(size=(3, FEATURES))
    p = laplace.GaussianBelief(jnp.asarray(mean_p), jnp.asarray(prec_p))
    q = laplace.GaussianBelief(jnp.asarray(mean_q), jnp.asarray(prec_q))

    from scipy import stats

    cov_p, cov_q = np.linalg.inv(prec_p), np.linalg.inv(prec_q)
    assert float(laplace.entropy(p)) == pytest.approx(
        stats.multivariate_normal(mean_p, cov_p).entropy(), rel=1e-4
    )
    assert float(laplace.log_prob(p, jnp.asarray(z))) == pytest.approx(
        stats.multivariate_normal(mean_p, cov_p).logpdf(z), rel=1e-4
    )
    delta = mean_q - mean_p
    kl = 0.5 * (
        np.trace(prec_q @ cov_p)
        + delta @ prec_q @ delta
        - FEATURES
        + np.linalg.slogdet(cov_q)[1]
        - np.linalg.slogdet(cov_p)[1]
    )
    assert float(laplace.kl_divergence(p, q)) == pytest.approx(kl, rel=1e-4)
    assert float(laplace.kl_divergence(p, p)) == pytest.approx(0.0, abs=1e-4)


def test_vrnn_elbo_uses_stopped_previous_beliefs_as_priors():
    from agents.belief import vrnn
    from agents.networks.heads import Gaussian, gaussian_kl

    rng = np.random.default_rng(1)
    beliefs = Gaussian(*(jnp.asarray(rng.normal(size=(5, 3)), jnp.float32) for _ in range(2)))
    priors = vrnn.consecutive_priors(beliefs)
    np.testing.assert_array_equal(priors.mean[0], 0.0)
    np.testing.assert_array_equal(priors.log_std[0], 0.0)
    np.testing.assert_array_equal(priors.mean[1:], beliefs.mean[:-1])
    log_lik = jnp.asarray(rng.normal(size=5), jnp.float32)
    loss, kl = vrnn.negative_elbo(log_lik, beliefs, kl_weight=0.5)
    expected_kl = np.asarray(gaussian_kl(beliefs, priors))
    assert float(kl) == pytest.approx(expected_kl.mean(), rel=1e-5)
    assert float(loss) == pytest.approx(np.mean(0.5 * expected_kl - np.asarray(log_lik)), rel=1e-5)

    def first_kl(means):
        return vrnn.negative_elbo(jnp.zeros(5), Gaussian(means, beliefs.log_std))[1]

    # The gradient of KL(q_t || sg[q_{t-1}]) reaches only q_t, never the prior q_{t-1}.
    gradient = jax.grad(first_kl)(beliefs.mean)
    by_hand = jax.grad(lambda m: jnp.mean(gaussian_kl(Gaussian(m, beliefs.log_std), priors)))(
        beliefs.mean
    )
    np.testing.assert_allclose(gradient, by_hand, rtol=1e-5, atol=1e-6)
