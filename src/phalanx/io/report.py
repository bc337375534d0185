"""HTML reports: one self-contained page per run (and one for ``phalanx reproduce``).

A report holds the figures and the animation of a run (embedded as ``data:`` URIs, so
the page is a single file that can be mailed or attached), the metrics table, a line on
the run's scene (body radii, obstacles, arena; drawn in the figures and the animation), the
scenario as run (as TOML, with every default filled in, ready to be saved and rerun),
the versions that made it, and, for the paper's examples, which figure of the paper the
run reproduces and how its numbers compare with the paper's claims: a verdict among
:data:`VERDICTS` (reproduced, borderline, not reproduced) from stated criteria, each a
measured value against a limit with a tolerance band of :data:`CLAIM_TOLERANCE`
(:class:`Criterion`, :func:`compare_with_paper`, :func:`rules_text`).

Everything taken from the scenario or the file system (names, descriptions, notes,
paths) is HTML-escaped. The page has no script and loads nothing from outside.

>>> from phalanx.io.report import write_report
>>> write_report(result, "out/ex1")            # doctest: +SKIP   -> out/ex1/report.html
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import math
import platform
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from phalanx._version import __version__
from phalanx.io.numbers import format_number

#: settings of the animation embedded in reports: a preview, small and quick to make (a
#: report is mailed around, and ``phalanx run`` makes one every time); ``phalanx animate``
#: makes the full animation. At most :data:`REPORT_ANIMATION_MAX_S` seconds long.
REPORT_ANIMATION = {"size": 400, "fps": 8.0, "max_frames": 48}
REPORT_ANIMATION_MAX_S = 6.0
#: fraction of its range within which the potential counts as stabilised
POTENTIAL_SETTLING_FRACTION = 0.01

# key -> (label, unit, meaning); keys not listed are shown as they are
METRIC_INFO = {
    "final_potential": ("final potential F", "m⁴", "F(z) at the end, eq. (3)/(51)"),
    "shape_error": ("final shape error", "m", "RMS over pairs of | |z_i − z_j| − target |"),
    "settling_time_s": ("settling time", "s", "shape error stays below the threshold from then on"),
    "settling_threshold_m": ("settling threshold", "m", "2 % of the largest target distance"),
    "potential_settling_time_s": ("potential stabilised", "s",
                                  "F stays within 1 % of its range above its final value"),
    "min_distance": ("closest approach", "m", "smallest distance between two robot centres"),
    "peak_force": ("peak force", "N", "largest |F| reaching a robot"),
    "peak_torque": ("peak torque", "N m", "largest |τ| reaching a robot"),
    "control_effort": ("control effort", "N² s", "∫ Σ_i ‖u_i‖² dt (N and N m mixed)"),
    "centroid_drift": ("centroid drift", "m", "how far the look-ahead points' centroid moved"),
    "duration_s": ("simulated time", "s", ""),
    "diverged": ("diverged", "", "the run left the finite or bounded state space"),
    "wall_time_s": ("wall time", "s", "simulation including compilation"),
    "hinf_ratio": ("H∞ ratio", "", "left over right side of the H∞ criterion (46)"),
    "collisions": ("contact events", "", "bodies, obstacles or walls starting to overlap "
                   "(checked at the records only)"),
    "min_clearance": ("smallest clearance", "m", "between body surfaces, obstacles and walls "
                      "(negative: overlap)"),
    "peak_wheel_speed_ratio": ("peak wheel speed / limit", "", "largest |wheel speed| over "
                               "the preset's max_wheel_speed"),
    "peak_wheel_torque_ratio": ("peak wheel torque / limit", "", "largest |wheel torque| over "
                                "the preset's max_wheel_torque"),
    "safety_infeasible_steps": ("safety filter infeasible", "steps", "steps in which the "
                                "safety filter could not meet all its constraints"),
}


# --- the paper's claims ---------------------------------------------------------


def potential_settling_time(t: np.ndarray, potential: np.ndarray,
                            fraction: float = POTENTIAL_SETTLING_FRACTION) -> float | None:
    """First time [s] after which F(t) - F_end <= fraction * (max F - F_end): when the
    potential curve (Figs 3b-5b) has flattened out. None when F is not finite at the end."""
    t = np.asarray(t, float)
    f = np.asarray(potential, float)
    if not len(f) or not np.isfinite(f[-1]):
        return None
    f_end = f[-1]
    span = np.nanmax(f) - f_end
    if not span > 0:
        return float(t[0])
    above = np.nonzero(~(f - f_end <= fraction * span))[0]
    if not len(above):
        return float(t[0])
    k = above[-1] + 1
    return float(t[min(k, len(t) - 1)])


#: the outcomes of a claim, best first (a claim's verdict is its worst criterion's)
VERDICTS = ("reproduced", "borderline", "not reproduced")
#: relative band about a criterion's limit within which a measurement is borderline
CLAIM_TOLERANCE = 0.10
#: fraction of the run that must be left after settling for a settled state to be seen
SETTLED_TAIL_FRACTION = 0.10
#: fraction of the run at its end over which end values are averaged (noise)
END_WINDOW_FRACTION = 0.10


@dataclass(frozen=True)
class Criterion:
    """One comparison of a claim: a measured value against a limit, with a tolerance.

    The rule, the same for every criterion: with ``side == "max"`` (the value must not
    exceed the limit) a value below ``limit * (1 - tolerance)`` is *reproduced*, one above
    ``limit * (1 + tolerance)`` (or no value at all: it never happened) *not reproduced*,
    and one within the band between them *borderline*; ``side == "min"`` mirrors it.
    ``measured`` None with ``side == "max"`` is a quantity that never reached what it
    should (e.g. a run that never settles).
    """

    what: str
    measured: float | None
    limit: float
    unit: str = ""
    side: str = "max"
    tolerance: float = CLAIM_TOLERANCE

    @property
    def band(self) -> tuple[float, float]:
        """(low, high) ends of the borderline band."""
        return self.limit * (1 - self.tolerance), self.limit * (1 + self.tolerance)

    @property
    def outcome(self) -> str:
        lo, hi = self.band
        v = self.measured
        if v is None or not math.isfinite(v):
            return "not reproduced"
        if self.side == "max":
            return "reproduced" if v < lo else ("borderline" if v <= hi else "not reproduced")
        return "reproduced" if v > hi else ("borderline" if v >= lo else "not reproduced")

    def rule(self) -> str:
        """The rule in words, e.g. ``reproduced below 18 s, borderline up to 22 s``."""
        lo, hi = (format_number(b, 3) for b in self.band)
        u = f" {self.unit}" if self.unit else ""
        if self.side == "max":
            return f"reproduced below {lo}{u}, borderline up to {hi}{u}"
        return f"reproduced above {hi}{u}, borderline down to {lo}{u}"

    def as_dict(self) -> dict:
        return {
            "what": self.what, "measured": self.measured, "limit": self.limit,
            "unit": self.unit, "side": self.side, "tolerance": self.tolerance,
            "rule": self.rule(), "outcome": self.outcome,
        }


def worst_outcome(outcomes) -> str:
    """The worst of some outcomes of :data:`VERDICTS` (``reproduced`` for none)."""
    return max(outcomes, key=VERDICTS.index, default="reproduced")


@dataclass(frozen=True)
class PaperClaim:
    """One claim of the paper about one of its examples, and how to check it on a run.

    check(ds, metrics) -> (what was measured, in words; the criteria, a list of
    :class:`Criterion`; the preconditions, a list of (what, met) for the setup the claim
    is about, each of which unmet makes the claim *not reproduced*).
    """

    example: str
    figure: str
    section: str
    claim: str
    check: Callable


def _settled_by(t: np.ndarray) -> float:
    """Latest settling time [s] that leaves :data:`SETTLED_TAIL_FRACTION` of a run settled."""
    return float(t[0] + (1 - SETTLED_TAIL_FRACTION) * (t[-1] - t[0]))


def _check_stabilised(limit_s: float):
    def check(ds, metrics):
        t = ds["time"].values
        f = ds["potential"].values
        ts = potential_settling_time(t, f)
        if metrics.get("diverged"):
            return "the run diverged", [], [("the run does not diverge", False)]
        f0, f1 = float(f[0]), float(f[-1])
        crit = [
            Criterion("time after which F stays within 1 % of its range above its final "
                      "value", ts, limit_s, "s"),
            Criterion("the same time, against the run's end less "
                      f"{SETTLED_TAIL_FRACTION:.0%} of it (a settled stretch must be seen)",
                      ts, _settled_by(t), "s"),
            Criterion("final F over initial F", f1 / f0 if f0 > 0 else None, 1e-2),
        ]
        measured = (f"F stabilised at t = {format_number(ts, 3)} s (from "
                    f"{format_number(f0, 3)} to {format_number(f1, 3)} m⁴ at "
                    f"{format_number(float(t[-1]), 3)} s)" if ts is not None
                    else "the potential is not finite at the end")
        return measured, crit, []
    return check


def _check_failure_noise(ds, metrics):
    """Example III: robot 3 stationary from t = 0, 20 dB noise, the others form the hexagon."""
    scen = _scenario_dict(ds)
    snr = (scen.get("sensing") or {}).get("snr_db")
    n = ds.sizes["robot"]
    if n != 6 or metrics.get("diverged"):
        what = "the run diverged" if metrics.get("diverged") else f"{n} robots, not 6"
        return what, [], [("six robots, no divergence", False)]
    t = ds["time"].values
    fail = ds["fail_time"].values
    moved3 = float(np.max(np.hypot(ds["x"].values[:, 2] - ds["x"].values[0, 2],
                                   ds["y"].values[:, 2] - ds["y"].values[0, 2])))
    err = ds["shape_error"].values
    tail = err[int((1 - END_WINDOW_FRACTION) * len(err)):]
    err_tail = float(np.mean(tail)) if len(tail) else float("nan")
    thr = metrics.get("settling_threshold_m") or 0.0
    settled = metrics.get("settling_time_s")
    working = int(np.sum(~(fail <= t[-1])))
    parts = [
        (
            "robot 3 "
            + (f"fails at t = {format_number(float(fail[2]), 3)} s" if np.isfinite(fail[2])
               else "never fails")
            + f" and moves {format_number(moved3, 2)} m"
        ),
        f"{working} working robots",
        f"noise SNR = {format_number(snr)} dB" if snr is not None else "no measurement noise",
        (f"mean shape error over the last {END_WINDOW_FRACTION:.0%} of the run "
         f"{format_number(err_tail, 3)} m (threshold {format_number(thr, 3)} m)"),
        ("the shape error stays below the threshold from "
         f"t = {format_number(settled, 3)} s of {format_number(float(t[-1]), 3)} s"
         if settled is not None else "the shape error never stays below the threshold"),
    ]
    pre = [
        ("robot 3 stationary from t = 0",
         bool(np.isfinite(fail[2]) and fail[2] <= 1e-9 and moved3 < 1e-6)),
        ("five working robots", working == 5),
        ("20 dB measurement noise", snr is not None and abs(snr - 20) < 1e-9),
    ]
    crit = [
        Criterion(f"mean shape error over the last {END_WINDOW_FRACTION:.0%} of the run, "
                  "against the settling threshold", err_tail, thr, "m"),
        Criterion("time after which the shape error stays below the threshold, against the "
                  f"run's end less {SETTLED_TAIL_FRACTION:.0%} of it (a settled stretch must "
                  "be seen)", settled, _settled_by(t), "s"),
    ]
    return "; ".join(parts), crit, pre


PAPER_CLAIMS = {
    "Fig. 3": PaperClaim(
        "Example I",
        "Fig. 3",
        "Sect. 5.1",
        "the potential is stabilised in less than 20 s",
        _check_stabilised(20.0),
    ),
    "Fig. 4": PaperClaim(
        "Example II",
        "Fig. 4",
        "Sect. 5.2",
        "the potential is stabilised within the first 30 s",
        _check_stabilised(30.0),
    ),
    "Fig. 5": PaperClaim(
        "Example III",
        "Fig. 5",
        "Sect. 5.3",
        "with robot 3 stationary and 20 dB measurement noise, the five working "
        "robots form the hexagon around it",
        _check_failure_noise,
    ),
}
_NAME_TO_FIGURE = {"example1": "Fig. 3", "example2": "Fig. 4", "example3": "Fig. 5"}


def paper_claim_for(scenario: dict) -> PaperClaim | None:
    """The paper's claim a scenario reproduces: from its ``paper_figure`` ("Fig. 3",
    "Figs. 4a, b", ...) or, failing that, its name (example1 ... example3)."""
    fig = scenario.get("paper_figure") or ""
    m = re.search(r"(\d+)", str(fig))
    if m and f"Fig. {m.group(1)}" in PAPER_CLAIMS:
        return PAPER_CLAIMS[f"Fig. {m.group(1)}"]
    key = _NAME_TO_FIGURE.get(str(scenario.get("name", "")).lower())
    return PAPER_CLAIMS.get(key) if key else None


def compare_with_paper(run) -> dict | None:
    """For a run of one of the paper's examples, how it compares with the paper's claim.

    Returns None for other runs, else a dict: ``example``, ``figure``, ``section``,
    ``claim``; ``measured`` (in words); ``verdict``: ``reproduced``, ``borderline`` or
    ``not reproduced`` (the worst outcome of the criteria, *not reproduced* when a
    precondition is unmet), or None when the claim could not be checked;
    ``reproduced``: True for *reproduced*, False otherwise, None when not checked;
    ``criteria``: per criterion what is compared, the measured value, the limit, the
    tolerance, the rule in words and its outcome (:meth:`Criterion.as_dict`);
    ``preconditions``: [{"what", "met"}].
    """
    ds, metrics = _ds_metrics(run)
    claim = paper_claim_for(_scenario_dict(ds))
    if claim is None:
        return None
    try:
        measured, criteria, pre = claim.check(ds, metrics)
        outcomes = [c.outcome for c in criteria]
        if not all(met for _, met in pre):
            outcomes.append("not reproduced")
        verdict = worst_outcome(outcomes)
    except Exception as e:  # noqa: BLE001 - a claim that cannot be checked is reported, not fatal
        measured, criteria, pre = f"could not be checked ({e.__class__.__name__}: {e})", [], []
        verdict = None
    return {
        "example": claim.example,
        "figure": claim.figure,
        "section": claim.section,
        "claim": claim.claim,
        "measured": measured,
        "verdict": verdict,
        "reproduced": None if verdict is None else verdict == "reproduced",
        "criteria": [c.as_dict() for c in criteria],
        "preconditions": [{"what": w, "met": bool(m)} for w, m in pre],
    }


# --- helpers --------------------------------------------------------------------


def _ds_metrics(run):
    from phalanx.io.plotting import as_dataset

    ds = as_dataset(run)
    # a Result carries its metrics; a Dataset has them as JSON in its attributes (and an
    # xarray attribute lookup would give that string for ds.metrics)
    metrics = (
        run.metrics if (ds is not run and isinstance(getattr(run, "metrics", None), dict)) else None
    )
    if metrics is None:
        metrics = json.loads(ds.attrs.get("metrics", "{}"))
    return ds, metrics


def _scenario_dict(ds) -> dict:
    try:
        return json.loads(ds.attrs.get("scenario", "{}"))
    except ValueError:
        return {}


def esc(value) -> str:
    """HTML-escape anything (quotes included)."""
    return html.escape(str(value), quote=True)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v if x is not None) + "]"
    if isinstance(v, dict):
        return (
            "{"
            + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items() if x is not None)
            + "}"
        )
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def scenario_toml(scenario: dict) -> str:
    """A scenario (dict, as stored in a result) as a TOML file that loads back to the same
    scenario (``None`` values, TOML having none, are left out: they are the defaults)."""
    lines: list[str] = []

    def table(d: dict, prefix: str):
        scalars = {
            k: v
            for k, v in d.items()
            if v is not None
            and not isinstance(v, dict)
            and not (isinstance(v, list) and v and all(isinstance(x, dict) for x in v))
        }
        for k, v in scalars.items():
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in d.items():
            name = f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k)
            if isinstance(v, dict):
                lines.append("")
                lines.append(f"[{name}]")
                table(v, name)
            elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
                for x in v:
                    lines.append("")
                    lines.append(f"[[{name}]]")
                    table(x, name)

    table(scenario, "")
    return "\n".join(lines).strip() + "\n"


def _fmt(v) -> str:
    """A value of a report's tables: numbers by :func:`phalanx.io.results.format_number`."""
    if v is None:
        return "—"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (float, np.floating)) and not math.isfinite(float(v)):
        return "—"
    return format_number(v)


def _data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


_MIME = {"png": "image/png", "svg": "image/svg+xml", "gif": "image/gif", "jpg": "image/jpeg"}


def _image(data: bytes, mime: str, alt: str, cls: str = "fig") -> str:
    return f'<img class="{cls}" src="{_data_uri(data, mime)}" alt="{esc(alt)}">'


def _png_bytes(fig) -> bytes:
    import io

    import matplotlib.pyplot as plt

    from phalanx.io.plotting import style

    buf = io.BytesIO()
    with style():
        fig.savefig(
            buf, format="png", bbox_inches=None if fig.get_layout_engine() else "tight", dpi=110
        )
    plt.close(fig)
    return buf.getvalue()


def _figure_images(ds, figures) -> list[tuple[str, bytes, str, str]]:
    """(name, bytes, mime, caption) of every figure: from files when given (png, svg), else
    drawn now (also for pdf files, which a page cannot show inline)."""
    from phalanx.io.plotting import FIGURES

    if figures is None or any(
        Path(p).suffix.lstrip(".").lower() not in _MIME for p in figures.values()
    ):
        out = []
        for name, (fn, caption) in FIGURES.items():
            fig = fn(ds)
            if fig is not None:
                out.append((name, _png_bytes(fig), "image/png", caption))
        return out
    return [
        (
            name,
            Path(p).read_bytes(),
            _MIME[Path(p).suffix.lstrip(".").lower()],
            FIGURES.get(name, (None, name))[1],
        )
        for name, p in figures.items()
    ]


CSS = (
    "\n"
    'body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;max-width:1100px;'
    "margin:2em auto;\n"
    "padding:0 1em;color:#1d1d1f;line-height:1.45}\n"
    "h1{font-size:1.6em;margin-bottom:.2em}"
    "h2{font-size:1.25em;margin-top:1.8em;border-bottom:1px solid #ddd}\n"
    "h3{font-size:1.05em}\n"
    "table{border-collapse:collapse;margin:.6em 0}"
    "td,th{border:1px solid #ccc;padding:.25em .6em;vertical-align:top}\n"
    "th{background:#f3f3f5;text-align:left}td.num{text-align:right;font-variant-numeric:tabular-nums}\n"
    ".ok{color:#0a7a2f;font-weight:600}.bad{color:#b00020;font-weight:600}.na{color:#666}"
    ".mid{color:#9a5b00;font-weight:600}\n"
    "figure{display:inline-block;margin:.6em;vertical-align:top;max-width:520px}\n"
    "figure img{max-width:100%;height:auto;border:1px solid #eee}\n"
    "figcaption{font-size:.85em;color:#444}\n"
    "pre{background:#f6f8fa;padding:.8em;overflow-x:auto;font-size:.85em;border-radius:4px}\n"
    ".muted{color:#666;font-size:.9em}"
    ".warn{background:#fff4e5;border-left:4px solid #f0a020;padding:.5em 1em}\n"
)


def _verdict(verdict) -> str:
    """A verdict of :data:`VERDICTS` (or True/False of older results) as coloured HTML."""
    verdict = {True: "reproduced", False: "not reproduced"}.get(verdict, verdict)
    if verdict == "reproduced":
        return '<span class="ok">✓ reproduced</span>'
    if verdict == "borderline":
        return '<span class="mid">~ borderline</span>'
    if verdict == "not reproduced":
        return '<span class="bad">✗ not reproduced</span>'
    return '<span class="na">not judged</span>'


def rules_text() -> str:
    """The verdict rules in words (the same in reports and ``summary.md``)."""
    lo, hi = 1 - CLAIM_TOLERANCE, 1 + CLAIM_TOLERANCE
    return (
        "Each claim is checked by criteria, each a measured value against a limit: a value "
        f"on the claim's side of the limit by more than {CLAIM_TOLERANCE:.0%} of it "
        f"(below {lo:g} × limit for an upper limit) is reproduced, one within "
        f"±{CLAIM_TOLERANCE:.0%} of the limit borderline, one beyond {hi:g} × limit (or a "
        "quantity that never settles) not reproduced; a settled state must last the "
        f"final {SETTLED_TAIL_FRACTION:.0%} of the run to be seen. A claim's verdict is "
        "its worst criterion's, and not reproduced when the run's setup is not the "
        "paper's (preconditions)."
    )


def _criteria_html(cmp: dict) -> str:
    rows = [
        f"<tr><td>{esc(c['what'])}</td>"
        f"<td class='num'>{esc(_fmt(c['measured']))}{' ' + esc(c['unit']) if c['unit'] else ''}"
        f"</td><td class='num'>{esc(_fmt(c['limit']))}"
        f"{' ' + esc(c['unit']) if c['unit'] else ''}</td>"
        f"<td>{esc(c['rule'])}</td><td>{_verdict(c['outcome'])}</td></tr>"
        for c in cmp.get("criteria", [])
    ]
    rows += [
        f"<tr><td>precondition: {esc(p['what'])}</td><td colspan='3'>the paper's setup</td>"
        + ("<td><span class='ok'>✓ met</span></td></tr>" if p["met"] else
           "<td><span class='bad'>✗ not met: not reproduced</span></td></tr>")
        for p in cmp.get("preconditions", [])
    ]
    if not rows:
        return ""
    return (
        "<table><tr><th>what is compared</th><th>measured</th><th>limit</th>"
        "<th>rule</th><th>outcome</th></tr>" + "".join(rows) + "</table>"
        f"<p class='muted'>{esc(rules_text())}</p>"
    )


def _claim_html(cmp: dict | None) -> str:
    if not cmp:
        return ""
    return (
        f"<p>This run reproduces <b>{esc(cmp['figure'])}</b> of the paper "
        f"({esc(cmp['example'])}, {esc(cmp['section'])}).</p>"
        "<table><tr><th>the paper claims</th><th>this run</th><th>verdict</th></tr>"
        f"<tr><td>{esc(cmp['claim'])}</td><td>{esc(cmp['measured'])}</td>"
        f"<td>{_verdict(cmp.get('verdict', cmp.get('reproduced')))}</td></tr></table>"
        + _criteria_html(cmp)
    )


def _metrics_html(metrics: dict, ds) -> str:
    rows = []
    m = dict(metrics)
    if "potential_settling_time_s" not in m:
        m["potential_settling_time_s"] = potential_settling_time(
            ds["time"].values, ds["potential"].values
        )
    for k, v in m.items():
        if isinstance(v, dict):
            continue
        label, unit, meaning = METRIC_INFO.get(k, (k, "", ""))
        rows.append(
            f"<tr><td>{esc(label)}</td><td class='num'>{esc(_fmt(v))}</td><td>{esc(unit)}</td>"
            f"<td><code>{esc(k)}</code></td><td>{esc(meaning)}</td></tr>"
        )
    out = (
        "<table><tr><th>metric</th><th>value</th><th>unit</th><th>key</th><th>meaning</th></tr>"
        + "".join(rows)
        + "</table>"
    )
    d = metrics.get("divergence")
    if isinstance(d, dict):
        out = (
            f"<p class='warn'>The run <b>diverged</b> at t = {esc(_fmt(d.get('time_s')))} s, "
            f"robot {esc(d.get('robot'))} ({esc(d.get('cause'))}): {esc(d.get('advice'))}. "
            "Everything below is up to the divergence.</p>"
        ) + out
    return out


def _scene_html(ds) -> str:
    """One line on the run's scene (body radii, obstacles, arena); empty without one."""
    from phalanx.io.plotting import scene_of

    scene = scene_of(ds)
    if scene is None:
        return ""
    rho = np.asarray(scene.radius, float)
    if len(rho) and float(rho.min()) == float(rho.max()):
        bodies = f"discs of radius {_fmt(float(rho[0]))} m"
    elif len(rho):
        bodies = f"discs of radius {_fmt(float(rho.min()))} to {_fmt(float(rho.max()))} m"
    else:
        bodies = "none"
    parts = [f"bodies: {bodies} about the wheel-axle centres",
             f"obstacles: {len(scene.circles)} discs, {len(scene.polygons)} polygons"]
    if scene.arena is not None:
        x0, x1, y0, y1 = (_fmt(float(v)) for v in scene.arena)
        parts.append(f"arena: x in [{x0}, {x1}] m, y in [{y0}, {y1}] m")
    else:
        parts.append("no arena")
    return f"<p class='muted'>Scene: {esc('; '.join(parts))}.</p>"


def metrics_table(run) -> str:
    """The metrics of a run as the HTML table of its report (rounded numbers, units and
    meanings), e.g. for a notebook.

    Parameters
    ----------
    run : Result, xarray.Dataset or path
        The run.

    Returns
    -------
    str
        An HTML fragment.
    """
    ds, metrics = _ds_metrics(run)
    return _metrics_html(metrics, ds)


def _provenance_html(ds, source: str | None) -> str:
    import jax

    rows = [
        (
            "result written by",
            (
                f"phalanx {ds.attrs.get('phalanx_version', '?')} "
                f"(result format {ds.attrs.get('format_version', '?')})"
            ),
        ),
        ("report written by", f"phalanx {__version__}"),
        (
            "JAX / NumPy / Python",
            f"{jax.__version__} / {np.__version__} / {platform.python_version()}",
        ),
        ("machine", f"{platform.system()} {platform.machine()}"),
        (
            "loop, step",
            (
                f"{ds.attrs.get('loop', '?')}, dt = {ds.attrs.get('dt', '?')} s, "
                f"{ds.attrs.get('substeps', '?')} RK4 sub-steps"
            ),
        ),
        ("written", _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")),
    ]
    if source:
        rows.insert(0, ("scenario file", source))
    return (
        "<table>"
        + "".join(f"<tr><th>{esc(a)}</th><td>{esc(b)}</td></tr>" for a, b in rows)
        + "</table>"
    )


def _run_section(run, *, figures=None, animation=True, source=None, level: int = 2) -> str:
    """The HTML of one run: claim, metrics, animation, figures, scenario, versions."""
    ds, metrics = _ds_metrics(run)
    scen = _scenario_dict(ds)
    h = f"h{level}"
    parts = []
    if scen.get("description"):
        parts.append(f"<p>{esc(scen['description'])}</p>")
    parts.append(_claim_html(compare_with_paper(run)))
    parts.append(f"<{h}>Metrics</{h}>" + _metrics_html(metrics, ds) + _scene_html(ds))
    anim = _animation_bytes(run, animation)
    if anim:
        parts.append(
            f"<{h}>Animation</{h}><figure style='max-width:500px'>"
            + _image(anim, "image/gif", f"animation of {scen.get('name', 'the run')}", "anim")
            + "<figcaption>Robots as differential-drive bodies with their look-ahead points "
            "(dots) and body discs, fading trails, the target shape fitted to the current "
            "positions (dashed), obstacles (grey) and the arena, and the potential F(t) "
            "below. A preview (at most "
            f"{REPORT_ANIMATION['max_frames']} frames, {REPORT_ANIMATION['size']} px); "
            "<code>phalanx animate result.nc</code> makes the full animation."
            "</figcaption></figure>"
        )
    figs = "".join(
        f"<figure>{_image(data, mime, name)}<figcaption><b>{esc(name)}</b>: {esc(cap)}"
        "</figcaption></figure>"
        for name, data, mime, cap in _figure_images(ds, figures)
    )
    parts.append(f"<{h}>Figures</{h}>" + figs)
    parts.append(
        f"<{h}>Scenario as run</{h}><p class='muted'>Every setting, defaults filled in: "
        "save it as a .toml file to run it again.</p>"
        f"<pre>{esc(scenario_toml(scen))}</pre>"
    )
    parts.append(f"<{h}>Versions</{h}>" + _provenance_html(ds, source))
    return "\n".join(p for p in parts if p)


def _animation_bytes(run, animation) -> bytes | None:
    if animation is None or animation is False:
        return None
    if isinstance(animation, (bytes, bytearray)):
        return bytes(animation)
    if isinstance(animation, (str, Path)):
        return Path(animation).read_bytes()
    return report_animation(run)


def report_animation(run) -> bytes:
    """The GIF embedded in a run's report (:data:`REPORT_ANIMATION`): the whole run in at
    most :data:`REPORT_ANIMATION_MAX_S` seconds."""
    from phalanx.io.animation import render_animation
    from phalanx.io.plotting import as_dataset

    t = as_dataset(run)["time"].values
    span = float(t[-1] - t[0]) if len(t) else 0.0
    duration = min(max(span, 1.0 / REPORT_ANIMATION["fps"]), REPORT_ANIMATION_MAX_S)
    data, _ = render_animation(run, "gif", duration=duration, **REPORT_ANIMATION)
    return data


def _page(title: str, body: str) -> str:
    return (
        "<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
        "<meta name='viewport' content='width=device-width, initial-scale=1'>"
        "<link rel='icon' href='data:,'>"
        f"<title>{esc(title)}</title><style>{CSS}</style></head><body>\n{body}\n"
        f"<p class='muted'>Made by phalanx {esc(__version__)}.</p></body></html>\n"
    )


def report_html(run, *, figures=None, animation=True, source: str | None = None) -> str:
    """The report page of one run as a string (see :func:`write_report`)."""
    ds, _ = _ds_metrics(run)
    name = ds.attrs.get("title", "run")
    body = f"<h1>phalanx run: {esc(name)}</h1>" + _run_section(
        run, figures=figures, animation=animation, source=source
    )
    return _page(f"phalanx: {name}", body)


def write_report(
    run,
    out: str | Path,
    *,
    figures: dict | None = None,
    animation=True,
    source: str | None = None,
    filename: str = "report.html",
) -> Path:
    """Write the report page of a run into a folder.

    Parameters
    ----------
    run : Result, xarray.Dataset or path
        The run (a :class:`phalanx.io.results.Result`, its Dataset or a result.nc path).
    out : str or Path
        The folder (it exists).
    figures : dict or None
        {name: path} of figures already written (png or svg; see
        :func:`phalanx.io.plotting.write_all_figures`); None: drawn now.
    animation : bool, bytes or path
        True: render the preview GIF now (:func:`report_animation`); GIF bytes or a .gif
        path; False: none.
    source : str or None
        The scenario file's path, shown in the report.
    filename : str
        The page's file name.

    Returns
    -------
    Path
    """
    out = Path(out)
    path = out / filename
    path.write_text(
        report_html(run, figures=figures, animation=animation, source=source), encoding="utf-8"
    )
    return path


def write_reproduce_report(
    runs: list[dict], out: str | Path, *, wall_s: float | None = None, filename: str = "report.html"
) -> Path:
    """Write one page for ``phalanx reproduce``: a table of every example against the
    paper's claim, then each example's section.

    Parameters
    ----------
    runs : list of dict
        ``[{"result": Result, "figures": {...} | None, "animation": bytes | None,
        "source": str | None}, ...]``.
    out : str or Path
        The folder (it exists).
    wall_s : float or None
        Wall time of the whole reproduction [s], shown on the page.
    filename : str
        The page's file name.

    Returns
    -------
    Path
    """
    rows, sections = [], []
    for r in runs:
        ds, metrics = _ds_metrics(r["result"])
        name = ds.attrs.get("title", "run")
        cmp = compare_with_paper(r["result"]) or {}
        anchor = "run-" + re.sub(r"[^A-Za-z0-9_-]", "_", str(name))
        rows.append(
            f"<tr><td><a href='#{esc(anchor)}'>{esc(name)}</a></td>"
            f"<td>{esc(cmp.get('figure', ''))}</td>"
            f"<td>{esc(cmp.get('claim', ''))}</td><td>{esc(cmp.get('measured', ''))}</td>"
            f"<td>{_verdict(cmp.get('verdict')) if cmp else ''}</td>"
            f"<td class='num'>{esc(_fmt(metrics.get('final_potential')))}</td>"
            f"<td class='num'>{esc(_fmt(metrics.get('settling_time_s')))}</td></tr>"
        )
        sections.append(
            f"<h2 id='{esc(anchor)}'>{esc(name)}</h2>"
            + _run_section(
                r["result"],
                figures=r.get("figures"),
                animation=r.get("animation", True),
                source=r.get("source"),
                level=3,
            )
        )
    table = (
        "<table><tr><th>example</th><th>paper figure</th><th>the paper claims</th>"
        "<th>this reproduction</th><th>verdict</th><th>final F [m⁴]</th>"
        "<th>settling time [s]</th></tr>" + "".join(rows) + "</table>"
    )
    intro = (
        "<p>The examples of Ranjbarsahraei, Roopaei, Khosravi, <i>Adaptive fuzzy formation "
        "control for a swarm of nonholonomic differentially driven vehicles: an H∞-based "
        "robust control design</i>, Nonlinear Dynamics (2011), run with the errata "
        "corrected (see the README).</p>"
    )
    if wall_s is not None:
        intro += f"<p class='muted'>All runs took {wall_s:.1f} s.</p>"
    rules = f"<p class='muted'>Verdicts: {esc(rules_text())}</p>"
    body = "<h1>phalanx reproduce</h1>" + intro + table + rules + "\n".join(sections)
    path = Path(out) / filename
    path.write_text(_page("phalanx reproduce", body), encoding="utf-8")
    return path
