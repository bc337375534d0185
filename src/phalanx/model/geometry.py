"""Planar geometry of formations in NumPy, for drawing and measuring (no JAX, so that
figures can be drawn in a process that never imports it, see :mod:`phalanx.cli.render_worker`).
"""

from __future__ import annotations

import numpy as np


def fit_similarity(z: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Target points (N, 2) moved by the rotation and translation that best fit positions z.

    Least squares (Kabsch / Procrustes, reflections allowed, no scaling): the target
    polygon drawn over a formation.
    """
    z = np.asarray(z, float)
    t = np.asarray(target, float)
    zc, tc = z.mean(0), t.mean(0)
    u, _, vt = np.linalg.svd((t - tc).T @ (z - zc))
    rot = u @ vt
    return (t - tc) @ rot + zc


def points_from_distances(dist: np.ndarray) -> np.ndarray:
    """Planar points (N, 2) whose distances best match a table (classical MDS), for drawing."""
    d2 = np.asarray(dist, float) ** 2
    n = d2.shape[0]
    c = np.eye(n) - np.ones((n, n)) / n
    b = -0.5 * c @ d2 @ c
    w, v = np.linalg.eigh(b)
    idx = np.argsort(w)[::-1][:2]
    return v[:, idx] * np.sqrt(np.maximum(w[idx], 0.0))
