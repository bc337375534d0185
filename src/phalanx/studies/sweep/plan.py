"""Planning a sweep: expanding a sweep file into validated runs, shape groups and tasks.

Every variant is a validated :class:`~phalanx.config.scenario.Scenario` (built with
:func:`~phalanx.config.scenario.scenario_from_dict`, so errors read as for scenario files);
a bad axis name or value is one line before anything runs.

Runs with the same static shape (robot count, simulation settings, non-float controller
settings, formation, wheels) form a *shape group*; each group is cut into tasks of about
``batch_size`` runs, all padded to the group's size, so that a worker compiles once per
shape. A run's ``run_id`` is a hash of its axis values and seed, the same in every plan of
the same sweep; its ``scenario_hash`` is a hash of everything that decides its result (its
resolved scenario, defaults filled in, and the sweep's outputs), which ``--resume`` compares
(:func:`resolved_settings`).

The size of a sweep is bounded before it is expanded
(:meth:`~phalanx.config.sweep.SweepFile.check_size`, :data:`MAX_RUNS`).
"""

from __future__ import annotations

import copy
import difflib
import hashlib
import itertools
import json
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel

from phalanx.config.sweep import (
    MAX_RUNS,
    NONE,
    SPECIAL_AXES,
    Axis,
    SweepError,
    SweepFile,
    read_toml,
    validate_sweep,
)
from phalanx.errors import ScenarioError

BATCH_MEMORY_BYTES = 512 * 2**20
"""The most a task's records may take [bytes] when the batch size is chosen."""
IDENTITY_EXCLUDE = ("name", "description", "paper_figure", "outputs")
"""Scenario fields that do not change a run's metrics (left out of its identity)."""
UNSET = "-"
"""The key of :attr:`RunSpec.settings` that lists the base's settings a run removes."""


# --- Field paths ----------------------------------------------------------------------


def _split(path: str) -> list[str | int]:
    return [int(p) if p.isdigit() else p for p in path.split(".")]


def _model_node(annotation):
    """('model', cls) | ('list', element annotation) | ('dict', None) | ('leaf', None)."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is Annotated:
        return _model_node(args[0])
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return ("model", annotation)
    if origin in (typing.Union, types.UnionType):
        nodes = [_model_node(a) for a in args if a is not type(None)]
        for kind in ("model", "list", "dict"):
            for n in nodes:
                if n[0] == kind:
                    return n
        return ("leaf", None)
    if origin is list:
        return ("list", args[0] if args else Any)
    if origin is dict:
        return ("dict", None)
    return ("leaf", None)


def _controller_classes():
    from phalanx.config.controllers import CONFIGS

    return list(CONFIGS.values())


def check_field(path: str, base: dict) -> None:
    """Check that a dotted path names a scenario field.

    Parameters
    ----------
    path
        A dotted field, e.g. ``"sensing.snr_db"`` or ``"robots.initial.0"``.
    base
        The base scenario's tables: its ``controller.kind`` decides the controller's keys.

    Raises
    ------
    ValueError, TypeError
        One line naming the problem (with the closest field name, if any).
    """
    from phalanx.config.controllers import ALIASES, CONFIGS
    from phalanx.config.scenario import Scenario

    parts = _split(path)
    node: tuple = ("model", Scenario)
    done: list[str] = []
    for p in parts:
        kind, cls = node
        where = ".".join(map(str, done)) or "the scenario"
        if kind == "dict":
            return
        if kind == "leaf":
            raise ValueError(f"'{'.'.join(map(str, done))}' is a value, not a table")
        if kind == "list":
            if not isinstance(p, int):
                raise ValueError(f"'{where}' is a list: index it with a number, e.g. '{where}.0'")
            node = _model_node(cls)
            done.append(str(p))
            continue
        if isinstance(p, int):
            raise TypeError(f"'{where}' is a table, not a list: '{p}' is not one of its keys")
        if cls is Scenario and p == "controller":
            kind_name = (base.get("controller") or {}).get("kind", "feedback_linearization")
            kind_name = ALIASES.get(kind_name, kind_name)
            cfg = CONFIGS.get(kind_name)
            node = ("model", cfg) if cfg is not None else ("dict", None)
            done.append(p)
            continue
        fields = cls.model_fields
        if p not in fields:
            if done == ["controller"]:  # a key of another controller kind
                others = [c for c in _controller_classes() if p in c.model_fields]
                if others:
                    node = _model_node(others[0].model_fields[p].annotation)
                    done.append(p)
                    continue
            close = difflib.get_close_matches(p, list(fields), n=1)
            hint = f": did you mean '{close[0]}'?" if close else f": use one of {', '.join(fields)}"
            raise ValueError(f"'{where}' has no field '{p}'{hint}")
        node = _model_node(fields[p].annotation)
        done.append(p)


def set_field(d: dict, path: str, value) -> None:
    """Set a dotted field in a nested dict, creating tables on the way.

    Parameters
    ----------
    d
        The scenario's tables, changed in place.
    path
        A dotted field; a number indexes a list.
    value
        The new value (copied); ``"none"`` removes the field instead.
    """
    parts = _split(path)
    node = d
    for i, p in enumerate(parts[:-1]):
        nxt = parts[i + 1]
        if isinstance(node, list):
            if p >= len(node):
                raise ValueError(f"'{path}': index {p} is past the end of a list of {len(node)}")
            node = node[p]
            continue
        if p not in node or node[p] is None:
            node[p] = [] if isinstance(nxt, int) else {}
        node = node[p]
    last = parts[-1]
    if isinstance(node, list):
        if last >= len(node):
            raise ValueError(f"'{path}': index {last} is past the end of a list of {len(node)}")
        if value == NONE:
            raise ValueError(f"'{path}': cannot remove a list entry with 'none'")
        node[last] = copy.deepcopy(value)
        return
    if value == NONE:
        node.pop(last, None)
    else:
        node[last] = copy.deepcopy(value)


def _deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _apply_axis(d: dict, axis: Axis, value, base: dict) -> None:
    fields = axis.fields
    if len(fields) > 1:
        if isinstance(value, list):
            if len(value) != len(fields):
                raise ValueError(
                    f"value {value!r} has {len(value)} entries for {len(fields)} fields: "
                    "give one per field or a scalar"
                )
            per = value
        else:
            per = [value] * len(fields)
    else:
        per = [value]
    for f, v in zip(fields, per, strict=True):
        if f == "failed_robot":
            _apply_failed_robot(d, v, axis.failure_time, base)
        else:
            set_field(d, f, v)


def _apply_failed_robot(d: dict, value, failure_time, base: dict) -> None:
    if value in (NONE, None, 0):
        d["failures"] = []
        return
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"failed_robot = {value!r}: use 'none' or a robot number 1, 2, ...")
    t = failure_time
    if t is None:
        fails = base.get("failures") or []
        t = float(fails[0].get("time", 0.0)) if fails else 0.0
    d["failures"] = [{"robot": value, "time": t}]


# --- Planning ---------------------------------------------------------------------------


@dataclass
class RunSpec:
    """One planned run.

    run_id: its id; coords: column -> value of each axis; seed; scenario: its tables;
    group: its shape group; features: the simulator's loop features it needs;
    record_bytes: an estimate of its records' memory [bytes]; scenario_hash: a hash of
    its :func:`resolved_settings`; settings: those settings where they differ from the
    plan's ``base_settings`` (the key :data:`UNSET` lists the base's settings it removes).
    """

    run_id: str
    coords: dict
    seed: int
    scenario: dict
    group: str
    features: dict = field(default_factory=dict)
    record_bytes: int = 0
    scenario_hash: str = ""
    settings: dict = field(default_factory=dict)


@dataclass
class Plan:
    """A validated sweep: its runs in order, the axes' column names and values.

    groups: shape group -> indices into ``runs``; base_hash: a hash of the base scenario
    and the seed fields; sweep_text: the file as given; base_settings: the base's
    :func:`resolved_settings` (a run's are these with its ``settings``).
    """

    sweep: SweepFile
    source: str
    base: dict
    base_hash: str
    axes: list[str]
    axis_values: dict[str, list]
    seeds: list[int]
    runs: list[RunSpec]
    sweep_text: str = ""
    groups: dict[str, list[int]] = field(default_factory=dict)
    base_settings: dict = field(default_factory=dict)

    @property
    def size(self) -> int:
        """The number of runs."""
        return len(self.runs)

    def auto_batch_size(self, n_workers: int) -> int:
        """:func:`auto_batch_size` for this sweep on ``n_workers`` workers."""
        biggest = max((r.record_bytes for r in self.runs), default=0)
        return auto_batch_size(self.size, n_workers, biggest)

    def run_settings(self, run: RunSpec) -> dict:
        """A run's whole :func:`resolved_settings` (the base's with the run's changes)."""
        return apply_settings(self.base_settings, run.settings)


def _flatten(obj, prefix: str, out: dict) -> dict:
    if isinstance(obj, dict) and obj:
        for k, v in obj.items():
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
    elif isinstance(obj, list) and obj:
        for i, v in enumerate(obj):
            _flatten(v, f"{prefix}.{i}" if prefix else str(i), out)
    else:
        out[prefix] = obj
    return out


def resolved_settings(s, outputs=None) -> dict:
    """Everything that decides a run's result, as dotted field -> value.

    The validated scenario with every default filled in (the controller's settings
    included; :data:`IDENTITY_EXCLUDE` left out), and, given the sweep's outputs, what
    decides the metrics and files it gets (``sweep.outputs.*``).

    Parameters
    ----------
    s
        A validated :class:`~phalanx.config.scenario.Scenario`.
    outputs
        The sweep's :class:`~phalanx.config.sweep.SweepOutputs` (None: left out).

    Returns
    -------
    dict
        Dotted field (``failures.0.time``) -> JSON value; an empty list or table is one
        entry.
    """
    d = s.model_dump(mode="json", exclude=set(IDENTITY_EXCLUDE))
    d["controller"] = s.controller_config().model_dump(mode="json")
    flat = _flatten(d, "", {})
    if outputs is not None:
        flat["sweep.outputs.extra_metrics"] = outputs.extra_metrics
        flat["sweep.outputs.trajectories"] = outputs.trajectories
        if outputs.trajectories:
            flat["sweep.outputs.trajectory_points"] = outputs.trajectory_points
    return flat


def settings_diff(base: dict, full: dict) -> dict:
    """A run's settings where they differ from the base's (see :attr:`RunSpec.settings`)."""
    diff = {k: v for k, v in full.items() if k not in base or base[k] != v}
    gone = [k for k in base if k not in full]
    if gone:
        diff[UNSET] = gone
    return diff


def apply_settings(base: dict, diff: dict) -> dict:
    """The inverse of :func:`settings_diff`: the base's settings with a run's changes."""
    gone = set(diff.get(UNSET, ()))
    out = {k: v for k, v in base.items() if k not in gone}
    out.update({k: v for k, v in diff.items() if k != UNSET})
    return out


def first_difference(old: dict, new: dict) -> str:
    """The first setting two :func:`resolved_settings` differ in, as one phrase.

    Parameters
    ----------
    old, new
        The settings a run had and has.

    Returns
    -------
    str
        E.g. ``"failures.0.time = 5.0 there, 3.0 now"`` (``""`` when they are equal).
    """
    missing = "(unset)"
    for k in [*new, *(k for k in old if k not in new)]:
        a, b = old.get(k, missing), new.get(k, missing)
        if a != b:
            return f"{k} = {json.dumps(a) if a is not missing else a} there, " \
                   f"{json.dumps(b) if b is not missing else b} now"
    return ""


def stable_hash(obj, n: int = 16) -> str:
    """A short deterministic hash of a JSON-able object.

    Parameters
    ----------
    obj
        The object (dumped as JSON with sorted keys; other values as ``str``).
    n
        Hex digits to keep.

    Returns
    -------
    str
        The first ``n`` hex digits of the SHA-1 of the JSON text.
    """
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:n]


def run_id_of(coords_by_field: dict, seed: int) -> str:
    """The deterministic id of a run.

    Parameters
    ----------
    coords_by_field
        Axis fields (joined by ``+`` for a multi-field axis) -> the run's value.
    seed
        The run's seed.

    Returns
    -------
    str
        16 hex digits.
    """
    return stable_hash({"axes": coords_by_field, "seed": seed})


def _column_values(values: list) -> list:
    """Axis values as table cells: numbers, bools and strings stay; mixed or nested become
    strings."""
    if all(isinstance(v, bool) for v in values):
        return list(values)
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return list(values)
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return [float(v) for v in values]
    return [
        v if isinstance(v, str) else json.dumps(v) if isinstance(v, (list, dict)) else str(v)
        for v in values
    ]


def _static_group(s) -> str:
    """A hash of what is likely to decide compilation (the worker regroups exactly)."""

    def nonfloat(o):
        if isinstance(o, dict):
            return {k: nonfloat(v) for k, v in o.items() if not isinstance(v, float)}
        if isinstance(o, list):
            return [nonfloat(v) for v in o if not isinstance(v, float)]
        return o

    key = {
        "count": s.robots.count,
        "simulation": s.simulation.model_dump(exclude={"seed"}),
        "controller": nonfloat(s.controller_config().model_dump(mode="json")),
        "formation": [s.formation.shape, s.formation.graph, s.formation.distance_mode],
        "wheels": s.actuators.wheels,
    }
    return stable_hash(key, 12)


def scenario_features(s) -> dict:
    """The simulator's loop features a scenario needs, judged from the scenario alone.

    A hint that lets every batch of a sweep group compile the same loop; the worker widens
    it with what the built runs really need.

    Parameters
    ----------
    s
        A validated :class:`~phalanx.config.scenario.Scenario`.

    Returns
    -------
    dict
        Feature name -> needed (``noise``, ``noise_draws``, ``disturbance``,
        ``random_disturbance``, ``failures``, ``actuators``).
    """
    a = s.actuators
    noise = s.sensing.snr_db is not None
    return {
        "noise": noise,
        "noise_draws": noise,
        "disturbance": bool(s.disturbances),
        "random_disturbance": any(d.kind == "random" for d in s.disturbances),
        "failures": any(math.isfinite(f.time) for f in s.failures),
        "actuators": bool(
            a.force_limit is not None or a.torque_limit is not None or a.force_deadzone > 0
            or a.torque_deadzone > 0 or a.wheels
        ),
    }


def _validate(d: dict, source: str):
    """scenario_from_dict, its error re-raised as a SweepError with the same line."""
    from phalanx.config.scenario import scenario_from_dict

    try:
        return scenario_from_dict(d, source)
    except ScenarioError as e:
        raise SweepError(str(e)) from None


def load_sweep_file(path: str | Path) -> Plan:
    """Read, validate and expand a sweep file.

    Parameters
    ----------
    path
        The sweep's TOML file; a base scenario path in it is relative to the file.

    Returns
    -------
    Plan
        See :func:`plan_sweep`.
    """
    p = Path(path)
    data, text = read_toml(p, "sweep")
    return plan_sweep(data, source=str(p), root=p.parent, text=text)


def plan_sweep(
    data: dict | SweepFile, *, source: str = "sweep", root: str | Path = ".", text: str = ""
) -> Plan:
    """Validate a sweep and expand it into runs.

    Every variant is validated with :func:`~phalanx.config.scenario.scenario_from_dict`; the
    first problem raises :class:`~phalanx.config.sweep.SweepError` with one line naming the
    axis, the value and the fix.

    Parameters
    ----------
    data
        The sweep's tables, or a :class:`~phalanx.config.sweep.SweepFile`.
    source
        Where the sweep comes from, the start of every message.
    root
        The folder a base scenario path is relative to.
    text
        The sweep file's text (written to the output folder as ``sweep.toml``).

    Returns
    -------
    Plan
        The runs in order (grid: the last axis fastest, seeds innermost), with their shape
        groups.
    """
    from phalanx.config.scenario import load_scenario_dict

    sw = validate_sweep(data, source)
    sw.check_size(source)  # before anything is expanded

    if isinstance(sw.base, str):
        bpath = Path(sw.base)
        if not bpath.is_absolute():
            bpath = Path(root) / bpath
        try:
            base = load_scenario_dict(bpath)
        except ScenarioError as e:
            raise SweepError(f"{source}: base = {sw.base!r}: {e}") from None
    else:
        base = copy.deepcopy(sw.base)
    base = _deep_merge(base, sw.overrides)
    base_s = _validate(base, f"{source} base{' with overrides' if sw.overrides else ''}")

    seed_fields = sw.seed_fields
    if seed_fields is None:
        seed_fields = ["simulation.seed"] + (
            ["robots.random.seed"] if base_s.robots.random is not None else []
        )
    for f in seed_fields:
        try:
            check_field(f, base)
        except (ValueError, TypeError) as e:
            raise SweepError(f"{source}: seed_fields: {e}") from None

    axes = sw.axes
    values = {}
    for ax in axes:
        for f in ax.fields:
            if f in SPECIAL_AXES:
                continue
            if f in seed_fields:
                raise SweepError(
                    f"{source}: axis '{ax.label}': {f} is set by the seeds: use seeds = [...] "
                    "(or seed_fields) instead of an axis"
                )
            try:
                check_field(f, base)
            except (ValueError, TypeError) as e:
                raise SweepError(
                    f"{source}: axis '{ax.label}': no such scenario field: {e}"
                ) from None
        try:
            vals = ax.expanded()
        except SweepError as e:
            raise SweepError(f"{source}: {e}") from None
        values[ax.label] = vals
        for v in vals:  # each value on its own, against the base
            d = copy.deepcopy(base)
            try:
                _apply_axis(d, ax, v, base)
            except (ValueError, TypeError) as e:
                raise SweepError(f"{source}: axis '{ax.label}' = {v!r}: {e}") from None
            _validate(d, f"{source}: axis '{ax.label}' = {v!r}")

    seeds = sw.seed_list
    if axes:
        if sw.mode == "grid":
            combos = list(itertools.product(*[range(len(values[a.label])) for a in axes]))
        else:
            combos = [(k,) * len(axes) for k in range(len(values[axes[0].label]))]
    else:
        combos = [()]
    n = len(combos) * len(seeds)
    if n > MAX_RUNS:
        raise SweepError(
            f"{source}: the sweep has {n} runs: that is too many for one sweep; split it"
        )
    cells = {a.label: _column_values(values[a.label]) for a in axes}
    base_settings = resolved_settings(base_s, sw.outputs)
    runs: list[RunSpec] = []
    groups: dict[str, list[int]] = {}
    seen: dict[str, dict] = {}
    for combo in combos:
        proto = copy.deepcopy(base)
        coords, by_field = {}, {}
        for ax, k in zip(axes, combo, strict=True):
            v = values[ax.label][k]
            _apply_axis(proto, ax, v, base)
            coords[ax.label] = cells[ax.label][k]
            by_field["+".join(ax.fields)] = v
        for seed in seeds:
            d = copy.deepcopy(proto)
            for f in seed_fields:
                set_field(d, f, seed)
            where = ", ".join(f"{k} = {v!r}" for k, v in coords.items())
            s = _validate(d, f"{source}: run {where + ', ' if where else ''}seed = {seed}")
            rid = run_id_of(by_field, seed)
            if rid in seen:
                raise SweepError(
                    f"{source}: two runs have the same coordinates "
                    f"({where or 'no axes'}, seed {seed}): an axis lists a value twice"
                )
            seen[rid] = coords
            g = _static_group(s)
            groups.setdefault(g, []).append(len(runs))
            full = resolved_settings(s, sw.outputs)
            runs.append(
                RunSpec(rid, dict(coords), seed, d, g, scenario_features(s), record_bytes(s),
                        scenario_hash=stable_hash(full),
                        settings=settings_diff(base_settings, full))
            )
    base_hash = stable_hash({"base": base_s.model_dump(mode="json"), "seed_fields": seed_fields})
    return Plan(
        sw, source, base, base_hash, [a.label for a in axes], values, seeds, runs, text, groups,
        base_settings,
    )


# --- Tasks ------------------------------------------------------------------------------


def record_bytes(s) -> int:
    """A generous estimate of the memory one run's records take.

    Parameters
    ----------
    s
        A validated :class:`~phalanx.config.scenario.Scenario`.

    Returns
    -------
    int
        Records x robots x 64 floats of the run's dtype [bytes].
    """
    sim = s.simulation
    width = 8 if sim.dtype == "float64" else 4
    return (sim.n_steps // sim.record_every + 1) * s.robots.count * 64 * width


def auto_batch_size(n_runs: int, n_workers: int, bytes_per_run: int = 0) -> int:
    """The default number of runs per task.

    About eight tasks per worker, a multiple of :data:`phalanx.sim.batch.LANE_WIDTH`
    between 8 and 32 runs (lanes batches run such multiples), and at most what keeps a
    batch's records under :data:`BATCH_MEMORY_BYTES` (rounded down to whole lane widths).
    Each worker compiles once per shape whatever the number of tasks, so tasks need not be
    large, and more tasks balance the workers, show progress sooner and make resume finer.

    Parameters
    ----------
    n_runs
        Runs in the sweep.
    n_workers
        Worker processes.
    bytes_per_run
        The largest run's :func:`record_bytes` (0: no memory bound).

    Returns
    -------
    int
        Runs per task, at least 1.
    """
    from phalanx.sim.batch import LANE_WIDTH

    b = math.ceil(n_runs / (8 * max(1, n_workers)))
    b = min(32, max(LANE_WIDTH, -(-b // LANE_WIDTH) * LANE_WIDTH))
    if bytes_per_run > 0:
        fit = max(1, BATCH_MEMORY_BYTES // bytes_per_run)
        # at most what fits, in whole lane widths where that is at least one
        b = min(b, fit if fit < LANE_WIDTH else fit // LANE_WIDTH * LANE_WIDTH)
    return int(b)


def group_batch_size(n_group: int, batch_size: int) -> int:
    """The batch size of one shape group: ``batch_size`` evened out over its tasks.

    Parameters
    ----------
    n_group
        Runs in the group.
    batch_size
        The sweep's runs per task.

    Returns
    -------
    int
        The size every task of the group is padded to.
    """
    b = max(1, min(batch_size, n_group))
    tasks = math.ceil(n_group / b)
    return math.ceil(n_group / tasks)


def make_tasks(plan: Plan, batch_size: int, done: set[str] = frozenset()) -> list[dict]:
    """Cut the runs of a plan that are not done into tasks.

    Parameters
    ----------
    plan
        The sweep.
    batch_size
        Runs per task (evened out per group, :func:`group_batch_size`).
    done
        Run ids to leave out (finished before a resume).

    Returns
    -------
    list of dict
        Per task: ``task_id`` (a hash of its run ids), ``pad_to`` (its group's batch size),
        ``features`` (the group's loop features) and ``runs`` (``run_id`` and ``scenario``
        of each).
    """
    tasks = []
    for idx in plan.groups.values():
        size = group_batch_size(len(idx), batch_size)
        hint: dict[str, bool] = {}
        for i in idx:
            for k, v in plan.runs[i].features.items():
                hint[k] = hint.get(k, False) or v
        todo = [i for i in idx if plan.runs[i].run_id not in done]
        for k in range(0, len(todo), size):
            chunk = [plan.runs[i] for i in todo[k:k + size]]
            tid = stable_hash(sorted(r.run_id for r in chunk))
            tasks.append(
                {
                    "task_id": tid,
                    "pad_to": size,
                    "features": hint,
                    "runs": [{"run_id": r.run_id, "scenario": r.scenario} for r in chunk],
                }
            )
    return tasks
