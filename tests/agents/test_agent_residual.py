"""The residual GP that conditions a decoder's predictive on the observations remembered."""

import jax
import jax.numpy as jnp
import numpy as np

from agents.belief import residual
from agents.networks.heads import Gaussian


def decoder(action):
    """A smooth stand-in for a learned decoder: wrong in its mean, unsure by 0.5."""
    return Gaussian(jnp.sum(action) * 0.5, jnp.log(0.5))


def truth(x):
    return np.sin(9.0 * x[..., 0]) + x[..., 1]


def test_it_interpolates_what_was_measured_and_keeps_the_decoder_elsewhere():
    rng = np.random.default_rng(0)
    x = np.zeros((8, 3), np.float32)
    x[:6, :2] = rng.uniform(size=(6, 2))
    mask = (np.arange(8) < 6).astype(np.float32)
    y = np.where(mask > 0, truth(x), 0.0).astype(np.float32)
    fit = residual.fit(decoder, jnp.asarray(x), jnp.asarray(y), jnp.asarray(mask))

    def predictive(action):
        return residual.corrected(fit, decoder(action), action)

    at_data = jax.vmap(predictive)(jnp.asarray(x[:6]))
    np.testing.assert_allclose(at_data.mean, y[:6], atol=0.02)
    assert np.all(np.exp(at_data.log_std) < 0.05)
    # Far from every observation the decoder's mean comes back, and its std scaled by the
    # fitted amplitudes (averaged by the length-scales' weights): the residuals were larger
    # than the decoder's 0.5 said.
    far = jnp.array([5.0, 5.0, 0.0])
    np.testing.assert_allclose(predictive(far).mean, decoder(far).mean, atol=1e-4)
    amplitude = float(jnp.exp(fit.log_weight) @ jnp.exp(fit.log_amplitude))
    assert amplitude > 1.5
    np.testing.assert_allclose(
        predictive(far).log_std, decoder(far).log_std + 0.5 * np.log(amplitude), atol=1e-4
    )


def test_residuals_smaller_than_the_decoder_says_shrink_its_std():
    x = jnp.asarray(np.random.default_rng(1).uniform(size=(8, 2)), jnp.float32)
    y = jax.vmap(decoder)(x).mean + 0.05 * jnp.sin(7.0 * x[:, 0])
    fit = residual.fit(decoder, x, y, jnp.ones(8))
    # (0 + PRIOR_COUNT) / (8 + PRIOR_COUNT) is the floor with residuals of zero.
    assert float(jnp.exp(fit.log_weight) @ jnp.exp(fit.log_amplitude)) < 0.3


def test_the_length_scales_share_the_fit_by_their_evidence():
    x = jnp.linspace(0.0, 1.0, 8)[:, None]
    weights = {}
    for name, wave in (("slow", 1.0), ("fast", 12.0)):
        y = jax.vmap(decoder)(x).mean + 0.5 * jnp.sin(wave * x[:, 0])
        weights[name] = np.exp(residual.fit(decoder, x, y, jnp.ones(8)).log_weight)
        np.testing.assert_allclose(weights[name].sum(), 1.0, rtol=1e-5)
    # The slow wave is explained by the longest length-scale; eight points of the fast one
    # leave the two shortest open, and the predictive averages over both.
    scales = np.asarray(residual.LENGTHSCALES)
    assert scales[np.argmax(weights["slow"])] == max(scales)
    assert np.all(np.sort(weights["fast"])[-2:] > 0.3)
    assert weights["fast"] @ scales < 0.2


def test_with_nothing_remembered_the_predictive_is_the_decoders():
    x = jnp.zeros((4, 2))
    fit = residual.fit(decoder, x, jnp.zeros(4), jnp.zeros(4))
    action = jnp.array([0.3, 0.7])
    out = residual.corrected(fit, decoder(action), action)
    np.testing.assert_allclose(out.mean, decoder(action).mean, atol=1e-6)
    np.testing.assert_allclose(out.log_std, decoder(action).log_std, atol=1e-6)


def test_a_mixture_keeps_the_mean_and_adds_the_disagreement_to_the_variance():
    pair = Gaussian(jnp.array([0.0, 2.0]), jnp.log(jnp.array([1.0, 0.5])))
    mixed = residual.mixture(pair)
    np.testing.assert_allclose(mixed.mean, 1.0, atol=1e-6)
    # Mean variance (1 + 0.25) / 2 plus the spread of the means, 1.
    np.testing.assert_allclose(np.exp(2 * mixed.log_std), 0.625 + 1.0, rtol=1e-5)
    same = residual.mixture(Gaussian(jnp.array([0.3, 0.3]), jnp.log(jnp.array([0.2, 0.2]))))
    np.testing.assert_allclose(same.mean, 0.3, atol=1e-6)
    np.testing.assert_allclose(same.log_std, np.log(0.2), atol=1e-5)
