"""Compiled executables on disk, found before tracing.

JAX's persistent compilation cache is keyed by the lowered program, so a hit still traces
and lowers the loop first (most of a cached command's simulation time for the paper's
examples). This store keys a compiled program by what determines it before tracing, and
keeps the serialized executable (``jax.experimental.serialize_executable``):

- the program's name and its static arguments (a :class:`~phalanx.sim.types.SimConfig`,
  a step count);
- the arguments' pytree structure, every node's type and auxiliary data (compared by
  value: NumPy arrays by their bytes), and each leaf's shape, dtype and weak type;
- the bytes of every ``.py`` file of the installed phalanx, the JAX and jaxlib versions,
  ``XLA_FLAGS``, every JAX configuration value and the devices.

A structure with a node or auxiliary value from outside phalanx, NumPy, JAX and the
built-in types (a user's controller or formation class, whose code the key cannot see) is
never stored: such a call compiles as usual. A file that cannot be read or loaded, or whose
program fails on its first call, is recompiled and replaced. A program that JAX's persistent
compilation cache gave is not stored (serialized again, it no longer runs: :func:`_compile`).
Nothing here runs unless :func:`configure_executable_store` is called (the command line
does, with its compilation cache).
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import os
import pickle
import tempfile
import threading
from pathlib import Path

import numpy as np

_STORE: Store | None = None
_SOURCE_DIGEST: str | None = None
_OWN = ("phalanx", "builtins", "numpy", "jax", "jaxlib")


def configure_executable_store(path: str | os.PathLike | None) -> Store | None:
    """Keep executables under ``path`` (None: stop). Returns the store in use."""
    global _STORE
    _STORE = None if path is None else Store(Path(path))
    return _STORE


def call(name: str, jitted, args: tuple, static: dict | None = None):
    """``jitted(*args, **static)``, through the configured store when there is one."""
    static = static or {}
    if _STORE is None:
        return jitted(*args, **static)
    return _STORE.call(name, jitted, args, static)


class _Foreign(Exception):
    """A value the key cannot describe by value."""


def _own(t: type) -> bool:
    return t.__module__.split(".")[0] in _OWN


def _canon(x) -> str:
    """A string equal for equal values of the types a program's structure may hold."""
    if x is None or isinstance(x, bool | int | float | complex | str | bytes):
        return f"{type(x).__name__}:{x!r}"
    if isinstance(x, np.ndarray):
        digest = hashlib.sha256(np.ascontiguousarray(x).tobytes()).hexdigest()
        return f"nd:{x.dtype}:{x.shape}:{digest}"
    if isinstance(x, np.generic):
        return f"np:{x.dtype}:{x!r}"
    if isinstance(x, enum.Enum):
        if not _own(type(x)):
            raise _Foreign(type(x))
        return f"enum:{type(x).__module__}.{type(x).__qualname__}.{x.name}"
    if isinstance(x, type):
        if not _own(x):
            raise _Foreign(x)
        return f"type:{x.__module__}.{x.__qualname__}"
    if isinstance(x, tuple) and hasattr(x, "_fields"):  # a NamedTuple
        if not _own(type(x)):
            raise _Foreign(type(x))
        return f"nt:{type(x).__module__}.{type(x).__qualname__}({','.join(map(_canon, x))})"
    if isinstance(x, tuple | list):
        return f"{type(x).__name__}({','.join(map(_canon, x))})"
    if isinstance(x, frozenset | set):
        return f"set({','.join(sorted(map(_canon, x)))})"
    if isinstance(x, dict):
        items = sorted((_canon(k), _canon(v)) for k, v in x.items())
        return f"dict({','.join(f'{k}={v}' for k, v in items)})"
    if dataclasses.is_dataclass(x) and _own(type(x)):
        fields = ",".join(f"{f.name}={_canon(getattr(x, f.name))}"
                          for f in dataclasses.fields(x))
        return f"dc:{type(x).__module__}.{type(x).__qualname__}({fields})"
    if _plain_function(x):
        return f"fn:{x.__module__}.{x.__qualname__}"
    raise _Foreign(type(x))


def _plain_function(x) -> bool:
    """A module-level function of phalanx, NumPy or JAX: named by its module and qualified
    name, which with the sources' hash fix its code. Closures, lambdas, nested functions and
    bound methods carry values that name does not show, so they do not count."""
    module, qualname = getattr(x, "__module__", None), getattr(x, "__qualname__", None)
    if not (callable(x) and module and qualname and _own_module(module)):
        return False
    if "<" in qualname or getattr(x, "__closure__", None) or hasattr(x, "__self__"):
        return False
    return True


def _own_module(module: str) -> bool:
    return module.split(".")[0] in _OWN


def _structure(td) -> str:
    data = td.node_data()
    if data is None:
        return "*"
    kind, aux = data
    if not _own(kind):
        raise _Foreign(kind)
    children = ",".join(_structure(c) for c in td.children())
    return f"{kind.__module__}.{kind.__qualname__}[{_canon(aux)}]({children})"


def _leaf(x) -> str:
    dtype = getattr(x, "dtype", None)
    if dtype is None:
        if isinstance(x, bool | int | float | complex):
            return f"py:{type(x).__name__}"  # a Python scalar: traced weakly typed
        raise _Foreign(type(x))
    return f"{np.shape(x)}:{dtype}:{bool(getattr(x, 'weak_type', False))}"


def source_digest() -> str:
    """SHA-256 of every ``.py`` file of the installed phalanx (once per process)."""
    global _SOURCE_DIGEST
    if _SOURCE_DIGEST is None:
        root = Path(__file__).resolve().parents[2]  # the phalanx package
        h = hashlib.sha256()
        for p in sorted(root.rglob("*.py")):
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
        _SOURCE_DIGEST = h.hexdigest()
    return _SOURCE_DIGEST


def _environment() -> str:
    import jax
    import jaxlib

    config = sorted((k, repr(v)) for k, v in jax.config.values.items())
    devices = [(d.platform, d.device_kind, d.id) for d in jax.devices()]
    return repr((source_digest(), jax.__version__, jaxlib.__version__,
                 os.environ.get("XLA_FLAGS", ""), config, devices))


class Store:
    """Serialized executables in one folder, one file per key (``<key>.exe``)."""

    def __init__(self, path: Path):
        self.path = path
        self._loaded: dict[str, object] = {}

    def key(self, name: str, args: tuple, static: dict) -> str | None:
        """The key of a call, or None when its structure holds a foreign value."""
        import jax

        leaves, td = jax.tree.flatten(args)
        try:
            described = (name, _canon(static), _structure(td), [_leaf(x) for x in leaves])
        except _Foreign:
            return None
        return hashlib.sha256(repr((described, _environment())).encode()).hexdigest()

    def call(self, name: str, jitted, args: tuple, static: dict):
        import jax

        key = self.key(name, args, static)
        if key is None:
            return jitted(*args, **static)
        exe = self._loaded.get(key)
        if exe is None and (exe := self._load(key)) is not None:
            try:  # a loaded program's first call, finished here: one that cannot run is
                out = jax.block_until_ready(exe(*args))  # replaced, not the run's failure
            except jax.errors.JaxRuntimeError:
                self._file(key).unlink(missing_ok=True)
                exe = None
            else:
                self._loaded[key] = exe
                return out
        if exe is None:
            exe, fresh = _compile(jitted, args, static)
            if fresh:
                self._save(key, exe)
            self._loaded[key] = exe
        return exe(*args)

    def _file(self, key: str) -> Path:
        return self.path / f"{key}.exe"

    def _load(self, key: str):
        from jax.experimental import serialize_executable

        try:
            payload, in_tree, out_tree = pickle.loads(self._file(key).read_bytes())
            if b"lapack_" in payload:
                _initialize_lapack()
            return serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
        except Exception:  # absent, truncated or from another build: compile it again
            return None

    def _save(self, key: str, exe) -> None:
        from jax.experimental import serialize_executable

        tmp = None
        try:
            blob = pickle.dumps(serialize_executable.serialize(exe))
            self.path.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.path, suffix=".tmp")
            with os.fdopen(fd, "wb") as f:
                f.write(blob)
            os.replace(tmp, self._file(key))
        except Exception:  # not serializable or not writable: the run goes on without it
            if tmp is not None:
                Path(tmp).unlink(missing_ok=True)


def _compile(jitted, args: tuple, static: dict):
    """``(jitted.lower(*args, **static).compile(), fresh)``: fresh is False when the program
    came from JAX's persistent compilation cache. Such a program runs, but serialized again
    it does not: loaded in another process, its first call fails with ``NOT_FOUND: Function
    ... not found`` (jaxlib 0.10), so :meth:`Store.call` stores only fresh ones."""
    from jax import monitoring

    hits = []
    me = threading.get_ident()

    def listen(event: str, **kwargs) -> None:  # this thread's compilations only
        if event == "/jax/compilation_cache/cache_hits" and threading.get_ident() == me:
            hits.append(event)

    monitoring.register_event_listener(listen)
    try:
        exe = jitted.lower(*args, **static).compile()
    finally:
        monitoring.unregister_event_listener(listen)
    return exe, not hits


def _initialize_lapack() -> None:
    """Give jaxlib's LAPACK kernels their routines before a program that calls them runs.

    JAX hands them SciPy's LAPACK routines when it first lowers a linear-algebra operation
    (an SVD, a solve). A program loaded from disk was never lowered in this process, so
    without this its first LAPACK call jumps through a null pointer and the process dies
    (SIGSEGV). The serialized program names its custom-call targets (``lapack_dgesdd_ffi``
    ...), which is how :meth:`Store._load` sees that it needs them; loading SciPy's LAPACK
    costs about 0.2 s, so a program without such a call does not pay it.
    """
    from jaxlib import lapack

    lapack._lapack.initialize()

