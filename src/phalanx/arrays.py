"""Device arrays of host values (numbers, lists, NumPy arrays), made without compiling.

``jnp.asarray(x, dtype)``, ``jnp.full`` and ``jax.random.PRNGKey`` run a small XLA
computation, compiled the first time for each shape and dtype: building one scenario
paid 10-80 ms for each, 0.15 s in all, before its run even started compiling. A
conversion in NumPy and a ``device_put`` compile nothing.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def const(x, dtype=None) -> jax.Array:
    """``jnp.asarray(x, dtype)`` for a host value, without a compilation (traced values
    are passed to ``jnp.asarray``)."""
    if isinstance(x, jax.core.Tracer):
        return jnp.asarray(x, dtype)
    a = np.asarray(x, dtype=None if dtype is None else np.dtype(dtype))
    if not jax.config.jax_enable_x64 and a.dtype.itemsize == 8 and a.dtype.kind in "fiuc":
        return jnp.asarray(x, dtype)  # JAX narrows 64-bit values: let it (and warn) as usual
    return jax.device_put(a)


def full(shape, value, dtype) -> jax.Array:
    """``jnp.full(shape, value, dtype)`` without a compilation."""
    return const(np.full(shape, value, dtype=np.dtype(dtype)))


def prng_key(seed: int) -> jax.Array:
    """The PRNG key of a seed 0 <= seed < 2**64, made without a compilation (83 ms the
    first time).

    With JAX's default generator (threefry2x32) the key is the seed's two 32-bit halves,
    high then low: ``jax.random.PRNGKey(seed)`` for every seed that JAX takes (below 2**63
    with 64-bit integers, below 2**31 without), and the same rule above, where
    ``PRNGKey`` overflows; so a seed gives one key with or without 64-bit integers. Other
    generators get ``jax.random.PRNGKey`` of the seed's low 31 bits folded with the rest.
    Raises ValueError for a seed outside 0 ... 2**64 - 1.
    """
    seed = int(seed)
    if not 0 <= seed < 2**64:
        raise ValueError(f"seed = {seed}: use a whole number from 0 to 2**64 - 1")
    if jax.config.jax_default_prng_impl != "threefry2x32":
        if seed < 2**31:
            return jax.random.PRNGKey(seed)
        return jax.random.fold_in(jax.random.PRNGKey(seed & 0x7FFFFFFF), seed >> 31)
    return jax.device_put(np.array([seed >> 32, seed & 0xFFFFFFFF], np.uint32))
