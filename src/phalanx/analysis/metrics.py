"""Metrics of a run, computed from its recorded trajectory (NumPy, after the run).

Keys written to ``metrics.json`` (all SI units):

- ``final_potential``: F(z) at the end, eq. (3).
- ``shape_error``: final RMS over the formation's pairs of | |z_i - z_j| - target_ij | [m].
- ``settling_time_s``: the first time after which the shape error stays below 2 % of
  the formation's largest target distance (``None`` when it never does) [s].
- ``min_distance``: the smallest distance between two robot centres over the run [m].
- ``peak_force``, ``peak_torque``: largest |F| [N] and |tau| [N m] reaching the plant.
- ``control_effort``: int |u|^2 dt summed over robots (trapezoid on the record grid).
- ``centroid_drift``: distance the look-ahead points' centroid moved, start to end [m].
- ``diverged`` and, when true, ``divergence`` = {time_s, robot (1-based), cause, advice}.

Some controllers add metrics of their own (:func:`extra_metrics`, looked up by the
controller's kind): the adaptive fuzzy H-infinity controller adds the ``hinf_*`` keys of
the criterion (46) (:func:`phalanx.analysis.hinf.hinf_criterion`).
"""

from __future__ import annotations

from collections.abc import Callable
from types import MappingProxyType

import numpy as np

SETTLING_FRACTION = 0.02


def lookahead_points(plant: np.ndarray, L: np.ndarray) -> np.ndarray:
    """z (R, N, 2) from plant states (R, N, 5) and look-ahead distances (N,)."""
    th = plant[..., 2]
    return np.stack([plant[..., 0] + L * np.cos(th), plant[..., 1] + L * np.sin(th)], axis=-1)


def shape_error_series(z: np.ndarray, pairs) -> np.ndarray:
    """RMS over pairs of | |z_i - z_j| - target | for each record, (R,) [m]."""
    i, j, target = pairs
    dist = np.linalg.norm(z[:, i, :] - z[:, j, :], axis=-1)
    return np.sqrt(np.mean((dist - target) ** 2, axis=-1))


def settling_time(t: np.ndarray, err: np.ndarray, threshold: float) -> float | None:
    """First time after which err stays below threshold; None if the last value is above."""
    above = np.nonzero(err >= threshold)[0]
    if len(above) == 0:
        return float(t[0])
    k = above[-1] + 1
    return None if k >= len(t) else float(t[k])


def min_robot_distance(plant: np.ndarray) -> float:
    r = plant[..., :2]
    n = r.shape[1]
    if n < 2:
        return float("inf")
    i, j = np.triu_indices(n, k=1)
    return float(np.min(np.linalg.norm(r[:, i] - r[:, j], axis=-1)))


def divergence_advice(cause: str, loop: str, dt: float, substeps: int) -> str:
    """What to try after a divergence."""
    if loop == "sampled":
        return (
            f"the sampled loop at a control period of {dt:g} s ({1 / dt:g} Hz) is too slow for "
            f"these robot parameters and gains: try dt = {dt / 5:g} s ({5 / dt:g} Hz), actuator "
            "limits, lower gains, or the continuous loop (with the paper's robots 100 Hz fails for "
            "most starts in [-1, 1]^2 and 200 Hz works)"
        )
    return (
        f"RK4 at a step of {dt / substeps:g} s is unstable for this start: try dt = {dt / 5:g} s "
        f"or substeps = {substeps * 5}, starts closer together (the potential is quartic), or "
        "actuator limits"
    )


def compute_metrics(
    t: np.ndarray,
    plant: np.ndarray,
    u: np.ndarray,
    potential: np.ndarray,
    L: np.ndarray,
    pairs,
    *,
    status: int,
    t_fail: float,
    robot_fail: int,
    loop: str,
    dt: float,
    substeps: int,
) -> dict:
    """The metrics dictionary of one run (valid records only; keys in the module docstring).

    Parameters
    ----------
    t : ndarray
        Record times (R,) [s].
    plant : ndarray
        Plant states (R, N, 5): x, y [m], theta [rad], v [m/s], omega [rad/s].
    u : ndarray
        Inputs reaching the plant (R, N, 2): F [N], tau [N m].
    potential : ndarray
        Formation potential F(z) (R,).
    L : ndarray
        Look-ahead distances (N,) [m].
    pairs : tuple
        ``(i, j, target)`` of the formation's pairs (:meth:`shape_pairs`).
    status : int
        The run's status (``STATUS_OK`` or the cause of its divergence).
    t_fail : float
        Time of the divergence [s].
    robot_fail : int
        Robot that diverged (0-based).
    loop, dt, substeps
        The simulation settings, for the advice after a divergence.

    Returns
    -------
    dict
    """
    from phalanx.sim.types import STATUS_NAMES, STATUS_OK

    z = lookahead_points(plant, L)
    err = shape_error_series(z, pairs)
    largest = float(np.max(pairs[2])) if len(pairs[2]) else 1.0
    dt_rec = np.diff(t)
    usq = np.sum(u**2, axis=(1, 2))
    effort = float(np.sum(0.5 * (usq[1:] + usq[:-1]) * dt_rec)) if len(t) > 1 else 0.0
    m = {
        "final_potential": float(potential[-1]),
        "shape_error": float(err[-1]),
        "settling_time_s": settling_time(t, err, SETTLING_FRACTION * largest),
        "settling_threshold_m": SETTLING_FRACTION * largest,
        "min_distance": min_robot_distance(plant),
        "peak_force": float(np.max(np.abs(u[..., 0]))),
        "peak_torque": float(np.max(np.abs(u[..., 1]))),
        "control_effort": effort,
        "centroid_drift": float(np.linalg.norm(z[-1].mean(0) - z[0].mean(0))),
        "duration_s": float(t[-1]),
        "diverged": bool(status != STATUS_OK),
    }
    if status != STATUS_OK:
        cause = STATUS_NAMES[int(status)]
        m["divergence"] = {
            "time_s": float(t_fail),
            "robot": int(robot_fail) + 1,
            "cause": cause,
            "advice": divergence_advice(cause, loop, dt, substeps),
        }
        for k in ("final_potential", "shape_error"):
            m[k] = float("nan") if not np.isfinite(m[k]) else m[k]
    return m


def _hinf(built, traj) -> dict:
    from phalanx.analysis.hinf import hinf_criterion

    return hinf_criterion(built, traj)


#: controller kind -> fn(built, traj) -> dict of the metrics that kind adds (read-only)
EXTRA_METRICS: MappingProxyType[str, Callable[..., dict]] = MappingProxyType(
    {"adaptive_fuzzy_hinf": _hinf}
)


def has_extra_metrics(kind: str) -> bool:
    """Whether runs of controller ``kind`` have metrics beyond :func:`compute_metrics`.

    Parameters
    ----------
    kind : str
        A controller kind (``controller.kind`` of a scenario).

    Returns
    -------
    bool
    """
    return kind in EXTRA_METRICS


def extra_metrics(kind: str, built, traj) -> dict:
    """The metrics that controller ``kind`` adds to :func:`compute_metrics` for one run.

    Parameters
    ----------
    kind : str
        The run's controller kind.
    built : phalanx.config.scenario.BuiltRun
        The run as built from its scenario.
    traj : phalanx.sim.Trajectory
        Its recorded trajectory.

    Returns
    -------
    dict
        Metric name -> value; empty for a kind without extra metrics.
    """
    fn = EXTRA_METRICS.get(kind)
    return {} if fn is None else fn(built, traj)
