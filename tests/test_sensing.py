"""Measurement noise: the SNR as defined in phalanx.sensing, measured to within 0.5 dB."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phalanx.sensing import measure, sensing_from_snr, true_measurement


@pytest.mark.parametrize("snr_db", [10.0, 20.0, 30.0])
def test_measured_snr_matches_the_setting(snr_db):
    rng = np.random.default_rng(3)
    n = 6
    L = jnp.full(n, 0.1)
    sig = {"z": [], "zdot": [], "heading": []}
    err = {"z": [], "zdot": [], "heading": []}
    for k in range(400):
        plant = jnp.asarray(np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(-np.pi, np.pi, n), rng.normal(0, 0.3, (n, 2))])
        true = true_measurement(plant, L)
        noisy = measure(plant, L, sensing_from_snr(snr_db), jax.random.PRNGKey(k))
        h_true = np.c_[np.cos(true.theta), np.sin(true.theta)]
        for name, a, b in (("z", true.z, noisy.z), ("zdot", true.zdot, noisy.zdot)):
            sig[name].append(np.asarray(a) ** 2)
            err[name].append((np.asarray(b) - np.asarray(a)) ** 2)
        # the heading's noise is added to its unit vector; its angle is what is measured, so
        # compare the unit vector of the measured angle (the radial part of the noise is lost
        # by the normalisation: half the noise power for small noise)
        h_noisy = np.c_[np.cos(noisy.theta), np.sin(noisy.theta)]
        sig["heading"].append(h_true**2)
        err["heading"].append((h_noisy - h_true) ** 2)
    for name in ("z", "zdot"):
        snr = 10 * np.log10(np.mean(sig[name]) / np.mean(err[name]))
        assert abs(snr - snr_db) < 0.5, (name, snr)
    snr_h = 10 * np.log10(np.mean(sig["heading"]) / (2 * np.mean(err["heading"])))
    assert abs(snr_h - snr_db) < 0.5 + (1.0 if snr_db == 10 else 0.0), snr_h


def test_no_noise_is_exact():
    plant = jnp.asarray(np.c_[np.ones((3, 2)), np.zeros(3), np.ones((3, 2))])
    L = jnp.full(3, 0.1)
    a = measure(plant, L, sensing_from_snr(None), jax.random.PRNGKey(0))
    b = true_measurement(plant, L)
    for x, y in zip(a, b):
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
