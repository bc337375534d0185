"""Identification of a robot's mass m and inertia J from recorded velocities and inputs,
and of its wheel speed limit where the data show saturation.

The model is the dynamics (9) of the paper, per robot i:

    m v' = F,        J omega' = tau,

integrated over each interval [t_k, t_{k+1}] of the records, of length h_k, under the input
held over it (a sampled loop, a bag's commands; ``held``) or varying linearly across it (a
continuous loop; ``trapezoid``):

    v_{k+1} - v_k = (1/m) I_k,      I_k = h_k F_k   (held)   or   h_k (F_k + F_{k+1}) / 2,

and the same for omega with tau and 1/J. Each is a linear least-squares problem without
intercept for theta = 1/m (1/J): theta = sum(I y) / sum(I^2), y_k the velocity change. With
the residual variance s^2 = sum (y - theta I)^2 / (K - 1), the standard error is
se = s / sqrt(sum I^2) and the confidence interval at level c is theta +- t_{K-1}((1 + c)/2)
se (Student's t); m = 1/theta and its interval the inverted endpoints (1/theta is monotonic
on theta > 0). Noise on the measured velocities enters y only, so the estimate is unbiased
(noise on the inputs would bias it towards zero: errors in variables). Samples whose
inputs carry no information (|I| below 1e-9 of the largest) are left out, and so are, when
saturation shows (below), the intervals with a wheel above 90 % of the limit at either end:
there the motors' speed-torque envelope, not (9) under the recorded input, sets the
acceleration (in a simulated TurtleBot3 Burger run the model holds to round-off below 95 %
of the limit and not above it).

Wheel speeds (with the preset's wheel radius R and track W): ``w_R, w_L = (v +- omega W /
2) / R``. A first fit on the intervals with both wheels below 90 % of the largest |w| seen
predicts each interval's end speeds under (9); an interval shows saturation when it starts
within 1 % of that largest |w| and ends more than 1e-4 of it short of the prediction (the
motors gave less than the input asked; a wheel held at a speed by the controller's own
limit follows (9) and does not count). With at least 2 % of the intervals saturated, the
limit estimate is that largest |w| [rad/s], and the intervals touching 90 % of it are left
out of the fit.

Noisy velocities: the first fit's residuals give the wheel-speed noise s (a velocity change
carries two samples' noise: s_v = RMS residual / sqrt 2, s = hypot(s_v, W s_omega / 2) / R).
Where 6 s exceeds the 1 % band, one interval's shortfall is hidden in the noise and the
largest |w| seen lies a few s above the limit: the band is then the 6 s below the largest
|w|, saturation shows when the faster wheel's mean shortfall over the band's intervals has a
t statistic above 4 (at least 10 intervals), the band's share of the intervals is reported
as at the limit, and the limit estimate is the median |w| of the band.

The identified values are written as a scenario file (:func:`write_preset`) whose
``[robots]`` table has the base preset (its wheel geometry and limits) and the fitted
``m`` and ``J``: what scenarios use (``examples/robots/*.toml`` are written the same way).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from phalanx.errors import PhalanxError

SATURATION_SHARE = 0.02
SATURATION_BAND = 0.01
EXCLUDE_BAND = 0.1
SHORTFALL = 1e-4
NOISE_BAND = 6.0
SHORTFALL_T = 4.0
MAX_RESIDUAL = 0.8


class IdentifyError(PhalanxError, ValueError):
    """Data that cannot identify m and J: one line saying what is missing and the fix."""


@dataclass
class Fit:
    """One parameter: value, confidence interval (low, high) at ``level``, samples used,
    and the relative residual (RMS residual over RMS velocity change)."""

    value: float
    low: float
    high: float
    level: float
    samples: int
    residual: float


@dataclass
class Identified:
    """The fit of a swarm's records: ``m``, ``J`` (pooled over the robots),
    ``m_robot``, ``J_robot`` (one :class:`Fit` per robot), ``max_wheel_speed`` [rad/s] (None:
    no saturation seen), ``wheel_samples_at_limit`` (share of samples), ``preset`` (the base
    preset's name), ``source``."""

    m: Fit
    J: Fit
    m_robot: list[Fit]
    J_robot: list[Fit]
    max_wheel_speed: float | None
    wheel_samples_at_limit: float
    preset: str
    source: str


def _inverse_fit(x: np.ndarray, y: np.ndarray, level: float) -> Fit:
    """Fit y = theta x (least squares, no intercept; x the integrated input I) and return
    1/theta with its interval."""
    from scipy.stats import t as student

    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    big = np.max(np.abs(x)) if x.size else 0.0
    use = np.abs(x) > 1e-9 * big
    x, y = x[use], y[use]
    K = x.size
    if K < 3 or big == 0:
        return Fit(math.nan, math.nan, math.nan, level, int(K), math.nan)
    sxx = float(x @ x)
    theta = float(x @ y) / sxx
    r = y - theta * x
    s2 = float(r @ r) / (K - 1)
    se = math.sqrt(s2 / sxx)
    c = float(student.ppf(0.5 * (1.0 + level), K - 1)) * se
    lo_t, hi_t = theta - c, theta + c
    value = 1.0 / theta if theta > 0 else math.nan
    low = 1.0 / hi_t if hi_t > 0 else math.nan
    high = 1.0 / lo_t if lo_t > 0 else math.inf
    rms_y = math.sqrt(float(y @ y) / K)
    return Fit(value, low, high, level, int(K), math.sqrt(float(r @ r) / K) / rms_y
               if rms_y > 0 else math.nan)


def _rms(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return math.sqrt(float(np.mean(x * x))) if x.size else 0.0


def wheel_speeds(v: np.ndarray, w: np.ndarray, R: float, W: float) -> tuple[np.ndarray,
                                                                              np.ndarray]:
    """(w_R, w_L) [rad/s] of speeds v [m/s] and turn rates w [rad/s]."""
    return (v + 0.5 * W * w) / R, (v - 0.5 * W * w) / R


def identify(t, v, omega, u, *, preset: str = "paper", integration: str = "held",
             level: float = 0.95, source: str = "") -> Identified:
    """Fit m and J of (9) to records, and find the wheel speed limit if it shows.

    Parameters
    ----------
    t : array (R,)
        Record times [s], increasing.
    v, omega : arrays (R, N)
        Measured speeds [m/s] and turn rates [rad/s].
    u : array (R, N, 2)
        Inputs (F [N], tau [N m]) at the records (held over the interval that follows, or
        linear across it; see ``integration``).
    preset : str
        The robot preset the robots are (for the wheel geometry and the file written).
    integration : str
        ``"held"`` or ``"trapezoid"`` (module docstring).
    level : float
        Confidence level of the intervals, in (0, 1).
    source : str
        Where the data came from (for the file written).

    Returns
    -------
    Identified
    """
    from phalanx.model.robots import PRESETS

    if integration not in ("held", "trapezoid"):
        raise ValueError(f"integration={integration!r}: use held or trapezoid")
    if not 0 < level < 1:
        raise IdentifyError(f"--level {level}: give a confidence level between 0 and 1")
    if preset not in PRESETS:
        raise IdentifyError(f"--preset {preset}: use one of {', '.join(PRESETS)}")
    t = np.asarray(t, float)
    v, omega, u = (np.asarray(a, float) for a in (v, omega, u))
    if t.size < 4:
        raise IdentifyError(f"{source or 'data'}: {t.size} records: the fit needs at least 4")
    h = np.diff(t)[:, None]
    if integration == "held":
        IF, IT = h * u[:-1, :, 0], h * u[:-1, :, 1]
    else:
        IF = h * 0.5 * (u[:-1, :, 0] + u[1:, :, 0])
        IT = h * 0.5 * (u[:-1, :, 1] + u[1:, :, 1])
    dv, dw = np.diff(v, axis=0), np.diff(omega, axis=0)
    if not np.any(np.abs(u[..., 0]) > 0) or not np.any(np.abs(u[..., 1]) > 0):
        raise IdentifyError(f"{source or 'data'}: the inputs F or tau are zero throughout: "
                            "m and J can only be seen under a force and a torque")
    p = PRESETS[preset]
    keep = np.ones(dv.shape, bool)
    w_max = None
    share = 0.0
    if p.wheel_radius and p.track:
        R, W = p.wheel_radius, p.track
        wR, wL = wheel_speeds(v, omega, R, W)
        top = float(np.max(np.maximum(np.abs(wR), np.abs(wL))))
        wheel = np.maximum(np.abs(wR), np.abs(wL))
        # a first model from the intervals well below the top speed
        low = (wheel[:-1] < (1 - EXCLUDE_BAND) * top) & (wheel[1:] < (1 - EXCLUDE_BAND) * top)
        if np.sum(low) < 10:
            low = np.ones_like(low)
        rough_m = _inverse_fit(IF[low], dv[low], level).value
        rough_J = _inverse_fit(IT[low], dw[low], level).value
        if top > 0 and math.isfinite(rough_m) and math.isfinite(rough_J):
            # the wheel speeds (9) predicts at the end of each interval, against the measured
            pv, pw = v[:-1] + IF / rough_m, omega[:-1] + IT / rough_J
            pR, pL = wheel_speeds(pv, pw, R, W)
            excess = np.maximum(np.abs(pR) - np.abs(wR[1:]), np.abs(pL) - np.abs(wL[1:]))
            # the wheel-speed noise, from the rough fit's residuals: a velocity change
            # carries the noise of two samples
            sv = _rms(dv[low] - IF[low] / rough_m) / math.sqrt(2.0)
            sw = _rms(dw[low] - IT[low] / rough_J) / math.sqrt(2.0)
            s_wheel = math.hypot(sv, 0.5 * W * sw) / R
            if NOISE_BAND * s_wheel <= SATURATION_BAND * top:  # (nearly) noise-free records
                near = wheel[:-1] >= (1 - SATURATION_BAND) * top
                sat = near & (excess > SHORTFALL * top)
                share = float(np.mean(sat))
            else:
                # the largest speed seen lies a few noise levels above the limit, and one
                # interval's shortfall is hidden in the noise: the faster wheel's mean
                # shortfall over the band must stand out of it (a t statistic)
                near = wheel[:-1] >= top - NOISE_BAND * s_wheel
                fast = np.abs(wR[:-1]) >= np.abs(wL[:-1])
                short = np.where(fast, np.abs(pR) - np.abs(wR[1:]), np.abs(pL) - np.abs(wL[1:]))
                e = short[near]
                t_stat = (float(np.mean(e)) / (float(np.std(e, ddof=1)) / math.sqrt(e.size))
                          if e.size >= 10 and np.std(e) > 0 else 0.0)
                share = float(np.mean(near)) if t_stat > SHORTFALL_T else 0.0
                top = float(np.median(wheel[:-1][near])) if share else top
            if share >= SATURATION_SHARE:
                w_max = top
                # the intervals near the limit follow the motors' envelope, not (9)
                keep = ~((wheel[:-1] >= (1 - EXCLUDE_BAND) * top)
                         | (wheel[1:] >= (1 - EXCLUDE_BAND) * top))
    fm = _inverse_fit(IF[keep], dv[keep], level)
    fJ = _inverse_fit(IT[keep], dw[keep], level)
    n = v.shape[1]
    m_r = [_inverse_fit(IF[:, i][keep[:, i]], dv[:, i][keep[:, i]], level) for i in range(n)]
    J_r = [_inverse_fit(IT[:, i][keep[:, i]], dw[:, i][keep[:, i]], level) for i in range(n)]
    for name, f in (("m", fm), ("J", fJ)):
        if not math.isfinite(f.value):
            raise IdentifyError(f"{source or 'data'}: {name} cannot be fitted ({f.samples} usable "
                                "samples, or a velocity that does not follow the input): "
                                "record a run that accelerates and turns")
        if f.residual > MAX_RESIDUAL:
            raise IdentifyError(
                f"{source or 'data'}: the velocities do not follow the inputs under (9) "
                f"(relative residual {f.residual:.2f} for {name}): the inputs are not those that "
                "reached the robot, they change faster than the records (record every "
                "control period: simulation.record_every = 1), or saturation dominates")
    return Identified(fm, fJ, m_r, J_r, w_max, share, preset, source)


def identify_result(result, *, preset: str | None = None, level: float = 0.95
                    ) -> Identified:
    """:func:`identify` on a result.nc's records (its inputs ``u``, held in a ``sampled``
    loop recorded every step, else trapezoidal); preset: the run's own where None."""
    import json

    ds = result.dataset
    loop = ds.attrs.get("loop", "sampled")
    every = int(ds.attrs.get("record_every", 1))
    integration = "held" if (loop == "sampled" and every == 1) else "trapezoid"
    if preset is None:
        robots = json.loads(ds.attrs.get("scenario", "{}")).get("robots", {})
        p = robots.get("preset") or "paper"
        if isinstance(p, list):
            if len(set(p)) > 1:
                raise IdentifyError("the run mixes robot presets: identify one kind at a time "
                                    "(--preset and a run of one kind)")
            p = p[0]
        preset = p
    return identify(np.asarray(ds["time"]), np.asarray(ds["v"]), np.asarray(ds["omega"]),
                    np.asarray(ds["u"]), preset=preset, integration=integration, level=level,
                    source=str(ds.attrs.get("title", "result")))


def identify_bag(bag, *, preset: str = "turtlebot3_burger", level: float = 0.95,
                 topics=None, robots=None, clock: str = "header") -> Identified:
    """:func:`identify` on a bag: velocities from its Odometry (or poses), inputs from its
    Wrench / WrenchStamped topics (force.x = F, torque.z = tau), on one clock at the
    slowest pose topic's rate, the inputs held."""
    from phalanx.io.bags import read_tracks, resample

    tracks = read_tracks(bag, topics=topics, robots=robots, clock=clock)
    if len(tracks.wrenches) != len(tracks.poses):
        lacking = [k for k in tracks.robots if k not in tracks.wrenches]
        raise IdentifyError(
            f"{bag}: robot {lacking[0]} has no input topic (geometry_msgs/msg/WrenchStamped, "
            "force.x = F, torque.z = tau): m and J need the inputs; record them (the live "
            "controller's output='force'), or leave the robot out (--robots)")
    rs = resample(tracks)
    return identify(rs.t, rs.plant[:, :, 3], rs.plant[:, :, 4], rs.wrenches, preset=preset,
                    level=level, source=str(bag))


def _toml(v) -> str:
    """A TOML value of a JSON-like value (inf and nan as TOML writes them)."""
    import json

    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return json.dumps(v)


def _fmt(x: float) -> str:
    return f"{x:.6g}" if math.isfinite(x) else "inf"


def preset_text(ident: Identified, base: dict | None = None) -> str:
    """The scenario file of :func:`write_preset` as text. base: a scenario's data (dict)
    whose formation, controller and simulation are kept; None: a 1 m hexagon of six robots
    and the kinematic baseline at 20 Hz (as examples/robots/*.toml)."""
    import json

    from phalanx.model.robots import PRESETS

    p = PRESETS[ident.preset]
    m, J = ident.m, ident.J
    pct = int(round(100 * m.level))
    lines = [
        f"# Robot preset identified by 'phalanx identify' from {ident.source or 'records'}:",
        f"# model (9), m v' = F and J omega' = tau, least squares over {m.samples} and "
        f"{J.samples} samples.",
        f"#   m = {_fmt(m.value)} kg, {pct} % interval [{_fmt(m.low)}, {_fmt(m.high)}] "
        f"(preset {ident.preset}: {p.m:g}); relative residual {m.residual:.3g}",
        f"#   J = {_fmt(J.value)} kg m^2, {pct} % interval [{_fmt(J.low)}, {_fmt(J.high)}] "
        f"(preset {ident.preset}: {p.J:.6g}); relative residual {J.residual:.3g}",
    ]
    for i, (a, b) in enumerate(zip(ident.m_robot, ident.J_robot, strict=True)):
        lines.append(f"#   robot {i + 1}: m = {_fmt(a.value)} [{_fmt(a.low)}, {_fmt(a.high)}], "
                     f"J = {_fmt(b.value)} [{_fmt(b.low)}, {_fmt(b.high)}]")
    if ident.max_wheel_speed is not None:
        lines.append(f"#   wheel speed limit seen: {ident.max_wheel_speed:.4g} rad/s "
                     f"({100 * ident.wheel_samples_at_limit:.1f} % of the samples at it; "
                     f"preset: {p.max_wheel_speed or 'none'}); the scenario takes the "
                     "preset's limit: pick the preset nearest to it")
    else:
        lines.append("#   wheel speed limit: no saturation in the data (the preset's is kept)")
    data = dict(base or {})
    robots = dict(data.get("robots") or {})
    count = robots.get("count", 6)
    poses = robots.get("poses")
    if poses is None and robots.get("random") is None:
        poses = [[0.9, -1.2, 0.3], [1.35, 0.6, 2.0], [-1.5, 1.5, -0.8], [-0.75, -0.3, 1.2],
                 [0.15, 1.35, -2.5], [-1.05, -1.35, 0.5]][:count]
        count = len(poses)
    name = data.get("name", "identified")
    lines += [
        f"name = {json.dumps(str(name) + '_identified')}",
        f"description = {json.dumps(f'{ident.preset} with m and J identified from ' + (ident.source or 'records'))}",  # noqa: E501
        "",
        "[robots]",
        f"count = {count}",
        f"preset = {json.dumps(ident.preset)}",
        f"m = {_fmt(m.value)}",
        f"J = {_fmt(J.value)}",
    ]
    if poses is not None:
        lines.append("poses = [")
        lines += [f"    [{a:.6g}, {b:.6g}, {c:.6g}]," for a, b, c in poses]
        lines.append("]")
    else:
        r = robots["random"]
        lines.append("[robots.random]")
        for k, val in r.items():
            lines.append(f"{k} = {_toml(val)}")
    formation = data.get("formation") or {"shape": "hexagon", "radius": 1.0}
    controller = data.get("controller") or {"kind": "kinematic", "limits": ident.preset}
    simulation = data.get("simulation") or {"loop": "sampled", "dt": 0.05, "substeps": 5,
                                            "duration": 40.0}
    actuators = data.get("actuators") or ({"wheels": True} if p.wheel_radius else {})
    for title, table in (("formation", formation), ("controller", controller),
                         ("actuators", actuators), ("simulation", simulation)):
        flat = {k: v for k, v in table.items() if v is not None and not isinstance(v, dict)
                and not (isinstance(v, list) and v and isinstance(v[0], dict))}
        if not flat:
            continue
        lines += ["", f"[{title}]"] + [f"{k} = {_toml(v)}" for k, v in flat.items()]
    return "\n".join(lines) + "\n"


def write_preset(ident: Identified, out: str | Path, base: dict | None = None) -> Path:
    """Write the identified preset as a scenario file (checked: it loads), atomically."""
    import os

    from phalanx.config.scenario import load_scenario

    out = Path(out)
    text = preset_text(ident, base)
    tmp = out.parent / f".{out.name}.phalanx-tmp-{os.getpid()}"
    tmp.write_text(text)
    try:
        load_scenario(tmp)
    except Exception:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, out)
    return out
