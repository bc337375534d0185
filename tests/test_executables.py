"""The executable store (phalanx.sim._fast.executables): a single run's compiled program
found on disk before tracing gives the run compiled the usual way, bit for bit; a key
changes with what changes the program; structures it cannot describe are not stored."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phalanx.config.scenario import build, load_scenario, scenario_from_dict
from phalanx.sim import simulate_jit
from phalanx.sim._fast import executables
from phalanx.sim._fast.executables import Store

EXAMPLE1 = "src/phalanx/paper_examples/example1.toml"


@pytest.fixture
def store(tmp_path):
    s = executables.configure_executable_store(tmp_path / "exe")
    yield s
    executables.configure_executable_store(None)


def _built(duration=2.0, **sim):
    s = load_scenario(EXAMPLE1)
    d = s.model_dump(mode="json", exclude_none=True)
    d["simulation"].update(duration=duration, **sim)
    return build(scenario_from_dict(d))


def test_a_stored_run_is_the_compiled_run(store, tmp_path):
    b = _built()
    plain = simulate_jit(b.system, b.plant0, b.key, b.cfg)  # before: the usual jit path
    first = simulate_jit(b.system, b.plant0, b.key, b.cfg)  # compiles and stores
    files = list((tmp_path / "exe").glob("*.exe"))
    assert len(files) == 1
    again = Store(tmp_path / "exe")  # a new process's store: loads the file
    executables._STORE = again
    loaded = simulate_jit(b.system, b.plant0, b.key, b.cfg)
    assert len(again._loaded) == 1
    for a, c, d in zip(jax.tree.leaves(plain), jax.tree.leaves(first), jax.tree.leaves(loaded),
                       strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(d))
    # a damaged file is compiled again and replaced, with the same result
    files[0].write_bytes(b"not an executable")
    executables._STORE = Store(tmp_path / "exe")
    redone = simulate_jit(b.system, b.plant0, b.key, b.cfg)
    np.testing.assert_array_equal(np.asarray(redone.plant), np.asarray(plain.plant))
    assert files[0].stat().st_size > 1000


def test_the_key_follows_what_changes_the_program(tmp_path):
    s = Store(tmp_path)
    b = _built()
    base = s.key("simulate", (b.system, b.plant0, b.key), {"cfg": b.cfg})
    assert base is not None
    assert base == s.key("simulate", (b.system, b.plant0, b.key), {"cfg": b.cfg})
    # other numbers of the same shapes: the same program
    moved = b.plant0 + 1.0
    assert s.key("simulate", (b.system, moved, b.key), {"cfg": b.cfg}) == base
    # another step count, dtype, robot count or program name: another key
    assert s.key("simulate", (b.system, b.plant0, b.key),
                 {"cfg": b.cfg._replace(n_records=b.cfg.n_records + 1)}) != base
    assert s.key("simulate", (b.system, b.plant0.astype(jnp.float32), b.key),
                 {"cfg": b.cfg}) != base
    assert s.key("simulate", (b.system, b.plant0[:5], b.key), {"cfg": b.cfg}) != base
    assert s.key("run", (b.system, b.plant0, b.key), {"cfg": b.cfg}) != base
    # static data compared by value: a NumPy array in a static argument by its bytes
    a = np.arange(3.0)
    k1 = s.key("f", (b.plant0,), {"table": a})
    assert k1 == s.key("f", (b.plant0,), {"table": a.copy()})
    assert k1 != s.key("f", (b.plant0,), {"table": a + 1e-12})


class Mine(NamedTuple):
    """A structure from outside phalanx: the key cannot see its code."""

    x: jax.Array


def test_foreign_structures_are_not_stored(tmp_path, store):
    assert Store(tmp_path).key("f", (Mine(jnp.ones(2)),), {}) is None
    assert Store(tmp_path).key("f", (jnp.ones(2),), {"law": lambda x: x}) is None
    # phalanx's own functions count by name only when the name fixes them: not a closure,
    # a nested function or a bound method (their captured values are not in the name)
    from phalanx.model.formations import regular_polygon
    from phalanx.sim import loop

    assert Store(tmp_path).key("f", (jnp.ones(2),), {"law": regular_polygon}) is not None
    assert Store(tmp_path).key("f", (jnp.ones(2),), {"law": loop.simulate}) is not None
    b = _built()
    assert Store(tmp_path).key("f", (jnp.ones(2),), {"law": b.system.formation.potential}) is None

    def scaled(k):
        def law(x):
            return k * x
        return law

    law = scaled(2.0)
    law.__module__ = "phalanx.model.formations"  # as if phalanx had made the closure
    assert Store(tmp_path).key("f", (jnp.ones(2),), {"law": law}) is None
    f = jax.jit(lambda m: m.x * 2)
    out = executables.call("f", f, (Mine(jnp.ones(2)),))
    np.testing.assert_array_equal(np.asarray(out), [2.0, 2.0])
    assert not list((tmp_path / "exe").glob("*.exe"))


_LOAD_IN_A_NEW_PROCESS = """
import sys
import jax
import numpy as np
from pathlib import Path
from phalanx.sim._fast.executables import Store
jax.config.update("jax_enable_x64", True)
folder = Path(sys.argv[1])
(file,) = folder.glob("*.exe")
exe = Store(folder)._load(file.stem)
assert exe is not None, "nothing loaded"
np.save(sys.argv[3], np.asarray(exe(jax.numpy.asarray(np.load(sys.argv[2])))))
"""


def test_a_stored_program_that_calls_lapack_runs_in_a_new_process(tmp_path):
    """A loaded program's LAPACK calls (an SVD here, as the adaptive controller's nominal
    fit makes inside the loop) need jaxlib's LAPACK set up, which only lowering did: a new
    process that loaded one died with SIGSEGV on its first call."""
    import subprocess
    import sys

    a = jnp.asarray(np.random.default_rng(0).normal(size=(9, 3)), jnp.float64)
    s = Store(tmp_path / "exe")
    f = jax.jit(lambda a: jnp.linalg.pinv(a) @ a)
    here = np.asarray(s.call("pinv", f, (a,), {}))
    np.testing.assert_allclose(here, np.eye(3), atol=1e-12)
    assert len(list((tmp_path / "exe").glob("*.exe"))) == 1
    np.save(tmp_path / "a.npy", np.asarray(a))
    r = subprocess.run([sys.executable, "-c", _LOAD_IN_A_NEW_PROCESS, str(tmp_path / "exe"),
                        str(tmp_path / "a.npy"), str(tmp_path / "out.npy")],
                       capture_output=True, text=True, check=False)
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])
    np.testing.assert_array_equal(np.load(tmp_path / "out.npy"), here)


_CACHED_PROGRAM = """
import pickle, sys
from pathlib import Path
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import serialize_executable
from phalanx.sim._fast.executables import Store
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
store = Store(Path(sys.argv[2]))
mode = sys.argv[3]
x = jnp.linspace(0.0, 1.0, 6)


def f(x):
    def body(c, _):
        return jnp.tanh(c) * 0.5 + jnp.sin(c) * x[0], None
    return jax.lax.scan(body, x * 2.0, None, length=50)[0]


jitted = jax.jit(f)
if mode == "bad":  # the program from JAX's cache, serialized again, under the store's key
    exe = jitted.lower(x).compile()
    key = store.key("f", (x,), {})
    store.path.mkdir(parents=True, exist_ok=True)
    (store.path / f"{key}.exe").write_bytes(pickle.dumps(serialize_executable.serialize(exe)))
else:
    np.save(sys.argv[4], np.asarray(store.call("f", jitted, (x,), {})))
"""


def test_programs_from_jaxs_cache_are_not_stored_and_a_stored_one_that_fails_is_replaced(
        tmp_path):
    """A program that JAX's persistent cache gave, serialized again, fails in the next process
    ("NOT_FOUND: Function ... not found"): the store keeps none, and a stored file whose
    program fails on its first call is recompiled (and the call answered) instead."""
    import subprocess
    import sys

    cache, exe = tmp_path / "jax", tmp_path / "exe"

    def run(mode, out="out.npy"):
        r = subprocess.run([sys.executable, "-c", _CACHED_PROGRAM, str(cache), str(exe), mode,
                            str(tmp_path / out)], capture_output=True, text=True, check=False)
        assert r.returncode == 0, r.stderr[-2000:]

    run("call", "first.npy")  # compiled: into JAX's cache and the store
    assert len(list(exe.glob("*.exe"))) == 1
    for f in exe.glob("*.exe"):
        f.unlink()
    run("call", "second.npy")  # from JAX's cache: not stored
    assert not list(exe.glob("*.exe"))
    run("bad")  # what the store once kept in that case
    (bad,) = exe.glob("*.exe")
    run("call", "third.npy")  # it fails on its first call: the call is answered all the same
    assert not bad.exists()
    first = np.load(tmp_path / "first.npy")
    np.testing.assert_array_equal(np.load(tmp_path / "second.npy"), first)
    np.testing.assert_array_equal(np.load(tmp_path / "third.npy"), first)
