"""What each robot measures, and measurement noise at a given SNR.

A robot measures its look-ahead point ``z`` (2,), its velocity ``z'`` (2,) and
its heading ``theta``; forward speed and turn rate follow from (18). The
formation gradient is computed from the measured positions and velocities of
the others. Nothing here reveals mass or inertia.

Noise (Example III): white Gaussian noise is added to every measured channel
group (all positions, all velocities, all headings of the swarm) with variance
``P / 10^(SNR/10)``, where ``P`` is the mean square of that group at that
instant (over robots and coordinates): the convention of MATLAB's
``awgn(x, snr, 'measured')`` applied to each measured vector. A fresh draw is
made at every measurement (each step of the ``continuous`` loop, each control
period of the ``sampled`` loop).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from .lookahead import lookahead_point, lookahead_velocity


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
    return Sensing(noise_scale=jnp.asarray(scale, dtype))


def true_measurement(plant: Array, L: Array) -> Measurement:
    """Noise-free measurement of plant states (N, 5) with look-ahead distances L (N,)."""
    z = jax.vmap(lookahead_point)(plant, L)
    zd = jax.vmap(lookahead_velocity)(plant, L)
    return Measurement(z=z, zdot=zd, theta=plant[:, 2], v=plant[:, 3], omega=plant[:, 4])


def channel_noise(signal: Array, scale: Array, key: Array) -> Array:
    """White Gaussian noise for one channel group at SNR 20 log10(1/scale) dB ('measured' power)."""
    power = jnp.mean(signal**2)
    return scale * jnp.sqrt(power) * jax.random.normal(key, signal.shape, signal.dtype)


def measure(plant: Array, L: Array, sensing: Sensing, key: Array) -> Measurement:
    """Noisy measurement of plant states (N, 5); v and omega recomputed from (18)."""
    m = true_measurement(plant, L)
    kz, kv, kt = jax.random.split(key, 3)
    z = m.z + channel_noise(m.z, sensing.noise_scale, kz)
    zd = m.zdot + channel_noise(m.zdot, sensing.noise_scale, kv)
    th = m.theta + channel_noise(m.theta, sensing.noise_scale, kt)
    c, s = jnp.cos(th), jnp.sin(th)
    v = zd[:, 0] * c + zd[:, 1] * s
    omega = (-zd[:, 0] * s + zd[:, 1] * c) / L
    return Measurement(z=z, zdot=zd, theta=th, v=v, omega=omega)
