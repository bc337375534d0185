"""Metrics of a run, computed from its recorded trajectory (NumPy, after the run).

Keys written to ``metrics.json`` (all SI units):

- ``final_potential``: F(z) at the end, eq. (3).
- ``shape_error``: final RMS over the formation's pairs of | |z_i - z_j| - target_ij | [m]
  (distance targets) or of | (z_j - z_i) - (p_j - p_i) | (displacement and bearing targets,
  which fix the shape up to translation only; :func:`shape_error_series`).
- ``settling_time_s``: the first time after which the shape error stays below 2 % of
  the formation's largest target distance (``None`` when it never does) [s].
- ``segments`` (only for a formation whose target changes in time,
  :class:`phalanx.model.schedule.ScheduledFormation`): one entry per segment, in time
  order, with ``start_s``, ``end_s`` [s] (the next segment's start, or the end of the
  records), ``settling_threshold_m`` (2 % of the segment's largest target length),
  ``settling_time_s`` (from the segment's start until its shape error, measured with the
  segment's own pairs over its records, stays below the threshold; ``None`` when it does
  not by the segment's end) and ``shape_error`` (at the segment's last record) [m]; both
  ``None`` for a segment without records. ``shape_error``, ``settling_threshold_m`` and
  ``settling_time_s`` of the run are then the last segment's (its settling time counted
  from t = 0: its ``start_s`` plus its own).
- ``min_distance``: the smallest distance between two robot centres over the run [m].
- ``peak_force``, ``peak_torque``: largest |F| [N] and |tau| [N m] reaching the plant.
- ``control_effort``: int |u|^2 dt summed over robots (trapezoid on the record grid).
- ``centroid_drift``: distance the look-ahead points' centroid moved, start to end [m].
- ``diverged`` and, when true, ``divergence`` = {time_s, robot (1-based), cause, advice}.

Safety keys (:func:`safety_metrics`; the run's :class:`~phalanx.model.scene.Scene`: each
body a disc of radius ``rho_i`` [m] about its wheel-axle centre ``plant[..., :2]``, not
the look-ahead point; clearances as in :mod:`phalanx.model.scene`):

- ``collisions``: contact events [count]: a pair of bodies, a body and an obstacle, or a
  body and one of the arena's four walls *starting* to overlap, i.e. their clearance is
  >= 0 at one record and < 0 at the next. An overlap lasting many records counts once; one
  present at the first record counts not at all (a run cannot start overlapped). Only
  the records are checked: a contact that starts and ends between two records is missed
  (record more often, ``simulation.record_every``, to catch short ones).
- ``min_clearance``: the smallest clearance over the records [m], pairs, obstacles and
  walls together; negative: an overlap that deep; ``null`` when there is nothing to hit
  (one robot, no obstacle, no arena).
- ``peak_wheel_speed_ratio``: the largest |w_R|, |w_L| over ``max_wheel_speed`` of the
  robot's preset [1] (wheel speeds of the plant's v, omega, with each robot's own wheel
  geometry); ``peak_wheel_torque_ratio``: the largest |tau_R|, |tau_L| of the input
  reaching the plant over ``max_wheel_torque`` [1]; the largest over the robots, each
  against its own preset's limits (a team may mix presets). Above 1: past the limit.
  ``null`` when no robot's preset has wheels or that limit.
- ``safety_infeasible_steps``: steps in which the safety filter could not meet all its
  constraints [count] (its controller state's ``infeasible`` counter; 0 without a filter).

Formation tasks (only where the run has them):

- ``tracking_error``: a moving formation's (``[formation.motion]``, or leaders) error of
  the centroid and of the orientation against the reference (M1) of
  :mod:`phalanx.model.motion`, sqrt(|zbar - c|^2 + (rho dphi)^2) [m] per record, with zbar
  the look-ahead points' centroid, dphi the rotation that best fits the reference shape to
  the robots' (2-D Procrustes) and rho the RMS distance of the target points from their
  centroid (an orientation error as an arc length at the shape's size); its RMS over the
  records after the shape and the tracking have both settled (the last half of the run
  when either never does). ``tracking_settling_time_s``: the first time after which that
  error stays below the settling threshold (``settling_threshold_m``) [s], ``null`` if it
  does not.
- ``messages_sent``, ``messages_lost``: with ``[communication]``, the messages sent on all
  links (pairs within range at a broadcast) and, of those, the ones the channel lost
  [count] (:mod:`phalanx.model.communication`).

The pairs are compared with a k-d tree per record above :data:`_DENSE_MAX_N` robots and
the records are taken in blocks, so memory stays bounded for large swarms.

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
    """RMS over pairs of what the formation's family fixes, for each record, (R,) [m].

    ``pairs = (i, j, target)`` (the formation's ``shape_pairs()``): with target distances
    (P,), the error of each pair is | |z_i - z_j| - target | (distance targets: the shape up
    to translation and rotation); with target displacements p_j - p_i (P, 2), it is
    | (z_j - z_i) - target | (displacement and bearing targets: the shape up to translation
    only, so a turned or scaled formation counts as wrong).
    """
    i, j, target = pairs
    target = np.asarray(target, dtype=float)
    if target.ndim == 2:
        err = np.linalg.norm(z[:, j, :] - z[:, i, :] - target, axis=-1)
        return np.sqrt(np.mean(err**2, axis=-1))
    dist = np.linalg.norm(z[:, i, :] - z[:, j, :], axis=-1)
    return np.sqrt(np.mean((dist - target) ** 2, axis=-1))


def target_lengths(pairs) -> np.ndarray:
    """The target length [m] of each pair of ``pairs`` (target distances, or the lengths of
    target displacements)."""
    target = np.asarray(pairs[2], dtype=float)
    return np.linalg.norm(target, axis=-1) if target.ndim == 2 else target


def settling_time(t: np.ndarray, err: np.ndarray, threshold: float) -> float | None:
    """First time after which err stays below threshold; None if the last value is above."""
    above = np.nonzero(err >= threshold)[0]
    if len(above) == 0:
        return float(t[0])
    k = above[-1] + 1
    return None if k >= len(t) else float(t[k])


def segment_metrics(t: np.ndarray, z: np.ndarray, schedule, end_s: float) -> list[dict]:
    """The ``segments`` entries (module docstring) of a run whose target changes in time.

    Parameters
    ----------
    t : ndarray
        Record times (R,) [s].
    z : ndarray
        Look-ahead points (R, N, 2) [m].
    schedule : sequence
        ``(start [s], pairs)`` of every segment in time order, the first starting at 0;
        ``pairs`` as :func:`shape_error_series` takes them.
    end_s : float
        The end of the last segment [s].

    Returns
    -------
    list of dict
        ``start_s``, ``end_s``, ``settling_threshold_m``, ``settling_time_s`` (from the
        segment's start) and ``shape_error`` per segment. A record within round-off of a
        start belongs to the segment that starts there, as in the simulation
        (:data:`phalanx.model.schedule.SWITCH_RTOL`).
    """
    from phalanx.model.schedule import SWITCH_RTOL

    t = np.asarray(t)
    eps = np.finfo(t.dtype if np.issubdtype(t.dtype, np.floating) else float).eps
    starts = [float(s) for s, _ in schedule]
    out = []
    for k, (start, pairs) in enumerate(schedule):
        end = starts[k + 1] if k + 1 < len(starts) else float(end_s)

        def reached(x):
            return t + SWITCH_RTOL * eps * np.maximum(1.0, np.abs(t)) >= x

        sel = reached(start) & (~reached(end) if k + 1 < len(starts) else True)
        largest = float(np.max(target_lengths(pairs))) if len(pairs[2]) else 1.0
        threshold = SETTLING_FRACTION * largest
        entry = {"start_s": float(start), "end_s": end, "settling_threshold_m": threshold,
                 "settling_time_s": None, "shape_error": None}
        if np.any(sel):
            ts = t[sel].astype(float)
            err = shape_error_series(z[sel], pairs)
            settled = settling_time(ts - start, err, threshold)
            entry["settling_time_s"] = None if settled is None else max(0.0, settled)
            entry["shape_error"] = float(err[-1])
        out.append(entry)
    return out


def min_robot_distance(plant: np.ndarray) -> float:
    """The smallest distance [m] between two robot centres over the records of plant
    (R, N, 5) (inf for one robot); memory bounded in N as :func:`pair_contacts`."""
    r = np.asarray(plant)[..., :2]
    return pair_contacts(r, np.zeros(r.shape[1]))[2]


#: up to this many robots all pairs of a block of records are compared at once; above, a
#: k-d tree per record finds the close pairs (no N x N array)
_DENSE_MAX_N = 256
#: elements per block of records in the pair and obstacle arrays (bounds their memory)
_BLOCK = 1 << 20


def contact_onsets(overlap: np.ndarray, before: np.ndarray | None = None) -> int:
    """Contact events in ``overlap`` (R, ...) bool: entries False at one record and True at
    the next. before: the overlap (...) of the record before the first (None: an overlap at
    the first record is no event)."""
    hit = np.asarray(overlap, bool)
    if before is not None:
        hit = np.concatenate([np.asarray(before, bool)[None], hit])
    return int(np.count_nonzero(hit[1:] & ~hit[:-1]))


def pair_contacts(xy: np.ndarray, radius: np.ndarray) -> tuple[int, float, float]:
    """Contacts between the bodies along a trajectory.

    Parameters
    ----------
    xy : ndarray
        Body centres (R, N, 2) [m] (the wheel-axle centres ``plant[..., :2]``).
    radius : ndarray
        Body radii (N,) [m].

    Returns
    -------
    tuple
        ``(events, min_clearance, min_distance)``: the pairs that start to overlap (clearance
        >= 0 at one record, < 0 at the next; see :mod:`phalanx.model.scene`), the smallest
        pair clearance [m] and the smallest centre distance [m] over the records (inf for one
        robot). Up to :data:`_DENSE_MAX_N` robots all pairs of a block of records are
        compared; above, a k-d tree per record (:func:`phalanx.model.scene.closest_pair`,
        :func:`~phalanx.model.scene.overlapping_pairs`). Records with a non-finite centre
        are skipped (and end an overlap).
    """
    from phalanx.model.scene import closest_pair, overlapping_pairs

    xy = np.asarray(xy, float)
    rho = np.asarray(radius, float)
    n_rec, n = xy.shape[:2]
    if n < 2 or n_rec == 0:
        return 0, float("inf"), float("inf")
    events, c_min, d_min = 0, np.inf, np.inf
    if n <= _DENSE_MAX_N:
        i, j = np.triu_indices(n, k=1)
        rsum = rho[i] + rho[j]
        block = max(1, _BLOCK // len(i))
        prev = None
        x, y = np.ascontiguousarray(xy[..., 0]), np.ascontiguousarray(xy[..., 1])
        for k0 in range(0, n_rec, block):
            xb, yb = x[k0:k0 + block], y[k0:k0 + block]
            dx = np.take(xb, i, axis=1) - np.take(xb, j, axis=1)  # (C, P)
            dy = np.take(yb, i, axis=1) - np.take(yb, j, axis=1)
            d = np.sqrt(dx * dx + dy * dy)
            c = d - rsum
            ok = np.isfinite(c)
            if ok.all():
                d_min, c_min = min(d_min, float(d.min())), min(c_min, float(c.min()))
            elif ok.any():
                d_min = min(d_min, float(d[ok].min()))
                c_min = min(c_min, float(c[ok].min()))
            hit = c < 0  # NaN: False
            events += contact_onsets(hit, prev)
            prev = hit[-1]
        return events, c_min, d_min
    prev_keys = np.zeros(0, np.int64)
    for k in range(n_rec):
        p = xy[k]
        if not np.all(np.isfinite(p)):
            prev_keys = np.zeros(0, np.int64)
            continue
        c, d = closest_pair(p, rho)
        c_min, d_min = min(c_min, c), min(d_min, d)
        if c < 0:
            hit = overlapping_pairs(p, rho).astype(np.int64)
            keys = hit[:, 0] * n + hit[:, 1]
            if k > 0:  # an overlap at the first record is no event
                events += int(np.count_nonzero(~np.isin(keys, prev_keys)))
            prev_keys = keys
        else:
            prev_keys = np.zeros(0, np.int64)
    return events, float(c_min), float(d_min)


def scene_contacts(xy: np.ndarray, scene) -> tuple[int, float]:
    """Contacts between the bodies and the obstacles and walls along a trajectory.

    Parameters
    ----------
    xy : ndarray
        Body centres (R, N, 2) [m].
    scene : phalanx.model.scene.Scene
        Radii, obstacles and arena.

    Returns
    -------
    tuple
        ``(events, min_clearance)``: the (body, obstacle) and (body, wall) pairs that start
        to overlap (each of the four walls on its own), and their smallest clearance [m]
        (inf without obstacles and arena). The records are taken in blocks, so memory is
        bounded whatever R and N.
    """
    from phalanx.model.scene import obstacle_clearances, wall_clearances

    xy = np.asarray(xy, float)
    n_rec, n = xy.shape[:2]
    if n_rec == 0 or (scene.n_obstacles == 0 and scene.arena is None):
        return 0, float("inf")
    corners = max([len(p) for p in scene.polygons], default=1)
    block = max(1, _BLOCK // (n * max(corners, scene.n_obstacles + 4)))
    events, c_min, prev = 0, np.inf, None
    for k0 in range(0, n_rec, block):
        p = xy[k0:k0 + block]
        c = np.concatenate([obstacle_clearances(p, scene), wall_clearances(p, scene)], axis=-1)
        ok = np.isfinite(c)
        if ok.any():
            c_min = min(c_min, float(c[ok].min()))
        hit = c < 0
        events += contact_onsets(hit, prev)
        prev = hit[-1]
    return events, float(c_min)


def _robot_presets(preset, n: int) -> list:
    """(N,) presets from one preset (or None) for all or a sequence of one per robot."""
    if preset is None or not isinstance(preset, (list, tuple)) or hasattr(preset, "_fields"):
        return [preset] * n
    if len(preset) != n:
        raise ValueError(f"{len(preset)} presets for {n} robots: give one or one per robot")
    return list(preset)


def wheel_limit_ratios_by_robot(plant: np.ndarray, u: np.ndarray, preset
                                ) -> tuple[np.ndarray, np.ndarray]:
    """Each robot's largest |wheel speed| over its speed limit and |wheel torque| over its
    torque limit, over its two wheels and every record, (N,) each (NaN for a robot whose
    preset has no wheel geometry or that limit).

    Wheel speeds ``w_R,L = (v +- omega W_i / 2) / R_i`` of the plant's (v, omega), wheel
    torques ``tau_R,L = (F R_i +- 2 tau R_i / W_i) / 2`` of the input (F, tau) reaching the
    plant (:func:`phalanx.model.actuators.wheel_speeds`,
    :func:`~phalanx.model.actuators.wheel_torques`), with robot i's own wheel radius R_i,
    track W_i and limits.

    Parameters
    ----------
    plant : ndarray
        Plant states (R, N, 5).
    u : ndarray
        Inputs reaching the plant (R, N, 2): F [N], tau [N m].
    preset : RobotPreset, sequence of RobotPreset or None
        One preset for every robot, or one per robot (a heterogeneous team):
        ``wheel_radius`` R [m], ``track`` W [m], ``max_wheel_speed`` [rad/s],
        ``max_wheel_torque`` [N m]; None: no wheels.

    Returns
    -------
    tuple
        ``(speed ratios (N,), torque ratios (N,))`` [1].
    """
    from phalanx.model.actuators import wheel_speeds, wheel_torques

    plant, u = np.asarray(plant, float), np.asarray(u, float)
    n = plant.shape[1]
    presets = _robot_presets(preset, n)
    speed, torque = np.full(n, np.nan), np.full(n, np.nan)
    for i, p in enumerate(presets):
        if p is None or not p.wheel_radius or not p.track:
            continue
        R, W = float(p.wheel_radius), float(p.track)
        if p.max_wheel_speed and plant.shape[0]:
            w = np.asarray(wheel_speeds(plant[:, i, 3], plant[:, i, 4], R, W))
            speed[i] = float(np.max(np.abs(w))) / float(p.max_wheel_speed)
        if p.max_wheel_torque and u.shape[0]:
            tw = np.asarray(wheel_torques(u[:, i], R, W))
            torque[i] = float(np.max(np.abs(tw))) / float(p.max_wheel_torque)
    return speed, torque


def wheel_limit_ratios(plant: np.ndarray, u: np.ndarray, preset) -> tuple[float | None,
                                                                         float | None]:
    """The largest |wheel speed| over the speed limit and |wheel torque| over the torque
    limit, over every robot (each against its own preset's limits), wheel and record.

    Parameters
    ----------
    plant : ndarray
        Plant states (R, N, 5).
    u : ndarray
        Inputs reaching the plant (R, N, 2): F [N], tau [N m].
    preset : RobotPreset, sequence of RobotPreset or None
        The robots' preset, or one per robot (:func:`wheel_limit_ratios_by_robot`).

    Returns
    -------
    tuple
        ``(speed ratio, torque ratio)``, each None where no robot has wheel geometry and
        that limit.
    """
    plant = np.asarray(plant, float)
    if plant.ndim != 3 or plant.shape[1] == 0:
        return None, None
    speed, torque = wheel_limit_ratios_by_robot(plant, u, preset)

    def peak(r):
        return None if np.all(np.isnan(r)) else float(np.nanmax(r))

    return peak(speed), peak(torque)


def tracking_series(z: np.ndarray, centroid: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The tracking error of each record (R,) [m]: sqrt(|zbar - c|^2 + (rho dphi)^2)
    (module docstring); z, points (R, N, 2), centroid (R, 2)."""
    zc = z - z.mean(axis=1, keepdims=True)
    pc = points - points.mean(axis=1, keepdims=True)
    cross = np.sum(pc[..., 0] * zc[..., 1] - pc[..., 1] * zc[..., 0], axis=1)
    dot = np.sum(pc[..., 0] * zc[..., 0] + pc[..., 1] * zc[..., 1], axis=1)
    dphi = np.arctan2(cross, dot)
    rho = np.sqrt(np.mean(np.sum(pc**2, axis=-1), axis=1))
    dc = z.mean(axis=1) - centroid
    return np.sqrt(np.sum(dc**2, axis=1) + (rho * dphi) ** 2)


def tracking_metrics(t: np.ndarray, z: np.ndarray, centroid: np.ndarray, points: np.ndarray,
                     settled_s: float | None, threshold: float) -> dict:
    """``tracking_error`` and ``tracking_settling_time_s`` (module docstring) [m], [s].

    Parameters
    ----------
    t : ndarray
        Record times (R,) [s].
    z : ndarray
        Look-ahead points (R, N, 2) [m].
    centroid : ndarray
        The reference centroid c(t) (R, 2) [m].
    points : ndarray
        The reference points p*(t) (R, N, 2) [m].
    settled_s : float or None
        The shape's settling time [s] (None: it never settles).
    threshold : float
        The settling threshold [m] (that of the shape error).

    Returns
    -------
    dict
    """
    t = np.asarray(t, float)
    err = tracking_series(np.asarray(z, float), np.asarray(centroid, float),
                          np.asarray(points, float))
    tracked = settling_time(t, err, threshold)
    start = t[-1] / 2 if settled_s is None or tracked is None else max(settled_s, tracked)
    keep = t >= start
    return {"tracking_error": float(np.sqrt(np.mean(err[keep] ** 2))),
            "tracking_settling_time_s": tracked}


def message_counts(cstate) -> dict:
    """``messages_sent`` and ``messages_lost`` from a controller state that carries the
    communication state (``messages``); empty when it has none."""
    msg = getattr(cstate, "messages", None)
    if msg is None:
        return {}
    return {"messages_sent": int(round(float(np.sum(np.asarray(msg.sent))))),
            "messages_lost": int(round(float(np.sum(np.asarray(msg.lost)))))}


def infeasible_steps(cstate) -> float:
    """The safety filter's count of steps whose constraints could not all be met: the sum of
    the controller state's ``infeasible`` counter (0 when the state has none)."""
    count = getattr(cstate, "infeasible", None)
    if count is None and isinstance(cstate, dict):
        count = cstate.get("infeasible")
    return 0.0 if count is None else float(np.sum(np.asarray(count)))


def safety_metrics(plant: np.ndarray, u: np.ndarray, scene, preset=None, cstate=None) -> dict:
    """The safety keys of the metrics (module docstring) of one run's records, and
    ``min_distance`` from the same pass over the pairs.

    Parameters
    ----------
    plant : ndarray
        Plant states (R, N, 5); the bodies are discs about ``plant[..., :2]``.
    u : ndarray
        Inputs reaching the plant (R, N, 2).
    scene : phalanx.model.scene.Scene
        Body radii (N,) [m], obstacles, arena.
    preset : phalanx.model.robots.RobotPreset, sequence of them, or None
        For the wheel ratios (:func:`wheel_limit_ratios`): one for all or one per robot;
        None: no wheels.
    cstate : object or None
        The controller state at the end of the run (:func:`infeasible_steps`).

    Returns
    -------
    dict
    """
    xy = np.asarray(plant, float)[..., :2]
    pair_events, pair_min, d_min = pair_contacts(xy, scene.radius)
    obst_events, obst_min = scene_contacts(xy, scene)
    speed, torque = wheel_limit_ratios(plant, u, preset)
    return {
        "min_distance": d_min,
        "collisions": pair_events + obst_events,
        "min_clearance": min(pair_min, obst_min),
        "peak_wheel_speed_ratio": speed,
        "peak_wheel_torque_ratio": torque,
        "safety_infeasible_steps": infeasible_steps(cstate),
    }


#: RK4's stability limit on the negative real axis: |h lambda| <= 2.785 for a step h
RK4_REAL_LIMIT = 2.785
#: the limit of the sampled loop's control period: |dt lambda| <= 2 (a zero-order hold
#: behaves like a forward-Euler step on the fastest mode)
HOLD_LIMIT = 2.0
#: the advised step keeps this fraction of the limit (the rate is sampled at a few states
#: of the run, not bounded over all of them)
ADVICE_MARGIN = 0.5
#: an advised step below this is not advised: the scenario is called too stiff [s]
MIN_ADVISED_STEP = 1e-4
#: largest substeps a scenario may ask for (``simulation.substeps``)
MAX_SUBSTEPS = 1000
#: most robots for which the potential's Hessian is decomposed exactly (above: a bound)
_EXACT_MAX_N = 600
_NICE = (1, 2, 4, 5, 10, 20, 25, 40, 50, 100, 200, 250, 400, 500, 1000, 2000, 2500, 5000)


def _polynomial_blocks(w, d, z):
    """A_ij = 4 w_ij ((|z_ij|^2 - d_ij) I + 2 z_ij z_ij^T) for a block of rows, (n, N, 2, 2)."""
    zij = z[:, None, :] - z[None, :, :] if z.ndim == 2 else z
    s = w * (np.sum(zij**2, axis=-1) - d)
    eye = np.eye(2)
    return 4.0 * (s[..., None, None] * eye + 2.0 * w[..., None, None] * zij[..., :, None]
                  * zij[..., None, :])


def _spectral_radius(h: np.ndarray, iterations: int = 200, rtol: float = 1e-3) -> float:
    """The largest |eigenvalue| of a symmetric matrix, by power iteration (a few matrix-vector
    products: cheaper here than a full decomposition); the estimate is from below, to
    ``rtol``."""
    h = 0.5 * (h + h.T)
    v = np.random.default_rng(0).standard_normal(h.shape[0])
    v /= np.linalg.norm(v)
    est = 0.0
    for _ in range(iterations):
        hv = h @ v
        norm = float(np.linalg.norm(hv))
        if norm == 0.0:
            return 0.0
        if abs(norm - est) <= rtol * norm:
            return norm
        est, v = norm, hv / norm
    return est


def potential_stiffness(formation, z: np.ndarray) -> float | None:
    """The spectral radius of the potential's Hessian d^2F/dz^2 at z (N, 2) [1/s per unit gain].

    Power iteration on the Hessian for the polynomial potentials (4)/(51) of up to
    :data:`_EXACT_MAX_N` robots, Gershgorin's bound above; a user potential
    (:class:`~phalanx.model.formations.PotentialFormation`) of up to 300 robots by automatic
    differentiation. None for a potential of any other kind.

    The Hessian of F = 1/2 sum_ij w_ij s_ij^2 + sum_i kappa_i g_i^2, s_ij = |z_i - z_j|^2 -
    d_ij, g_i = |z_i|^2 - c_i, has the 2 x 2 blocks H_ij = -A_ij (i != j) and
    H_ii = sum_j A_ij + 4 kappa_i (g_i I + 2 z_i z_i^T), A_ij = 4 w_ij (s_ij I + 2 z_ij z_ij^T).
    """
    z = np.asarray(z, dtype=float)
    n = z.shape[0]
    poly = formation
    if not hasattr(formation, "w") and hasattr(formation, "to_polynomial") and n <= 4000:
        poly = formation.to_polynomial()
    if all(hasattr(poly, a) for a in ("w", "d", "kappa", "c")):
        w, d = np.asarray(poly.w, dtype=float), np.asarray(poly.d, dtype=float)
        kappa, c = np.asarray(poly.kappa, dtype=float), np.asarray(poly.c, dtype=float)
        g = kappa * (np.sum(z**2, axis=-1) - c)
        own = 4.0 * (g[:, None, None] * np.eye(2) + 2.0 * kappa[:, None, None]
                     * z[:, :, None] * z[:, None, :])
        if n <= _EXACT_MAX_N:
            a = _polynomial_blocks(w, d, z)
            h = -a
            idx = np.arange(n)
            h[idx, idx] = a.sum(axis=1) + own
            return _spectral_radius(h.transpose(0, 2, 1, 3).reshape(2 * n, 2 * n))
        bound = 0.0
        for k in range(0, n, 256):  # Gershgorin, a block of rows at a time
            zij = z[k:k + 256, None, :] - z[None, :, :]
            a = _polynomial_blocks(w[k:k + 256], d[k:k + 256], zij)
            norms = np.linalg.norm(a, ord=2, axis=(-2, -1)).sum(axis=1)
            own_k = np.linalg.norm(own[k:k + 256], ord=2, axis=(-2, -1))
            bound = max(bound, float(np.max(2.0 * norms + own_k)))
        return bound
    if hasattr(formation, "fn") and n <= 300:
        import jax
        import jax.numpy as jnp

        h = jax.hessian(lambda x: formation.potential(x.reshape(n, 2)))(jnp.asarray(z).ravel())
        return _spectral_radius(np.asarray(h, dtype=float))
    return None


def _gain(controller, name: str) -> float | None:
    v = getattr(controller, name, None)
    if v is None:
        return None
    try:
        return float(np.max(np.abs(np.asarray(v, dtype=float))))
    except (TypeError, ValueError):
        return None


def _second_order(a: float, b: float) -> float:
    """The larger |root| of s^2 + a s + b."""
    return float(np.max(np.abs(np.roots([1.0, a, b]))))


def closed_loop_rate(controller, mu: float) -> float:
    """The fastest rate [1/s] of the closed loop whose potential's Hessian has spectral
    radius ``mu``, from the controller's gains.

    - feedback linearization (28) and the adaptive controller (gains ``k1``, ``k2``): the
      error obeys e'' + k1 e' + k2 e = 0 and z' = e' - f(z), so the rates are the roots of
      s^2 + k1 s + k2 and the gradient flow's mu;
    - the PD controller on the gradient (``k_p``, ``k_d``): z'' = -k_p f - k_d z', the roots
      of s^2 + k_d s + k_p mu;
    - the kinematic controller (``k_f``, ``k_v``, ``k_w``, ``k_i``): z' = -k_f f, k_f mu, and
      its inner loops' k_v, k_w and sqrt(k_i);
    - the sliding-mode controller (``lam``, ``k_s``): mu, lam and k_s.
    Any other controller: mu.
    """
    g = {k: _gain(controller, k) for k in ("k1", "k2", "k_p", "k_d", "k_f", "k_v", "k_w",
                                             "k_i", "lam", "k_s")}
    if g["k_p"] is not None and g["k_d"] is not None:
        return _second_order(g["k_d"], g["k_p"] * mu)
    if g["k_f"] is not None:
        inner = [x for x in (g["k_v"], g["k_w"]) if x is not None]
        inner += [np.sqrt(g["k_i"])] if g["k_i"] else []
        return float(max([g["k_f"] * mu, *inner]))
    rates = [mu]
    if g["k1"] is not None and g["k2"] is not None:
        rates.append(_second_order(g["k1"], g["k2"]))
    rates += [x for x in (g["lam"], g["k_s"]) if x is not None]
    return float(max(rates))


def run_stiffness(system, plant: np.ndarray, potential: np.ndarray, L: np.ndarray,
                  target_points=None, samples: int = 8) -> float | None:
    """The closed loop's fastest rate [1/s] over the run: :func:`closed_loop_rate` of the
    potential's Hessian (:func:`potential_stiffness`) at the start, at up to ``samples``
    records along the run before its potential first exceeded its starting value (later
    records are the numerical blow-up, not the system), and at the target formation.

    Returns
    -------
    float or None
        None when the potential's Hessian cannot be computed (a potential of another kind).
    """
    from phalanx.controllers.base import innermost

    formation, controller = system.formation, innermost(system.controller)
    z = lookahead_points(plant, L)
    pot = np.asarray(potential, dtype=float)
    ok = np.isfinite(pot) & np.all(np.isfinite(z), axis=(1, 2))
    bad = np.nonzero(~ok | (pot > pot[0] * (1 + 1e-9) + 1e-12))[0]
    last = bad[0] if len(bad) else len(pot)
    picks = sorted({0, *np.linspace(0, max(last - 1, 0), samples).astype(int).tolist()})
    states = [z[k] for k in picks if ok[k]]
    if target_points is not None:
        states.append(np.asarray(target_points, dtype=float) - np.mean(target_points, axis=0)
                      + z[0].mean(axis=0))
    mus = []
    for zk in states:
        mu = potential_stiffness(formation, zk)
        if mu is None:
            return None
        mus.append(mu)
    return closed_loop_rate(controller, max(mus)) if mus else None


def _nice_divisions(needed: float) -> int:
    """The smallest 'nice' count (1, 2, 4, 5, 10, 20, 25, ...) of at least ``needed``."""
    for k in _NICE:
        if k >= needed:
            return k
    return int(np.ceil(needed))


def _too_stiff(rate: float, needed: float) -> str:
    return (
        f"the scenario is too stiff to simulate: its closed loop's fastest rate is "
        f"{rate:.3g} 1/s (the potential's curvature times the gains), which needs a step of "
        f"{needed:.2g} s, below the {MIN_ADVISED_STEP:g} s this advice goes to: make it less "
        "stiff with lower controller gains, a lower formation.global_weight or a smaller "
        'formation.radius, a sparser potential (formation.graph = "knn"), or a smaller '
        "initial spread (robots.random x, y or the poses closer together)"
    )


def divergence_advice(cause: str, loop: str, dt: float, substeps: int,
                      rate: float | None = None) -> str:
    """What to try after a divergence.

    With the closed loop's fastest rate ``rate`` (:func:`run_stiffness`), the advice is
    computed: RK4 (the continuous loop) is stable for |h lambda| <= 2.785 on the real
    axis, so a step h = ``ADVICE_MARGIN`` * 2.785 / rate is advised (as substeps, and as
    dt); the sampled loop's period likewise against |dt lambda| <= 2. A step below
    :data:`MIN_ADVISED_STEP` is not advised: the scenario is called too stiff and the
    settings that make it so are named. When the step is within the limit already, the
    divergence is not a step-size one and the advice says so. Without ``rate``: a fixed
    rule (a step five times shorter).

    Parameters
    ----------
    cause : str
        The divergence's cause (``non-finite state``, ``state out of bound``).
    loop : str
        ``continuous`` or ``sampled``.
    dt : float
        The step (control period) [s].
    substeps : int
        RK4 sub-steps per step.
    rate : float or None
        The closed loop's fastest rate [1/s].

    Returns
    -------
    str
    """
    if rate is None or not np.isfinite(rate) or rate <= 0:
        if loop == "sampled":
            return (
                f"the sampled loop at a control period of {dt:g} s ({1 / dt:g} Hz) is too slow "
                f"for these robot parameters and gains: try dt = {dt / 5:g} s ({5 / dt:g} Hz), "
                "actuator limits, lower gains, or the continuous loop (with the paper's robots "
                "100 Hz fails for most starts in [-1, 1]^2 and 200 Hz works)"
            )
        return (
            f"RK4 at a step of {dt / substeps:g} s is unstable for this start: try dt = "
            f"{dt / 5:g} s or substeps = {substeps * 5}, starts closer together (the potential "
            "is quartic), or actuator limits"
        )
    if loop == "sampled":
        limit = ADVICE_MARGIN * HOLD_LIMIT / rate
        if dt <= limit:
            return (
                f"the control period dt = {dt:g} s is within the hold's limit for the closed "
                f"loop's fastest rate {rate:.3g} 1/s (dt lambda = {dt * rate:.2g} <= "
                f"{HOLD_LIMIT:g}): the divergence is not the period's; try lower gains, "
                "actuator limits, starts closer together, or the continuous loop"
            )
        if limit < MIN_ADVISED_STEP:
            return _too_stiff(rate, limit)
        k = _nice_divisions(dt / limit)
        return (
            f"the sampled loop at a control period of {dt:g} s is too slow for the closed "
            f"loop's fastest rate {rate:.3g} 1/s (dt lambda = {dt * rate:.2g}, stable below "
            f"{HOLD_LIMIT:g}): try dt = {dt / k:.6g} s ({k / dt:.6g} Hz), or the continuous loop"
        )
    h = dt / substeps
    limit = ADVICE_MARGIN * RK4_REAL_LIMIT / rate
    if h <= limit:
        return (
            f"RK4 at a step of {h:g} s is within its stability limit for the closed loop's "
            f"fastest rate {rate:.3g} 1/s (h lambda = {h * rate:.2g} <= {RK4_REAL_LIMIT}): "
            "the divergence is not the step's; try lower gains, actuator limits, or starts "
            "closer together (the potential is quartic)"
        )
    if limit < MIN_ADVISED_STEP:
        return _too_stiff(rate, limit)
    k = _nice_divisions(h / limit)
    subs = substeps * k
    alt = f" or dt = {dt / k:.6g} s" if subs > MAX_SUBSTEPS or substeps == 1 else ""
    if subs > MAX_SUBSTEPS:
        return (
            f"RK4 at a step of {h:g} s is unstable: the closed loop's fastest rate is "
            f"{rate:.3g} 1/s (h lambda = {h * rate:.2g}, stable below {RK4_REAL_LIMIT}): try"
            f"{alt}"
        )
    return (
        f"RK4 at a step of {h:g} s is unstable: the closed loop's fastest rate is {rate:.3g} "
        f"1/s (h lambda = {h * rate:.2g}, stable below {RK4_REAL_LIMIT}): try substeps = "
        f"{subs} (a step of {h / k:.6g} s){alt}"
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
    system=None,
    target_points=None,
    scene=None,
    preset=None,
    cstate=None,
    schedule=None,
    end_s: float | None = None,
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
    system : phalanx.sim.System or None
        The run's system: with it the advice after a divergence is computed from the closed
        loop's stiffness (:func:`run_stiffness`); None: a fixed rule.
    target_points : ndarray or None
        The formation's target points (N, 2) [m], where the stiffness is also evaluated.
    scene : phalanx.model.scene.Scene or None
        The run's bodies, obstacles and arena: with it the safety keys are added
        (:func:`safety_metrics`); None: they are left out.
    preset : phalanx.model.robots.RobotPreset, sequence of them, or None
        The robots' preset, or one per robot, for the wheel ratios (with ``scene``).
    cstate : object or None
        The controller state at the end, for ``safety_infeasible_steps`` (with ``scene``).
    schedule : sequence or None
        For a formation whose target changes in time: ``(start [s], pairs)`` of every
        segment in time order (``start_times()`` and ``segment_pairs()`` of a
        :class:`~phalanx.model.schedule.ScheduledFormation`); adds ``segments`` and makes
        the run's shape keys the last segment's (module docstring). None: one target.
    end_s : float or None
        The end of the run [s], the last segment's ``end_s`` (default: the last record's
        time).

    Returns
    -------
    dict
    """
    from phalanx.sim.types import STATUS_NAMES, STATUS_OK

    z = lookahead_points(plant, L)
    err = shape_error_series(z, pairs)
    largest = float(np.max(target_lengths(pairs))) if len(pairs[2]) else 1.0
    dt_rec = np.diff(t)
    usq = np.sum(u**2, axis=(1, 2))
    effort = float(np.sum(0.5 * (usq[1:] + usq[:-1]) * dt_rec)) if len(t) > 1 else 0.0
    m = {
        "final_potential": float(potential[-1]),
        "shape_error": float(err[-1]),
        "settling_time_s": settling_time(t, err, SETTLING_FRACTION * largest),
        "settling_threshold_m": SETTLING_FRACTION * largest,
        "min_distance": None,
        "peak_force": float(np.max(np.abs(u[..., 0]))),
        "peak_torque": float(np.max(np.abs(u[..., 1]))),
        "control_effort": effort,
        "centroid_drift": float(np.linalg.norm(z[-1].mean(0) - z[0].mean(0))),
    }
    if schedule is not None and len(schedule) > 1:
        segs = segment_metrics(t, z, schedule, float(t[-1]) if end_s is None else end_s)
        last = segs[-1]
        m["segments"] = segs
        m["shape_error"] = float("nan") if last["shape_error"] is None else last["shape_error"]
        m["settling_threshold_m"] = last["settling_threshold_m"]
        m["settling_time_s"] = (None if last["settling_time_s"] is None
                                else last["start_s"] + last["settling_time_s"])
    if scene is not None:
        m.update(safety_metrics(plant, u, scene, preset, cstate))
    else:
        m["min_distance"] = min_robot_distance(plant)
    m["duration_s"] = float(t[-1])
    m["diverged"] = bool(status != STATUS_OK)
    if status != STATUS_OK:
        cause = STATUS_NAMES[int(status)]
        rate = None
        if system is not None:
            try:
                rate = run_stiffness(system, plant, potential, L, target_points)
            except Exception:  # noqa: BLE001 - the fixed rule instead
                rate = None
        m["divergence"] = {
            "time_s": float(t_fail),
            "robot": int(robot_fail) + 1,
            "cause": cause,
            "advice": divergence_advice(cause, loop, dt, substeps, rate=rate),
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
