"""Test helper: one batch run both ways, on lanes and with vmap, for tests that hold the two
layouts equal (imported by test files; not a test file itself)."""

from __future__ import annotations

import jax
import numpy as np

import phalanx.sim as sim
from phalanx.sim import batch as sim_batch


def lanes_and_vmap(sb, pb, keys, cfg):
    """(lanes trajectory, vmap trajectory) of the batched system sb from plant states pb (B,
    N, 5). ``lanes_call`` raises NotLaneable where lanes cannot run the program, so a test
    calling this also checks that the batch runs on lanes."""
    feats = sim.system_features(sb)
    flags = sim_batch.lane_flags(sb)
    leaves, tree = jax.tree.flatten(sb)
    shared = jax.tree.unflatten(
        tree, [x if f else np.asarray(x)[0] for x, f in zip(leaves, flags, strict=True)])
    got = sim_batch.lanes_call(shared, pb, keys, cfg, feats, flags)
    want = sim.simulate_batch._jit(cfg)(sb, pb, keys, cfg=cfg._replace(features=feats))
    return got, want
