"""Example I as a user would write it by hand in NumPy: the baseline phalanx is timed against.

Six unicycles (m = 0.2 kg, J = 1 kg m^2, L = 0.1 m), the complete-graph hexagon potential
(51) with squared target distances, controller (28) with the corrected Gamma of (13),
k1 = 15, k2 = 4, e = z + int f, classical RK4 at dt = 0.01 s for 30 s with the controller
evaluated in every stage. Vectorised over robots (arrays of shape (N, ...)); a Python loop
over time steps, as in Robotarium-style simulators. Records the state and command of every
step.

``python bench/numpy_loop.py`` prints the seconds of one run and the final potential.
"""

from __future__ import annotations

import time

import numpy as np

POSES = np.array(
    [[0.6, -0.8, 0.3], [0.9, 0.4, 2.0], [-1.0, 1.0, -0.8],
     [-0.5, -0.2, 1.2], [0.1, 0.9, -2.5], [-0.7, -0.9, 0.5]]
)


def hexagon_targets(n: int = 6) -> np.ndarray:
    """Squared target distances (n, n) of the unit regular n-gon."""
    a = 2 * np.pi * np.arange(n) / n
    p = np.stack([np.cos(a), np.sin(a)], axis=1)
    return np.sum((p[:, None, :] - p[None, :, :]) ** 2, axis=-1)


def make_field(D, m=0.2, J=1.0, L=0.1, k1=15.0, k2=4.0):
    """Closed-loop vector field of (plant (N, 5), integral of f (N, 2)) -> (rates, command)."""
    n = D.shape[0]
    W = 1.0 - np.eye(n)

    def field(plant, integral):
        x, y, th, v, om = plant.T
        c, s = np.cos(th), np.sin(th)
        z = np.stack([x + L * c, y + L * s], axis=1)
        zd = np.stack([v * c - L * om * s, v * s + L * om * c], axis=1)
        zij = z[:, None, :] - z[None, :, :]
        vij = zd[:, None, :] - zd[None, :, :]
        e2 = W * (np.sum(zij**2, axis=-1) - D)
        ed2 = W * np.sum(zij * vij, axis=-1)
        f = 4.0 * np.einsum("ij,ijk->ik", e2, zij)
        fd = 4.0 * (np.einsum("ij,ijk->ik", 2.0 * ed2, zij) + np.einsum("ij,ijk->ik", e2, vij))
        e = z + integral
        edot = zd + f
        w = om[:, None] * np.stack([zd[:, 1], -zd[:, 0]], axis=1) - fd - k1 * edot - k2 * e
        F = m * (c * w[:, 0] + s * w[:, 1])
        tau = J * (-s * w[:, 0] + c * w[:, 1]) / L
        dplant = np.stack([v * c, v * s, om, F / m, tau / J], axis=1)
        return dplant, f, np.stack([F, tau], axis=1)

    return field


def run(steps: int = 3000, dt: float = 0.01):
    """One run; returns (plant records (steps + 1, N, 5), command records, final potential)."""
    D = hexagon_targets(6)
    field = make_field(D)
    plant = np.concatenate([POSES, np.zeros((6, 2))], axis=1)
    integral = np.zeros((6, 2))
    rec_plant = np.empty((steps + 1, 6, 5))
    rec_u = np.empty((steps + 1, 6, 2))
    h = dt
    for n in range(steps + 1):
        rec_plant[n] = plant
        a1, b1, u = field(plant, integral)
        rec_u[n] = u
        if n == steps:
            break
        a2, b2, _ = field(plant + 0.5 * h * a1, integral + 0.5 * h * b1)
        a3, b3, _ = field(plant + 0.5 * h * a2, integral + 0.5 * h * b2)
        a4, b4, _ = field(plant + h * a3, integral + h * b3)
        plant = plant + h * (a1 + 2 * a2 + 2 * a3 + a4) / 6.0
        integral = integral + h * (b1 + 2 * b2 + 2 * b3 + b4) / 6.0
    x, y, th = plant[:, 0], plant[:, 1], plant[:, 2]
    z = np.stack([x + 0.1 * np.cos(th), y + 0.1 * np.sin(th)], axis=1)
    zij = z[:, None, :] - z[None, :, :]
    F = 0.5 * np.sum((1 - np.eye(6)) * (np.sum(zij**2, axis=-1) - D) ** 2)
    return rec_plant, rec_u, F


if __name__ == "__main__":
    t0 = time.perf_counter()
    _, _, F = run()
    print(f"numpy loop: {time.perf_counter() - t0:.3f} s per run, final F = {F:.3e}")
