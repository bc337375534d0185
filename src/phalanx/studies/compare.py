"""Compare controllers on the same scenario: the library behind ``phalanx compare``.

A comparison runs every *case* (a scenario, optionally changed by a *variant*) under every
*controller* and measures each run with the same metrics: final shape error, settling
time, peak and integrated effort, minimum distance, divergence, and for robots with
wheels the peak wheel torque and wheel speed against the preset's limits.

Controllers are named. Built-in names (:data:`BUILTIN_CONTROLLERS`):

=====================  =================================================================
``kinematic``          velocity commands from z' = -f, PI velocity loop (kinematic.py)
``pd_gradient``        u = M_hat(theta) (-k_p f - k_d z') (pd_gradient.py)
``fl_nominal``         feedback linearization (28) with the nominal model m_hat, J_hat
``fl_oracle``          feedback linearization (28) with the plant's true m, J (Example I;
                       not realisable when m, J are unknown: an upper reference)
``fuzzy_smc``          adaptive fuzzy SMC after [34], 8N rules per robot (fuzzy_smc.py)
``adaptive_fuzzy_hinf``  the paper's adaptive fuzzy H-infinity controller (31), (42)-(45),
                       when its registry entry exists
=====================  =================================================================

A controller starts from the scenario's own ``[controller]`` table when the kinds match
(so Example I's gains carry over to ``fl_*``), and every kind with a ``limits`` setting
takes the limits of the scenario's robot preset (``limits = preset``) unless it names its
own; a study file may add its own
``[controllers.NAME]`` tables. The *nominal model* is one guess of m and J shared by every
model-based controller (its ``model`` table): the study's ``[nominal]`` table, else the
scenario's ``[controller.model]`` table, else the scenario's robot parameters.

Variants change a case: ``set`` is deep-merged into the scenario (any key: sensing,
disturbances, simulation, ...), and ``plant_m_scale`` / ``plant_J_scale`` scale the
PLANT's mass and inertia after the controllers were built from the nominal values (a
"+50 % mass" variant: the robots are 1.5 times heavier than every controller believes;
``fl_oracle`` is rebuilt with the scaled truth). With ``[actuators] wheels = true`` the
wheel torques are held in the motors' speed-torque envelope with the preset's
``max_wheel_speed`` (:func:`phalanx.model.actuators.apply_actuators`) at every RK4 stage, in
both loops; the sampled loop also holds the wheel speeds within the limit after every
sub-step (:func:`phalanx.sim.field.finish_step`); ``wheel_speed_ok`` checks it.

Runs of one controller that share a simulation config and shapes are compiled once and
run as one batch (:func:`phalanx.sim.simulate_batch`: on lanes where it can, else vmap).

Study files and the variant sets are read and validated by :mod:`phalanx.config.compare`
(re-exported here).
"""

from __future__ import annotations

import copy
import csv
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from phalanx.config.compare import (
    ROBUSTNESS_VARIANTS,
    VARIANT_SETS,
    CompareError,
    Nominal,
    Study,
    StudyHeader,
    Variant,
    is_study_file,
    load_study,
)
from phalanx.errors import ScenarioError

__all__ = [  # the schema lives in phalanx.config.compare; re-exported for existing imports
    "ADAPTIVE",
    "BUILTIN_CONTROLLERS",
    "ROBUSTNESS_VARIANTS",
    "VARIANT_SETS",
    "Case",
    "CompareError",
    "Comparison",
    "ControllerSpec",
    "Nominal",
    "Study",
    "StudyHeader",
    "Variant",
    "available_controllers",
    "build_run",
    "compare_scenario",
    "compare_study",
    "deep_merge",
    "is_study_file",
    "load_study",
    "make_cases",
    "markdown_tables",
    "measure_run",
    "nominal_model",
    "resolve_controllers",
    "run_comparison",
    "write_comparison",
    "write_comparison_figures",
]


BUILTIN_CONTROLLERS: dict[str, dict[str, Any]] = {
    "kinematic": {"kind": "kinematic"},
    "pd_gradient": {"kind": "pd_gradient"},
    "fl_nominal": {"kind": "feedback_linearization"},
    "fl_oracle": {"kind": "feedback_linearization", "_oracle": True},
    "fuzzy_smc": {"kind": "fuzzy_smc"},
    "adaptive_fuzzy_hinf": {"kind": "adaptive_fuzzy_hinf"},
}
ADAPTIVE = "adaptive_fuzzy_hinf"

# Metrics in the tables, with their headers.
TABLE_COLUMNS = (
    ("shape_error", "final shape error [m]"),
    ("settling_time_s", "settling time [s]"),
    ("peak_force", "peak abs F [N]"),
    ("peak_torque", "peak abs tau [N m]"),
    ("control_effort", "int sum abs(u)^2 dt"),
    ("min_distance", "min distance [m]"),
    ("collisions", "contact events"),
    ("min_clearance", "min clearance [m]"),
    ("diverged", "diverged"),
)
WHEEL_COLUMNS = (
    ("peak_wheel_torque", "peak wheel torque [N m]"),
    ("peak_wheel_speed", "peak wheel speed [rad/s]"),
    ("wheel_speed_ok", "within wheel speed limit"),
)


def _one_preset(preset):
    """The robot preset of a team of one kind (a name, or a list of one name repeated);
    a mixed team is refused (CompareError): the comparison's limits and wheel figures are
    per preset."""
    if preset is None or isinstance(preset, str):
        return preset
    names = sorted(set(preset))
    if len(names) == 1:
        return names[0]
    raise CompareError(
        f"robots.preset = {preset}: phalanx compare takes teams of one preset (its controller "
        "limits and wheel columns are per preset); compare a mixed team with phalanx run"
    )


def available_controllers() -> list[str]:
    """Built-in controller names whose kind is registered (the adaptive one once it exists)."""
    from phalanx.config.controllers import CONFIGS

    return [n for n, t in BUILTIN_CONTROLLERS.items() if t["kind"] in CONFIGS]


# --- Building runs -----------------------------------------------------------------


def deep_merge(base: dict, change: dict) -> dict:
    """base updated by change, tables merged recursively, everything else replaced."""
    out = copy.deepcopy(base)
    for k, v in change.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


@dataclass
class ControllerSpec:
    """A named controller of a comparison: its ``[controller]`` table, oracle or not."""

    name: str
    table: dict[str, Any]
    oracle: bool = False


def resolve_controllers(
    names: list[str] | None, custom: dict[str, dict] | None = None
) -> list[ControllerSpec]:
    """Named controllers -> specs; unknown names raise CompareError with the known ones."""
    from phalanx.config.controllers import ALIASES, CONFIGS

    custom = custom or {}
    known = {**{n: BUILTIN_CONTROLLERS[n] for n in available_controllers()}, **custom}
    if names is None:
        names = list(known)
    specs = []
    for n in names:
        if n in known:
            t = dict(known[n])
        elif ALIASES.get(n, n) in CONFIGS:
            t = {"kind": ALIASES.get(n, n)}
        elif n == ADAPTIVE:
            raise CompareError(
                f"controller {n!r} is not available yet (its registry entry is missing): "
                f"leave it out or use one of {', '.join(sorted(known))}"
            )
        else:
            raise CompareError(
                f"--controllers: unknown controller {n!r}: use names from "
                f"{', '.join(sorted(known))} or a registered kind ({', '.join(sorted(CONFIGS))})"
            )
        oracle = bool(t.pop("_oracle", False))
        specs.append(ControllerSpec(n, t, oracle))
    if len({s.name for s in specs}) != len(specs):
        raise CompareError(f"--controllers lists a name twice: {', '.join(names)}")
    return specs


def _controller_table(spec: ControllerSpec, scenario_ctrl: dict, nominal: dict | None,
                      preset: str | None = None) -> dict:
    """The [controller] table of one run: the scenario's own (same kind), the spec, the model."""
    from phalanx.config.controllers import ALIASES, CONFIGS

    kind = ALIASES.get(spec.table.get("kind"), spec.table.get("kind"))
    own_kind = ALIASES.get(scenario_ctrl.get("kind", "feedback_linearization"),
                           scenario_ctrl.get("kind", "feedback_linearization"))
    table = copy.deepcopy(scenario_ctrl) if own_kind == kind else {}
    table = deep_merge(table, spec.table)
    table["kind"] = kind
    cls = CONFIGS.get(kind)
    if cls is not None and "limits" in cls.model_fields and "limits" not in table and preset:
        from phalanx.model.robots import PRESETS

        if PRESETS[preset].max_speed is not None:
            table["limits"] = preset  # designed for the robot's own limits
    if cls is not None and "model" in cls.model_fields:
        if spec.oracle:
            table["model"] = {}
        elif nominal is not None and "model" not in spec.table:
            table["model"] = dict(nominal)
    return table


@dataclass
class Case:
    """One scenario (as a dict) with one variant applied."""

    name: str
    scenario_name: str
    variant: Variant
    data: dict


def nominal_model(scenario_data: dict, nominal: Nominal | None) -> dict:
    """The shared model table: the study's, else the scenario's [controller.model], else {}."""
    if nominal is not None:
        return nominal.table()
    ctrl = scenario_data.get("controller") or {}
    if isinstance(ctrl.get("model"), dict):
        return dict(ctrl["model"])
    return {}


def build_run(case: Case, spec: ControllerSpec, nominal: dict):
    """(BuiltRun, Scenario) of one controller on one case, with the plant scaled."""
    from phalanx.config.scenario import build, run_controller, scenario_from_dict

    data = copy.deepcopy(case.data)
    data["controller"] = _controller_table(spec, case.data.get("controller") or {}, nominal,
                                           _one_preset((case.data.get("robots") or {})
                                                       .get("preset")))
    s = scenario_from_dict(data, f"{case.name} / {spec.name}")
    built = build(s)
    act = act_built = built.system.actuators
    if (s.actuators.wheels and s.simulation.loop == "continuous"
            and getattr(act, "max_wheel_speed", None) is None):
        # the motors' speed-torque envelope (actuators.py) with the preset's wheel speed;
        # only where it is evaluated along the plant's integration (see actuators.py)
        from phalanx.model.robots import PRESETS

        w_max = PRESETS[_one_preset(s.robots.preset) or "paper"].max_wheel_speed
        if w_max:
            act = act._replace(max_wheel_speed=act.wheel_radius * 0 + w_max)
            built.system = built.system._replace(actuators=act)
    v = case.variant
    if v.plant_m_scale != 1.0 or v.plant_J_scale != 1.0:
        r = built.system.robots
        robots = r._replace(m=r.m * v.plant_m_scale, J=r.J * v.plant_J_scale)
        system = built.system._replace(robots=robots)
        if spec.oracle:
            m, J, L = s.robots.parameters()
            dtype = r.m.dtype
            ctrl = s.controller_config().build(
                m_true=m * v.plant_m_scale, J_true=J * v.plant_J_scale, L=L,
                n=s.robots.count, dtype=dtype,
            )
            # as the build makes it: the sampled period, the filter, the channel
            ctrl = run_controller(s, ctrl, act_built, system.formation, dtype)
            system = system._replace(controller=ctrl)
        built.system = system
    return built, s


# --- Measuring runs ----------------------------------------------------------------


def _wheel_metrics(built, traj_u, plant) -> dict:
    """Peak wheel torque and speed for robots whose preset has wheel geometry (else {})."""
    from phalanx.model.actuators import wheel_speeds, wheel_torques
    from phalanx.model.robots import PRESETS

    p = PRESETS[_one_preset(built.scenario.robots.preset) or "paper"]
    if not p.wheel_radius:
        return {}
    tw = np.asarray(wheel_torques(np.asarray(traj_u), p.wheel_radius, p.track))
    ws = np.asarray(wheel_speeds(plant[..., 3], plant[..., 4], p.wheel_radius, p.track))
    out = {
        "peak_wheel_torque": float(np.max(np.abs(tw))),
        "peak_wheel_speed": float(np.max(np.abs(ws))),
        "wheel_torque_limit": p.max_wheel_torque,
        "wheel_speed_limit": p.max_wheel_speed,
    }
    if p.max_wheel_speed:
        out["wheel_speed_ok"] = bool(out["peak_wheel_speed"] <= 1.01 * p.max_wheel_speed)
        out["wheel_speed_time_over"] = float(
            np.mean(np.max(np.abs(ws), axis=(1, 2)) > 1.01 * p.max_wheel_speed))
    return out


def _saturation_fraction(u_cmd: np.ndarray, u: np.ndarray) -> float:
    """Share of records in which the actuators changed some robot's command."""
    diff = np.abs(u_cmd - u) > 1e-9 * (1.0 + np.abs(u_cmd))
    return float(np.mean(np.any(diff, axis=(1, 2))))


def _decimate(n: int, most: int = 1500) -> np.ndarray:
    step = max(1, math.ceil(n / most))
    idx = np.arange(0, n, step)
    if idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    return idx


def measure_run(built, traj, wall: float) -> tuple[dict, dict]:
    """(metrics row, time series) of one finished run."""
    from phalanx.analysis.metrics import lookahead_points, shape_error_series
    from phalanx.runner import metrics_of

    m = metrics_of(built, traj)
    nv = max(int(traj.n_valid), 1)
    t = np.asarray(traj.t)[:nv]
    plant = np.asarray(traj.plant)[:nv]
    u = np.asarray(traj.u)[:nv]
    u_cmd = np.asarray(traj.u_cmd)[:nv]
    m.update(_wheel_metrics(built, u, plant))
    m["saturated_fraction"] = _saturation_fraction(u_cmd, u)
    m["wall_time_s"] = wall
    z = lookahead_points(plant, np.asarray(built.system.robots.L))
    idx = _decimate(len(t))
    series = {
        "t": t[idx],
        "shape_error": shape_error_series(z, built.system.formation.shape_pairs())[idx],
        "potential": np.asarray(traj.potential)[:nv][idx],
        "effort_rate": np.sum(u**2, axis=(1, 2))[idx],
    }
    return m, series


# --- Running ------------------------------------------------------------------------


@dataclass
class Comparison:
    """What a comparison produced: rows (one per case and controller), series, settings."""

    name: str
    cases: list[str]
    controllers: list[str]
    rows: list[dict] = field(default_factory=list)
    series: dict[tuple[str, str], dict] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    wheels: bool = False

    def row(self, case: str, controller: str) -> dict:
        for r in self.rows:
            if r["case"] == case and r["controller"] == controller:
                return r
        raise KeyError((case, controller))


def _stack(trees):
    import jax
    import jax.numpy as jnp

    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _run_group(builts: list) -> list[tuple[Any, float]]:
    """Run runs sharing a config and shapes: one batch (one compilation); (traj, wall).

    Each program is compiled for this one call, so as :func:`phalanx.runner.once` does: the
    RK4 stages looped, and a single short run at XLA's optimisation level 0 (a batch keeps
    the default level: it runs many robot-steps). The results are those of the unrolled
    loop to round-off."""
    import jax

    from phalanx.runner import once
    from phalanx.sim import simulate_batch, simulate_jit

    cfg = builts[0].cfg
    if len(builts) == 1:
        cfg = once(cfg, int(builts[0].plant0.shape[0]))
    else:
        cfg = once(cfg)
    if len(builts) == 1:
        t0 = time.perf_counter()
        traj = simulate_jit(builts[0].system, builts[0].plant0, builts[0].key, cfg)
        jax.block_until_ready(traj)
        return [(traj, time.perf_counter() - t0)]
    t0 = time.perf_counter()
    systems = _stack([b.system for b in builts])
    traj = simulate_batch(systems, _stack([b.plant0 for b in builts]),
                          _stack([b.key for b in builts]), cfg)
    jax.block_until_ready(traj)
    wall = (time.perf_counter() - t0) / len(builts)
    return [(jax.tree.map(lambda a, i=i: a[i], traj), wall) for i in range(len(builts))]


def _group_key(built) -> tuple:
    from phalanx import pytrees

    leaves, structure = pytrees.flatten(built.system)
    shapes = tuple((tuple(x.shape), str(x.dtype)) for x in leaves)
    return (built.cfg, structure, shapes, tuple(built.plant0.shape))


def make_cases(
    scenarios: list[tuple[str, dict]], variants: list[Variant], include_base: bool = True,
    duration: float | None = None,
) -> list[Case]:
    """Cases = scenarios x (base + variants); names 'scenario' or 'scenario / variant'."""
    cases = []
    for sname, data in scenarios:
        data = copy.deepcopy(data)
        if duration is not None:
            data.setdefault("simulation", {})["duration"] = duration
        vs = ([Variant(name="base")] if include_base else []) + list(variants)
        for v in vs:
            name = sname if v.name == "base" else f"{sname} / {v.name}"
            cases.append(Case(name, sname, v, deep_merge(data, v.set)))
    if not cases:
        raise CompareError("nothing to compare: no scenarios or every case left out")
    return cases


def run_comparison(
    cases: list[Case],
    controllers: list[ControllerSpec],
    *,
    nominal: Nominal | None = None,
    name: str = "comparison",
    progress: Callable[[str], None] | None = None,
) -> Comparison:
    """Run every case under every controller; returns a :class:`Comparison`.

    All runs are built (and so validated) before any runs. Runs of one controller with the
    same config and shapes go in one batch.
    """
    say = progress or (lambda msg: None)
    jobs = []  # (case, spec, built)
    for case in cases:
        nom = nominal_model(case.data, nominal)
        for spec in controllers:
            try:
                built, _ = build_run(case, spec, nom)
            except ScenarioError as e:
                raise CompareError(str(e)) from None
            jobs.append((case, spec, built))
    groups: dict[tuple, list[int]] = {}
    for k, (_, spec, built) in enumerate(jobs):
        groups.setdefault((spec.name, _group_key(built)), []).append(k)
    comp = Comparison(name, [c.name for c in cases], [s.name for s in controllers])
    if any(b.scenario.actuators.wheels and b.scenario.simulation.loop == "sampled"
           for _, _, b in jobs):
        comp.notes.append(
            "wheels in the sampled loop: the motors act on the held command at every RK4 "
            "stage (stall torque, speed-torque envelope at the present wheel speeds) and the "
            "wheel speeds are held within the limit after every sub-step")
    results: dict[int, tuple] = {}
    for (cname, _), idx in groups.items():
        say(f"running {cname} on {len(idx)} case(s) ...")
        for k, res in zip(idx, _run_group([jobs[k][2] for k in idx]), strict=True):
            results[k] = res
    for k, (case, spec, built) in enumerate(jobs):
        traj, wall = results[k]
        m, series = measure_run(built, traj, wall)
        row = {"case": case.name, "scenario": case.scenario_name, "variant": case.variant.name,
               "controller": spec.name, "kind": built.scenario.controller_config().kind, **m}
        comp.rows.append(row)
        comp.series[(case.name, spec.name)] = series
        comp.wheels = comp.wheels or "peak_wheel_speed" in m
    return comp


def compare_scenario(
    path: str | Path, controllers: list[str] | None = None, *,
    variants: str | list[Variant] = "none", duration: float | None = None,
    nominal: Nominal | None = None, progress=None,
) -> Comparison:
    """Compare controllers on one scenario file (with a named variant set or a list)."""
    from phalanx.config.scenario import load_scenario, load_scenario_dict

    load_scenario(path)  # validate the file as it is first
    data = load_scenario_dict(path)
    if isinstance(variants, str):
        if variants not in VARIANT_SETS:
            raise CompareError(f"--variants {variants!r}: use one of {', '.join(VARIANT_SETS)}")
        variants = list(VARIANT_SETS[variants])
    sname = data.get("name", Path(path).stem)
    cases = make_cases([(sname, data)], variants, True, duration)
    specs = resolve_controllers(controllers)
    return run_comparison(cases, specs, nominal=nominal, name=sname, progress=progress)


def compare_study(path: str | Path, controllers: list[str] | None = None, *,
                  duration: float | None = None, progress=None) -> Comparison:
    """Run a study file (see :class:`Study`); ``controllers`` restricts its list."""
    from phalanx.config.scenario import load_scenario, load_scenario_dict

    st = load_study(path)
    base = Path(path).parent
    scenarios = []
    for rel in st.study.scenarios:
        p = (base / rel) if not Path(rel).is_absolute() else Path(rel)
        load_scenario(p)
        data = deep_merge(load_scenario_dict(p), st.study.set)
        scenarios.append((data.get("name", p.stem), data))
    names = controllers or st.study.controllers
    if names is None:
        names = available_controllers() + list(st.controllers)
    elif controllers is None:
        # a study may list the adaptive controller before it exists: skip it with a note
        names = [n for n in names if n != ADAPTIVE or ADAPTIVE in available_controllers()
                 or n in st.controllers]
    specs = resolve_controllers(names, st.controllers)
    cases = make_cases(scenarios, st.variants, st.study.include_base,
                       duration or st.study.duration)
    comp = run_comparison(cases, specs, nominal=st.nominal, name=st.study.name,
                          progress=progress)
    listed = st.study.controllers or []
    if ADAPTIVE in listed and ADAPTIVE not in comp.controllers:
        comp.notes.append(f"{ADAPTIVE} is listed but not registered yet: left out")
    return comp


# --- Writing ------------------------------------------------------------------------


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e5):
            return f"{v:.2e}"
        return f"{v:.4g}"
    return str(v)


def markdown_tables(comp: Comparison) -> str:
    """comparison.md: one table per case, and pivot tables when there are several cases."""
    cols = list(TABLE_COLUMNS) + (list(WHEEL_COLUMNS) if comp.wheels else []) + [
        ("saturated_fraction", "saturated share"), ("wall_time_s", "wall [s]")]
    lines = [f"# {comp.name}: controller comparison", ""]
    lines += [f"Note: {n}" for n in comp.notes] + ([""] if comp.notes else [])
    lines += [
        ("Metrics as in `phalanx run` (README, Metrics): shape error at the end [m], settling "
         "time (shape error below 2 % of the largest target distance for good), peak |F| and "
         "|tau| reaching the plant, int sum_i |u_i|^2 dt, smallest distance between robot "
         "centres, contact events and smallest clearance of the bodies (with each other, "
         "obstacles and walls); wall time per run in its batch (compilation included)."),
        "",
    ]
    for case in comp.cases:
        rows = [r for r in comp.rows if r["case"] == case]
        lines += [f"## {case}", "", "| controller | " + " | ".join(h for _, h in cols) + " |",
                  "|---|" + "---|" * len(cols)]
        for r in rows:
            lines.append(f"| {r['controller']} | " + " | ".join(_fmt(r.get(k)) for k, _ in cols)
                         + " |")
        lines.append("")
    if len(comp.cases) > 1:
        for key, title in (("shape_error", "Final shape error [m]"),
                           ("settling_time_s", "Settling time [s] (- : not settled)")):
            lines += [f"## {title} by case", "",
                      "| case | " + " | ".join(comp.controllers) + " |",
                      "|---|" + "---|" * len(comp.controllers)]
            for case in comp.cases:
                cells = []
                for c in comp.controllers:
                    r = comp.row(case, c)
                    cells.append("diverged" if r.get("diverged") else _fmt(r.get(key)))
                lines.append(f"| {case} | " + " | ".join(cells) + " |")
            lines.append("")
    return "\n".join(lines) + "\n"


def _json_clean(obj):
    from phalanx.io.results import _clean

    return _clean(obj)


def write_comparison(comp: Comparison, out: str | Path, fmt: str = "png") -> list[Path]:
    """Write comparison.md, comparison.json, comparison.csv and the figures into out."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    (out / "comparison.md").write_text(markdown_tables(comp))
    (out / "comparison.json").write_text(json.dumps(_json_clean(
        {"name": comp.name, "cases": comp.cases, "controllers": comp.controllers,
         "notes": comp.notes, "rows": comp.rows}), indent=2) + "\n")
    keys: list[str] = []
    for r in comp.rows:
        for k, v in r.items():
            if k not in keys and not isinstance(v, dict):
                keys.append(k)
    with open(out / "comparison.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for r in comp.rows:
            w.writerow({k: r.get(k) for k in keys})
    written += [out / "comparison.md", out / "comparison.json", out / "comparison.csv"]
    written += write_comparison_figures(comp, out, fmt)
    return written


def _slug(s: str) -> str:
    keep = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in s.replace("%", "pc"))
    while "__" in keep:
        keep = keep.replace("__", "_")
    return keep.strip("_") or "case"


def write_comparison_figures(comp: Comparison, out: Path, fmt: str = "png") -> list[Path]:
    """shape_error, potential and effort against time for the first case (in out) and for
    every case (in out/figures/CASE_*); summary heatmap of the final shape error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from phalanx.io.plotting import STYLE, legend_outside

    quantities = (
        ("shape_error", "RMS shape error [m]"),
        ("potential", "potential F [m$^4$]"),
        ("effort_rate", r"effort rate $\Sigma_i\,\|u_i\|^2$ [N², (N m)²]"),
    )
    files = {"shape_error": "shape_error", "potential": "potential", "effort_rate": "effort"}
    paths = []

    def one(case: str, key: str, label: str, path: Path):
        with plt.rc_context(STYLE):
            fig, ax = plt.subplots(figsize=(6.4, 3.8))
            for i, c in enumerate(comp.controllers):
                s = comp.series.get((case, c))
                if s is None:
                    continue
                y = np.maximum(np.asarray(s[key], float), 1e-300)
                r = comp.row(case, c)
                lab = c + (" (diverged)" if r.get("diverged") else "")
                ax.semilogy(s["t"], y, lw=1.4, color=f"C{i % 10}", label=lab)
            ax.set_xlabel("time [s]")
            ax.set_ylabel(label)
            ax.set_title(f"{case}: {label}")
            legend_outside(ax)
            fig.tight_layout()
            fig.savefig(path, bbox_inches="tight")
            plt.close(fig)
        paths.append(path)

    first = comp.cases[0]
    for key, label in quantities:
        one(first, key, label, out / f"{files[key]}.{fmt}")
    if len(comp.cases) > 1:
        fdir = out / "figures"
        fdir.mkdir(exist_ok=True)
        for case in comp.cases:
            for key, label in quantities:
                one(case, key, label, fdir / f"{_slug(case)}_{files[key]}.{fmt}")
        paths.append(_summary_heatmap(comp, out / f"summary.{fmt}"))
    return paths


def _summary_heatmap(comp: Comparison, path: Path) -> Path:
    import matplotlib.pyplot as plt

    from phalanx.io.plotting import STYLE, text_color_on

    vals = np.full((len(comp.cases), len(comp.controllers)), np.nan)
    for i, case in enumerate(comp.cases):
        for j, c in enumerate(comp.controllers):
            r = comp.row(case, c)
            v = r.get("shape_error")
            if not r.get("diverged") and v is not None and np.isfinite(v):
                vals[i, j] = np.log10(max(v, 1e-12))
    with plt.rc_context({**STYLE, "axes.grid": False}):
        fig, ax = plt.subplots(figsize=(1.2 * len(comp.controllers) + 3.5,
                                        0.32 * len(comp.cases) + 1.8))
        cmap = plt.get_cmap("viridis_r").with_extremes(bad="0.85")  # diverged: "div"
        im = ax.imshow(vals, aspect="auto", cmap=cmap)
        ax.set_xticks(range(len(comp.controllers)), comp.controllers, rotation=30, ha="right")
        ax.set_yticks(range(len(comp.cases)), comp.cases, fontsize=7)
        for i in range(vals.shape[0]):
            for j in range(vals.shape[1]):
                nan = np.isnan(vals[i, j])
                cell = cmap.get_bad() if nan else cmap(im.norm(vals[i, j]))
                ax.text(j, i, "div" if nan else f"{vals[i, j]:.1f}", ha="center", va="center",
                        fontsize=6, color=text_color_on(cell))
        fig.colorbar(im, ax=ax, label="log10 final shape error [m] (div: diverged)")
        ax.set_title(f"{comp.name}: final shape error")
        fig.tight_layout()
        fig.savefig(path, bbox_inches="tight")
        plt.close(fig)
    return path
