"""Host values to device arrays without compiling: the same arrays and keys as JAX's own."""

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phalanx.arrays import const, full, prng_key
from phalanx.config.scenario import build, load_scenario


@contextlib.contextmanager
def compilations():
    """Collects the names of XLA compilations made inside the block."""
    seen = []

    def listener(event, duration, **kw):
        if "backend_compile" in event:
            seen.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield seen
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


SEEDS = [0, 1, 7, 12345, 2**31 - 1, 2**31, 2**32 - 1, 2**32, 2**32 + 5, 2**40 + 12345, 2**63 - 1]


def test_prng_key_is_jax_key_with_64_bit_integers():
    assert jax.config.jax_enable_x64
    for s in SEEDS:
        a, b = prng_key(s), jax.random.PRNGKey(s)
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), s
    # the same random numbers follow from it
    np.testing.assert_array_equal(jax.random.normal(prng_key(99), (4,)),
                                  jax.random.normal(jax.random.PRNGKey(99), (4,)))


def test_prng_key_is_jax_key_with_32_bit_integers():
    jax.config.update("jax_enable_x64", False)
    try:
        for s in [x for x in SEEDS if x < 2**31]:
            a, b = prng_key(s), jax.random.PRNGKey(s)
            assert a.dtype == b.dtype and np.array_equal(a, b), s
    finally:
        jax.config.update("jax_enable_x64", True)


def test_the_listener_sees_compilations():
    with compilations() as seen:
        jnp.full((13, 3), 2.0, jnp.float32).block_until_ready()  # a shape nothing else uses
    assert seen


def test_const_and_full_match_jnp_and_compile_nothing():
    cases = [(0.37, jnp.float64), ([1.0, 2.5], jnp.float32),
             (np.arange(6.0).reshape(2, 3), jnp.float64), (3, jnp.int32), (np.inf, jnp.float64)]
    with compilations() as seen:
        got = [const(x, d) for x, d in cases] + [full((7,), -1.25, jnp.float32)]
    assert seen == []
    want = [jnp.asarray(x, d) for x, d in cases] + [jnp.full((7,), -1.25, jnp.float32)]
    for g, w in zip(got, want, strict=True):
        assert g.dtype == w.dtype and g.shape == w.shape and g.weak_type == w.weak_type
        np.testing.assert_array_equal(g, w)


def test_const_passes_traced_values_to_jnp():
    f = jax.jit(lambda x: const(x, jnp.float32) * 2)
    assert f(jnp.float64(1.5)).dtype == jnp.float32


def test_building_example1_compiles_nothing():
    """Building a scenario is host work; XLA compiles the run, not its inputs."""
    s = load_scenario("examples/paper/example1.toml").model_copy(deep=True)
    s.simulation.seed = 918273  # a seed no other test used
    with compilations() as seen:
        built = build(s)
    assert seen == [], seen
    np.testing.assert_array_equal(built.key, jax.random.PRNGKey(918273))


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_built_arrays_keep_their_dtype(dtype):
    s = load_scenario("examples/paper/example1.toml").model_copy(deep=True)
    s.simulation.dtype = dtype
    built = build(s)
    want = np.dtype(dtype)
    for leaf in jax.tree.leaves((built.system, built.plant0)):
        if np.asarray(leaf).dtype.kind == "f":
            assert np.asarray(leaf).dtype == want
