"""Compiled runs: :func:`simulate_jit` (one run) and :func:`simulate_batch` (a batch).

Each looks at the concrete System before compiling and leaves out what the run does not
use (:class:`~phalanx.sim.types.Features`, kept in ``cfg.features``): no PRNG work without
noise or random disturbances, no actuator model for ideal actuators, no failure masks
without failures. One compilation per shapes, config and features. Their ``.lower``
compiles the general loop (valid for any data of the same shapes) unless the config
carries features.
"""

from __future__ import annotations

from collections import OrderedDict

import jax
import numpy as np

from phalanx.pytrees import Structure
from phalanx.sim import batch, loop
from phalanx.sim._fast import executables, lanes
from phalanx.sim.types import ALL_FEATURES, Features, SimConfig


def compiler_options(opt_level: int | None) -> dict | None:
    """XLA compiler options for :attr:`SimConfig.opt_level` (None: XLA's defaults)."""
    return None if opt_level is None else {"xla_backend_optimization_level": int(opt_level)}


class _LastFeatures:
    """The features of the last few Systems seen (at most ``size``, least recently used
    dropped): a call with the very same arrays again (JAX arrays are immutable) skips
    reading them on the host, a few device-to-host copies that cost 0.1-0.8 ms, up to 10 %
    of a run of Example I. Several entries, so that alternating Systems (a float64 and a
    float32 run, a comparison's variants) hit too. Holds references to the event, sensing
    and actuator arrays of those Systems only."""

    def __init__(self, size: int = 8):
        self.size = size
        self.entries: OrderedDict[tuple, tuple[tuple, Features]] = OrderedDict()

    def __call__(self, system) -> Features:
        leaves = tuple(jax.tree.leaves((system.sensing, system.disturbance, system.failures,
                                        system.actuators)))  # what the features depend on
        key = tuple(map(id, leaves))
        hit = self.entries.get(key)
        if hit is not None and all(a is b for a, b in zip(leaves, hit[0], strict=True)):
            self.entries.move_to_end(key)
            return hit[1]
        features = loop.system_features(system)
        if all(isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer) for x in leaves):
            self.entries[key] = (leaves, features)
            self.entries.move_to_end(key)
            while len(self.entries) > self.size:
                self.entries.popitem(last=False)
        return features


def _with_features(cfg: SimConfig, system, features: Features | None, last) -> SimConfig:
    if features is not None:
        return cfg._replace(features=features)
    if cfg.features is not None:
        return cfg
    return cfg._replace(features=last(system))


class _Compiled:
    """A jitted simulator that specialises on the features of its (concrete) System."""

    def __init__(self, fn, doc: str, batched: bool):
        self._fn = fn
        self._jits: dict = {}
        self._batched = batched
        self._not_laneable: set = set()
        self._last = _LastFeatures()
        self.__doc__ = doc
        self.__name__ = fn.__name__

    def __call__(self, system, plant0, keys, cfg: SimConfig, features: Features | None = None):
        cfg = _with_features(cfg, system, features, self._last).check()
        if not self._batched:
            return executables.call(f"phalanx.sim.{self.__name__}", self._jit(cfg),
                                    (system, plant0, keys), {"cfg": cfg})
        if (batch.lanes_supported(cfg.features, cfg, system.controller, np.shape(plant0)[1])
                and np.shape(plant0)[0] >= batch.LANES_MIN_BATCH):
            out = self._lanes(system, plant0, keys, cfg)
            if out is not None:
                return out
        system, plant0, keys = batch.split_over_devices((system, plant0, keys))
        return self._jit(cfg)(system, plant0, keys, cfg=cfg)

    def _jit(self, cfg: SimConfig):
        """The jitted loop for ``cfg.opt_level`` (compiler options only on CPU)."""
        level = cfg.opt_level if jax.default_backend() == "cpu" else None
        jitted = self._jits.get(level)
        if jitted is None:
            jitted = self._jits[level] = jax.jit(
                self._fn, static_argnames=("cfg",), compiler_options=compiler_options(level))
        return jitted

    def _lanes(self, system, plant0, keys, cfg: SimConfig):
        """The batch on lanes, or None where that path cannot run it."""
        flags = batch.lane_flags(system)
        if flags is None:
            return None
        leaves, tree = jax.tree.flatten(system)
        shapes = tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves)
        key = (Structure(tree), shapes, np.shape(plant0), cfg, flags)
        if key in self._not_laneable:
            return None
        shared = jax.tree.unflatten(
            tree, [x if f else np.asarray(x)[0] for x, f in zip(leaves, flags, strict=True)])
        try:
            return batch.lanes_call(shared, plant0, keys, cfg, cfg.features, flags)
        except lanes.NotLaneable:
            self._not_laneable.add(key)
            return None

    def lower(self, system, plant0, keys, cfg: SimConfig, features: Features | None = None):
        """``jax.jit(...).lower`` of the general loop (or of ``features``/``cfg.features``)."""
        if features is None:
            features = cfg.features or ALL_FEATURES
        return self._jit(cfg).lower(system, plant0, keys, cfg=cfg._replace(features=features))


simulate_jit = _Compiled(
    loop.simulate,
    """Compiled :func:`phalanx.sim.simulate`: ``simulate_jit(system, plant0, key, cfg,
    features=None)``; the features are found from ``system`` when neither ``features`` nor
    ``cfg.features`` gives them.""",
    batched=False,
)

simulate_batch = _Compiled(
    batch.simulate_vmap,
    """A batch of runs in one compiled call: every leaf of ``system``, ``plant0`` (B, N, 5)
    and ``keys`` (B, ...) carries a leading batch axis B; each member has its own status.
    ``simulate_batch(system, plant0, keys, cfg, features=None)``; the features are those any
    member needs. Runs on lanes where it can (:mod:`phalanx.sim.batch`), split over the CPU
    devices when there are several.""",
    batched=True,
)
