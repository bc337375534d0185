"""What each robot measures, and measurement noise at a given SNR.

A robot measures its look-ahead point ``z`` (2,), its velocity ``z'`` (2,) and
its heading ``theta``; forward speed and turn rate follow from (18). The
formation gradient is computed from the measured positions and velocities of
the others. Nothing here reveals mass or inertia.

Noise (Example III): white Gaussian noise is added to every measured channel
group with variance ``P / 10^(SNR/10)``, where ``P`` is the mean square of that
group's true signal at that instant (over robots and coordinates): the convention of
MATLAB's ``awgn(x, snr, 'measured')`` applied to each measured vector. The groups are
all positions z (N, 2), all velocities z' (N, 2), and all headings, measured as unit
vectors (cos theta, sin theta) (N, 2): a heading's power then does not depend on where
the angle is counted from (P = 1/2 per component), and the measured heading is the angle
of the noisy unit vector (at 20 dB its error has a standard deviation of about 0.07 rad).
A fresh draw is made at every measurement (each step of the ``continuous`` loop, each
control period of the ``sampled`` loop).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from phalanx.arrays import const
from phalanx.model.lookahead import lookahead_point, lookahead_velocity


class Measurement(NamedTuple):
    """What the swarm measures at one instant.

    z: (N, 2) look-ahead point positions [m].
    zdot: (N, 2) look-ahead point velocities [m/s].
    theta: (N,) headings [rad].
    v: (N,) forward speeds [m/s], from (18).
    omega: (N,) turn rates [rad/s], from (18).
    """

    z: Array
    zdot: Array
    theta: Array
    v: Array
    omega: Array


class Sensing(NamedTuple):
    """Measurement noise. noise_scale = 10^(-SNR/20) (0: noise free); shape ()."""

    noise_scale: Array


def sensing_from_snr(snr_db: float | None, dtype=jnp.float64) -> Sensing:
    """Sensing with the given SNR in dB (None or inf: no noise)."""
    scale = 0.0 if snr_db is None or snr_db == float("inf") else 10.0 ** (-snr_db / 20.0)
    return Sensing(noise_scale=const(scale, dtype))


def true_measurement(plant: Array, L: Array) -> Measurement:
    """Noise-free measurement of plant states (N, 5) with look-ahead distances L (N,)."""
    z = jax.vmap(lookahead_point)(plant, L)
    zd = jax.vmap(lookahead_velocity)(plant, L)
    return Measurement(z=z, zdot=zd, theta=plant[:, 2], v=plant[:, 3], omega=plant[:, 4])


class NoiseDraws(NamedTuple):
    """Standard normal draws of one measurement: z (N, 2), zdot (N, 2), heading (N, 2)."""

    z: Array
    zdot: Array
    heading: Array


def draw_noise(key: Array, n: int, dtype=jnp.float64) -> NoiseDraws:
    """The standard normal draws one noisy measurement of n robots uses."""
    kz, kv, kt = jax.random.split(key, 3)
    return NoiseDraws(*(jax.random.normal(k, (n, 2), dtype) for k in (kz, kv, kt)))


def _rms(x: Array) -> Array:
    """sqrt(mean(x^2)); 0 for an all-zero x, with a finite derivative there (robots at rest
    at t = 0 have zero velocities: the plain sqrt's derivative would be inf, and 0 * inf a
    NaN in the gradient of a run even without noise)."""
    ms = jnp.mean(x**2)
    positive = ms > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, ms, 1.0)), 0.0)


def measure_with_draws(plant: Array, L: Array, scale: Array, xi: NoiseDraws) -> Measurement:
    """Noisy measurement of plant states (N, 5) with given draws and noise_scale = 10^(-SNR/20).

    Each group gets noise of standard deviation ``scale * rms(true group)``; the heading is
    the angle of its noisy unit vector; v and omega follow from (18).
    """
    m = true_measurement(plant, L)
    z = m.z + scale * _rms(m.z) * xi.z
    zd = m.zdot + scale * _rms(m.zdot) * xi.zdot
    heading = jnp.stack([jnp.cos(m.theta), jnp.sin(m.theta)], axis=1)
    heading = heading + scale * _rms(heading) * xi.heading
    th = jnp.arctan2(heading[:, 1], heading[:, 0])
    c, s = jnp.cos(th), jnp.sin(th)
    v = zd[:, 0] * c + zd[:, 1] * s
    omega = (-zd[:, 0] * s + zd[:, 1] * c) / L
    return Measurement(z=z, zdot=zd, theta=th, v=v, omega=omega)


def measure(plant: Array, L: Array, sensing: Sensing, key: Array) -> Measurement:
    """Noisy measurement of plant states (N, 5), drawing the noise with key."""
    xi = draw_noise(key, plant.shape[0], plant.dtype)
    return measure_with_draws(plant, L, sensing.noise_scale, xi)
