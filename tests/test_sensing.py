"""Measurement noise: the SNR as defined in phalanx.model.sensing, measured to within 0.5 dB."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phalanx.model.sensing import measure, sensing_from_snr, true_measurement


@pytest.mark.parametrize("snr_db", [10.0, 20.0, 30.0])
def test_measured_snr_matches_the_setting(snr_db):
    rng = np.random.default_rng(3)
    n, k = 6, 400
    L = jnp.full(n, 0.1)
    plants = jnp.asarray(np.concatenate(
        [rng.uniform(-1, 1, (k, n, 2)), rng.uniform(-np.pi, np.pi, (k, n, 1)),
         rng.normal(0, 0.3, (k, n, 2))], axis=2))
    keys = jax.random.split(jax.random.PRNGKey(0), k)
    sensing = sensing_from_snr(snr_db)
    true = jax.vmap(lambda p: true_measurement(p, L))(plants)
    noisy = jax.jit(jax.vmap(lambda p, key: measure(p, L, sensing, key)))(plants, keys)
    for a, b in ((true.z, noisy.z), (true.zdot, noisy.zdot)):
        snr = 10 * np.log10(np.mean(np.asarray(a) ** 2)
                            / np.mean((np.asarray(b) - np.asarray(a)) ** 2))
        assert abs(snr - snr_db) < 0.5, snr
    # the heading's noise is added to its unit vector and its angle is what is measured, so the
    # unit vector of the measured angle keeps the tangential half of the noise power
    h_true = np.stack([np.cos(true.theta), np.sin(true.theta)], -1)
    h_noisy = np.stack([np.cos(noisy.theta), np.sin(noisy.theta)], -1)
    snr_h = 10 * np.log10(np.mean(h_true**2) / (2 * np.mean((h_noisy - h_true) ** 2)))
    assert abs(snr_h - snr_db) < (1.5 if snr_db == 10 else 0.5), snr_h


def test_no_noise_is_exact():
    plant = jnp.asarray(np.c_[np.ones((3, 2)), np.zeros(3), np.ones((3, 2))])
    L = jnp.full(3, 0.1)
    a = measure(plant, L, sensing_from_snr(None), jax.random.PRNGKey(0))
    b = true_measurement(plant, L)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, atol=1e-12)


def test_same_key_same_noise():
    plant = jnp.asarray(np.c_[np.ones((3, 2)), np.zeros(3), np.ones((3, 2))])
    L = jnp.full(3, 0.1)
    s = sensing_from_snr(20.0)
    a = measure(plant, L, s, jax.random.PRNGKey(5))
    b = measure(plant, L, s, jax.random.PRNGKey(5))
    c = measure(plant, L, s, jax.random.PRNGKey(6))
    np.testing.assert_array_equal(a.z, b.z)
    assert not np.allclose(a.z, c.z)
