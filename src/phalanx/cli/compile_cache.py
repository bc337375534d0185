"""JAX's persistent compilation cache for the command line.

The compiled programs of a run depend on the scenario's shapes and the features it uses,
not on its numbers, so a second run of a scenario (or of an edited one with the same
robots) finds its program on disk instead of compiling it. A single run's programs are
also kept as executables keyed by the scenario's structure (its ``executables/``
sub-folder), so that a second run skips tracing them as well. The commands turn the cache
on; the library does not (``phalanx.run`` from Python follows the user's JAX settings).

Where, and whether, is decided from the environment when the command line starts
(:func:`cache_dir`, :func:`cache_setting`, called by :class:`phalanx.cli.app.Settings`):

- ``$PHALANX_CACHE_DIR``, else ``$XDG_CACHE_HOME/phalanx/jax``, else
  ``~/.cache/phalanx/jax`` (the folder ``phalanx sweep`` gives its workers by default; an
  entry is a few hundred kB per scenario shape; delete the folder to clear it);
- ``PHALANX_COMPILE_CACHE=0`` turns it off, and a cache the user configured for JAX
  (``JAX_COMPILATION_CACHE_DIR``) is left as it is.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Collection, Mapping
from pathlib import Path

#: programs that compile faster than this are not cached [s]
MIN_COMPILE_TIME_S = 0.2
#: the sub-folder of the single runs' executables, found before tracing
#: (:mod:`phalanx.sim._fast.executables`)
EXECUTABLES = "executables"
#: the JAX settings :func:`enable` makes, as environment variables
JAX_VARIABLES = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")
_SET_IN_ENV: list[str] = []  # the JAX variables enable() put into the environment


def cache_dir(environ: Mapping[str, str]) -> Path:
    """The cache folder.

    Parameters
    ----------
    environ : mapping
        The environment (``PHALANX_CACHE_DIR``, ``XDG_CACHE_HOME``).

    Returns
    -------
    Path
    """
    if environ.get("PHALANX_CACHE_DIR"):
        return Path(environ["PHALANX_CACHE_DIR"])
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "phalanx" / "jax"


def cache_setting(environ: Mapping[str, str]) -> Path | None:
    """The folder the command line's cache is to use, or None when it stays off.

    Parameters
    ----------
    environ : mapping
        The environment: off with ``PHALANX_COMPILE_CACHE=0`` or when the user set
        ``JAX_COMPILATION_CACHE_DIR``; else :func:`cache_dir`.

    Returns
    -------
    Path or None
    """
    if environ.get("PHALANX_COMPILE_CACHE", "1") == "0" or environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    return cache_dir(environ)


def keep_from_children() -> None:
    """Remove what :func:`enable` put into the environment, so that processes started
    from here (a sweep's workers with ``--compile-cache none``) do not inherit it."""
    while _SET_IN_ENV:
        os.environ.pop(_SET_IN_ENV.pop(), None)


def enable(path: Path | None, *, user_set: Collection[str] = ()) -> Path | None:
    """Turn the cache on for this process.

    Call before JAX compiles anything (JAX decides at its first compilation whether a
    cache is used). Sets JAX's environment variables when JAX is not imported yet (so
    that this costs no import; those in ``user_set`` are left as they are), its config
    otherwise. A folder that cannot be created or written leaves the cache off.

    Parameters
    ----------
    path : Path or None
        The cache folder (:func:`cache_setting`); None: leave the cache off.
    user_set : collection of str
        The variables of :data:`JAX_VARIABLES` the user set in the environment.

    Returns
    -------
    Path or None
        The folder in use, or None when the cache stays off.
    """
    if path is None:
        return None
    jax = sys.modules.get("jax")
    if jax is not None and jax.config.jax_compilation_cache_dir:
        return None  # configured already
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # not writable: run without a cache rather than fail
    if not os.access(path, os.W_OK):
        return None
    settings = {"jax_compilation_cache_dir": str(path),
                "jax_persistent_cache_min_compile_time_secs": MIN_COMPILE_TIME_S}
    if jax is None:
        for k, v in settings.items():
            name = k.upper()
            if name not in user_set and name not in _SET_IN_ENV:
                os.environ[name] = str(v)
                _SET_IN_ENV.append(name)
    else:
        for k, v in settings.items():
            jax.config.update(k, v)
    from phalanx.sim._fast.executables import configure_executable_store

    configure_executable_store(path / EXECUTABLES)
    return path
