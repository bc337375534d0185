"""External disturbances d_i of (22) and robot failures.

Disturbances act in input space, ``M z'' + g = u + d`` (22): ``d = (d_F, d_tau)``
per robot [N, N m], the sum of a constant, a sinusoid and white Gaussian noise
held over each step. A failed robot is held where it is with zero velocity from
its failure time on (Example III: robot 3 from t = 0).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array


class Disturbance(NamedTuple):
    """d_i(t) = constant + amplitude sin(2 pi frequency t + phase) + std * xi.

    constant, amplitude, phase, std: (N, 2) [N, N m; rad for phase];
    frequency: (N, 2) [Hz]. xi is standard normal, drawn each step.
    """

    constant: Array
    amplitude: Array
    frequency: Array
    phase: Array
    std: Array


def no_disturbance(n: int, dtype=jnp.float64) -> Disturbance:
    z = jnp.zeros((n, 2), dtype)
    return Disturbance(z, z, z, z, z)


def disturbance_at(d: Disturbance, t: Array, key: Array) -> Array:
    """The disturbance (N, 2) at time t [s] (random part drawn with key)."""
    periodic = d.amplitude * jnp.sin(2.0 * jnp.pi * d.frequency * t + d.phase)
    xi = jax.random.normal(key, d.std.shape, d.std.dtype)
    return d.constant + periodic + d.std * xi


class Failures(NamedTuple):
    """fail_time: (N,) time [s] from which each robot is held stationary (inf: never)."""

    fail_time: Array


def no_failures(n: int, dtype=jnp.float64) -> Failures:
    return Failures(fail_time=jnp.full((n,), jnp.inf, dtype))


def failed_mask(f: Failures, t: Array) -> Array:
    """(N,) True for robots failed at time t."""
    return t >= f.fail_time
