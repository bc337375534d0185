"""JAX's persistent compilation cache for the command line.

Compiling a scenario's loop takes about a second (XLA:CPU, Example I) and is the largest
part of a short ``phalanx run``. The compiled programs depend on the scenario's shapes and
the features it uses, not on its numbers, so a second run of a scenario (or of an edited
one with the same robots) finds its program on disk. The commands turn the cache on;
the library does not (``phalanx.run`` from Python follows the user's JAX settings).

Location: ``$PHALANX_CACHE_DIR``, else ``$XDG_CACHE_HOME/phalanx/xla``, else
``~/.cache/phalanx/jax`` (shared with ``phalanx sweep``'s workers; an entry is a few hundred kB per scenario shape; delete the
folder to clear it).
``PHALANX_COMPILE_CACHE=0`` turns it off, and a cache the user configured for JAX
(``JAX_COMPILATION_CACHE_DIR``) is left as it is.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

_SET_IN_ENV: list[str] = []  # the JAX variables enable() put into the environment


def cache_dir() -> Path:
    """The cache folder (the same one ``phalanx sweep`` gives its workers by default)."""
    if os.environ.get("PHALANX_CACHE_DIR"):
        return Path(os.environ["PHALANX_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "phalanx" / "jax"


def keep_from_children() -> None:
    """Remove what :func:`enable` put into the environment, so that processes started
    from here (a sweep's workers with ``--compile-cache none``) do not inherit it."""
    while _SET_IN_ENV:
        os.environ.pop(_SET_IN_ENV.pop(), None)


def enable() -> Path | None:
    """Turn the cache on for this process; returns its folder, or None when it stays off.

    Call before JAX compiles anything (JAX decides at its first compilation whether a
    cache is used). Sets JAX's environment variables when JAX is not imported yet (so
    that this costs no import), its config otherwise.
    """
    if os.environ.get("PHALANX_COMPILE_CACHE", "1") == "0":
        return None
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None  # the user's own setting
    jax = sys.modules.get("jax")
    if jax is not None and jax.config.jax_compilation_cache_dir:
        return None
    path = cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # not writable: run without a cache rather than fail
    if not os.access(path, os.W_OK):
        return None
    settings = {
        "jax_compilation_cache_dir": str(path),
        "jax_persistent_cache_min_compile_time_secs": 0.2,
    }
    if jax is None:
        for k, v in settings.items():
            if k.upper() not in os.environ:
                os.environ[k.upper()] = str(v)
                _SET_IN_ENV.append(k.upper())
    else:
        for k, v in settings.items():
            jax.config.update(k, v)
    return path
