"""Sweeps: many variants of one scenario, run in batches on dask.distributed, resumable.

A sweep file (TOML) names a base scenario, axes over any scenario field and a number of
seeds; the sweep is every combination (``mode = "grid"``, the default) or the axes taken
side by side (``mode = "zip"``), times the seeds::

    name = "snr_failures"
    base = "../paper/example1.toml"     # a scenario file, relative to this file; or a [base] table
    seeds = 20                          # seeds 0 ... 19 (or a list); each sets simulation.seed
    batch_size = 32                     # runs per task (default: chosen from the sweep and workers)

    [overrides.simulation]              # optional changes to the base, before the axes
    duration = 10.0

    [[axes]]
    field = "sensing.snr_db"            # a dotted scenario field
    values = [10, 20, 30]               # or linspace = [a, b, n], logspace = [a, b, n], range = [a, b, step]

    [[axes]]
    field = "failed_robot"              # special: "none" or a 1-based robot, failing at failure_time
    values = ["none", 1, 2, 3, 4, 5, 6]

Every variant is a validated :class:`~phalanx.config.scenario.Scenario` (built with
:func:`~phalanx.config.scenario.scenario_from_dict`, so errors read as for scenario files); a bad
axis name or value is one line before anything runs. The value ``"none"`` removes a field
(its default applies). An axis may set several fields at once (``field = ["a", "b"]``;
each value a scalar for all or a list with one entry per field).

The engine (:func:`run_sweep`): variants with the same static shape are grouped; each group
is cut into tasks of ``batch_size`` runs (padded to the same size so each worker process
compiles once per shape) that run as one ``jax.vmap`` call on a dask worker. The default
cluster is a :class:`distributed.LocalCluster` with one single-threaded worker process per
core, started and stopped here; ``scheduler="tcp://host:port"`` uses an existing cluster.
Workers enable ``jax_enable_x64`` themselves and share JAX's persistent compilation cache.

Output folder (only the driver writes; every file is written to a hidden temporary name and
renamed into place, so a killed sweep leaves no partial file)::

    DIR/sweep.toml                  the sweep file as given
    DIR/sweep.json                  manifest: name, axes, seeds, batch size, base hash, counts
    DIR/plan.parquet                one row per planned run: run_id, axis coordinates, seed
    DIR/metrics/part-<task>.parquet the metrics table, one part per finished task
    DIR/trajectories/batch-<task>.nc  downsampled trajectories (``[outputs] trajectories``)
    DIR/report/                     summary table and plots (:mod:`phalanx.studies.sweep.report`)

A row per run: ``run_id`` (a hash of the axis values and the seed), the axis coordinates,
``seed``, ``status`` (``ok``, ``non-finite state``, ``state out of bound`` or ``error``),
every metric of :mod:`phalanx.analysis.metrics` (``divergence`` flattened to ``divergence_*``),
``wall_time_s`` (the task's wall time, compilation included, over its runs) and the task's
``batch_id``, ``batch_size``, ``batch_wall_s``, ``compile_s``, ``worker``.
:func:`load_sweep` reads it as one pandas DataFrame or xarray Dataset.

``resume=True`` skips runs already in ``metrics/``. A worker that dies mid-task has its
task retried by the scheduler on another worker (``distributed.scheduler.allowed-failures``).

Test hooks (environment variables of the driver, for tests only):
``PHALANX_SWEEP_TEST_PAUSE_AFTER_PARTS=k`` makes the driver print
``phalanx-test-hook: paused after k parts`` on stderr after writing k parts and then sleep
forever (to be killed); ``PHALANX_SWEEP_TEST_KILL_WORKER_ONCE=PATH`` makes the first task that
finds no file at PATH create it and SIGKILL its own worker process.
"""

from __future__ import annotations

import copy
import difflib
import hashlib
import json
import math
import os
import signal
import socket
import sys
import time
import tomllib
import types
import typing
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from phalanx.errors import ScenarioError, pydantic_one_line

SPECIAL_AXES = ("failed_robot",)
NONE = "none"
DEFAULT_CACHE = "~/.cache/phalanx/jax"
FORMAT_VERSION = 1
HOOK_PAUSE = "PHALANX_SWEEP_TEST_PAUSE_AFTER_PARTS"
HOOK_KILL = "PHALANX_SWEEP_TEST_KILL_WORKER_ONCE"
STRING_COLUMNS = ("run_id", "status", "error", "divergence_cause", "batch_id", "worker")


class SweepError(ScenarioError):
    """A sweep file, or a sweep output folder, that cannot be used as given (one line)."""


# --- The sweep file -------------------------------------------------------------------


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Axis(_Strict):
    """One axis: a dotted scenario field (or a list of them) and its values.

    Give exactly one of ``values`` (any TOML values), ``linspace = [start, stop, num]``,
    ``logspace = [start_exponent, stop_exponent, num]`` (base 10) or
    ``range = [start, stop, step]`` (stop excluded). ``name``: the column name (default the
    field). ``failure_time`` [s]: for ``failed_robot`` only (default: the base's first
    failure time, else 0).
    """

    field: str | list[str]
    values: list[Any] | None = None
    linspace: tuple[float, float, Annotated[int, Field(ge=1, le=1_000_000)]] | None = None
    logspace: tuple[float, float, Annotated[int, Field(ge=1, le=1_000_000)]] | None = None
    range: tuple[float, float, float] | None = None
    name: str | None = None
    failure_time: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = None

    @model_validator(mode="after")
    def _one_source(self):
        given = [k for k in ("values", "linspace", "logspace", "range") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                f"axis '{self.label}' needs exactly one of values, linspace, logspace, range "
                f"(got {', '.join(given) or 'none'})"
            )
        if self.range is not None:
            a, b, step = self.range
            if step == 0 or (b - a) / step <= 0:
                raise ValueError(f"axis '{self.label}': range = [{a}, {b}, {step}] is empty: check the step's sign")
            if (b - a) / step > 1_000_000:
                raise ValueError(f"axis '{self.label}': range = [{a}, {b}, {step}] has too many values")
        if self.values is not None and not self.values:
            raise ValueError(f"axis '{self.label}': values is empty: give at least one value")
        fields = self.fields
        if len(set(fields)) != len(fields):
            raise ValueError(f"axis '{self.label}' names a field twice")
        if self.failure_time is not None and fields != ["failed_robot"]:
            raise ValueError(f"axis '{self.label}': failure_time is only for field = 'failed_robot'")
        return self

    @property
    def fields(self) -> list[str]:
        return [self.field] if isinstance(self.field, str) else list(self.field)

    @property
    def label(self) -> str:
        return self.name or "+".join(self.fields)

    def expanded(self) -> list:
        if self.values is not None:
            return list(self.values)
        if self.linspace is not None:
            a, b, n = self.linspace
            return [_tidy(a + (b - a) * k / (n - 1)) if n > 1 else _tidy(a) for k in range(n)]
        if self.logspace is not None:
            a, b, n = self.logspace
            return [_tidy(10.0 ** (a + (b - a) * k / (n - 1))) if n > 1 else _tidy(10.0**a) for k in range(n)]
        a, b, step = self.range
        n = math.ceil((b - a) / step - 1e-9)
        vals = [a + k * step for k in range(n)]
        if all(float(x).is_integer() for x in (a, step)):
            return [int(v) for v in vals]
        return [_tidy(v) for v in vals]


def _tidy(x: float) -> float:
    return float(f"{x:.12g}")


class SweepOutputs(_Strict):
    """trajectories: also store downsampled trajectories per task (NetCDF), with
    ``trajectory_points`` samples per run; report: write the report at the end;
    extra_metrics: the controller's extra metrics (e.g. the H-infinity criterion) for runs
    that did not diverge (``ok``), for ``all`` or for ``none``
    (:func:`phalanx.studies.batch.member_metrics` says why)."""

    trajectories: bool = False
    trajectory_points: Annotated[int, Field(ge=2, le=100_000)] = 101
    report: bool = True
    extra_metrics: Literal["ok", "all", "none"] = "ok"


class SweepFile(_Strict):
    """A whole sweep file (see the module docstring)."""

    name: str = "sweep"
    description: str = ""
    base: str | dict[str, Any]
    overrides: dict[str, Any] = Field(default_factory=dict)
    seeds: Annotated[int, Field(ge=1, le=10_000_000)] | list[Annotated[int, Field(ge=0)]] = 1
    seed_fields: list[str] | None = None
    mode: Literal["grid", "zip"] = "grid"
    axes: list[Axis] = Field(default_factory=list)
    batch_size: Annotated[int, Field(ge=1, le=100_000)] | None = None
    outputs: SweepOutputs = SweepOutputs()

    @model_validator(mode="after")
    def _consistent(self):
        labels = [a.label for a in self.axes]
        for lab in labels:
            if labels.count(lab) > 1:
                raise ValueError(f"two axes are named '{lab}': give each a distinct name")
            if lab in ("seed", "run_id", "status"):
                raise ValueError(f"an axis may not be named '{lab}' (a column of the results): set name = ...")
        if isinstance(self.seeds, list) and len(set(self.seeds)) != len(self.seeds):
            raise ValueError("seeds lists a seed twice")
        if self.mode == "zip" and self.axes:
            lens = {a.label: len(a.expanded()) for a in self.axes}
            if len(set(lens.values())) > 1:
                raise ValueError(
                    "mode = 'zip' needs axes of equal length, got "
                    + ", ".join(f"{k}: {v}" for k, v in lens.items())
                )
        return self

    @property
    def seed_list(self) -> list[int]:
        return list(range(self.seeds)) if isinstance(self.seeds, int) else list(self.seeds)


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


def check_field(path: str, base: dict) -> None:
    """Raise ValueError naming the problem if ``path`` is no scenario field."""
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


def _controller_classes():
    from phalanx.config.controllers import CONFIGS

    return list(CONFIGS.values())


def set_field(d: dict, path: str, value) -> None:
    """Set dotted ``path`` in the nested dict ``d`` (creating tables); ``"none"`` deletes it."""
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
                    f"value {value!r} has {len(value)} entries for {len(fields)} fields: give one per field or a scalar"
                )
            per = value
        else:
            per = [value] * len(fields)
    else:
        per = [value]
    for f, v in zip(fields, per):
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
    """One planned run: its id, its coordinates (column -> value), seed, scenario dict, group."""

    run_id: str
    coords: dict
    seed: int
    scenario: dict
    group: str
    features: dict = field(default_factory=dict)
    record_bytes: int = 0


@dataclass
class Plan:
    """A validated sweep: its runs in order, the axes' column names and values."""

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

    @property
    def size(self) -> int:
        return len(self.runs)

    def auto_batch_size(self, n_workers: int) -> int:
        """:func:`auto_batch_size` for this sweep on ``n_workers`` workers."""
        return auto_batch_size(self.size, n_workers, max((r.record_bytes for r in self.runs), default=0))


def _hash(obj, n: int = 16) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:n]


def run_id_of(coords_by_field: dict, seed: int) -> str:
    """Deterministic id of a run: a hash of its axis values (by field) and seed."""
    return _hash({"axes": coords_by_field, "seed": seed})


def _column_values(values: list) -> list:
    """Axis values as table cells: numbers, bools and strings stay; mixed or nested become strings."""
    if all(isinstance(v, bool) for v in values):
        return list(values)
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return list(values)
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return [float(v) for v in values]
    return [v if isinstance(v, str) else json.dumps(v) if isinstance(v, (list, dict)) else str(v) for v in values]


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
    return _hash(key, 12)


def scenario_features(s) -> dict:
    """The simulator's loop features a scenario needs, judged from the scenario alone (a
    hint that lets every batch of a sweep group compile the same loop; the worker widens it
    with what the built runs really need)."""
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


def _read_toml(path: Path, what: str) -> tuple[dict, str]:
    if not path.exists():
        raise SweepError(f"{path}: no such file: check the path")
    if path.is_dir():
        raise SweepError(f"{path}: is a folder, not a {what} file: give a .toml file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise SweepError(f"{path}: cannot read it ({e.__class__.__name__}): give a readable TOML file")
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"{path}: not valid TOML ({e}): fix the syntax")


def _validate(d: dict, source: str):
    """scenario_from_dict, its error re-raised as a SweepError with the same line."""
    from phalanx.config.scenario import scenario_from_dict

    try:
        return scenario_from_dict(d, source)
    except ScenarioError as e:
        raise SweepError(str(e)) from None


def load_sweep_file(path: str | Path) -> Plan:
    """Read, validate and expand a sweep file: see :func:`plan_sweep`."""
    p = Path(path)
    data, text = _read_toml(p, "sweep")
    return plan_sweep(data, source=str(p), root=p.parent, text=text)


def plan_sweep(data: dict | SweepFile, *, source: str = "sweep", root: str | Path = ".", text: str = "") -> Plan:
    """Validate a sweep (dict or :class:`SweepFile`) and expand it into runs.

    Every variant is validated with :func:`~phalanx.config.scenario.scenario_from_dict`; the first
    problem raises :class:`SweepError` with one line naming the axis, the value and the fix.
    """
    from phalanx.config.scenario import load_scenario_dict

    if isinstance(data, SweepFile):
        sw = data
    else:
        if not isinstance(data, dict) or not data:
            raise SweepError(f"{source}: the sweep is empty: it needs at least base = ...")
        try:
            sw = SweepFile.model_validate(data)
        except ValidationError as e:
            raise SweepError(pydantic_one_line(e, source)) from None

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
        seed_fields = ["simulation.seed"] + (["robots.random.seed"] if base_s.robots.random is not None else [])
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
                raise SweepError(f"{source}: axis '{ax.label}': no such scenario field: {e}") from None
        vals = ax.expanded()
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
            import itertools

            combos = list(itertools.product(*[range(len(values[a.label])) for a in axes]))
        else:
            combos = [(k,) * len(axes) for k in range(len(values[axes[0].label]))]
    else:
        combos = [()]
    n = len(combos) * len(seeds)
    if n > 10_000_000:
        raise SweepError(f"{source}: the sweep has {n} runs: that is too many for one sweep; split it")
    cells = {a.label: _column_values(values[a.label]) for a in axes}
    runs: list[RunSpec] = []
    groups: dict[str, list[int]] = {}
    seen: dict[str, dict] = {}
    for combo in combos:
        proto = copy.deepcopy(base)
        coords, by_field = {}, {}
        for ax, k in zip(axes, combo):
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
                    f"{source}: two runs have the same coordinates ({where or 'no axes'}, seed {seed}): "
                    "an axis lists a value twice"
                )
            seen[rid] = coords
            g = _static_group(s)
            groups.setdefault(g, []).append(len(runs))
            runs.append(RunSpec(rid, dict(coords), seed, d, g, scenario_features(s), record_bytes(s)))
    base_hash = _hash({"base": base_s.model_dump(mode="json"), "seed_fields": seed_fields})
    return Plan(sw, source, base, base_hash, [a.label for a in axes], values, seeds, runs, text, groups)


# --- Tasks ------------------------------------------------------------------------------


BATCH_MEMORY_BYTES = 512 * 2**20


def record_bytes(s) -> int:
    """A generous estimate of the memory one run's records take [bytes] (R x N x 64 floats)."""
    sim = s.simulation
    width = 8 if sim.dtype == "float64" else 4
    return (sim.n_steps // sim.record_every + 1) * s.robots.count * 64 * width


def auto_batch_size(n_runs: int, n_workers: int, bytes_per_run: int = 0) -> int:
    """Runs per task: about eight tasks per worker, between 4 and 32 runs, and at most
    what keeps a batch's records under :data:`BATCH_MEMORY_BYTES`.

    Each worker compiles once per shape whatever the number of tasks, so tasks need not be
    large: on CPU a batched run costs about as much as a single one (vmap buys little for
    a few robots; measured 0.22 s per 90 s Example III run at 16 per batch, 0.3 s at 53),
    and more tasks balance the workers, show progress sooner and make resume finer.
    """
    b = min(32, max(4, math.ceil(n_runs / (8 * max(1, n_workers)))))
    if bytes_per_run > 0:
        b = min(b, max(1, BATCH_MEMORY_BYTES // bytes_per_run))
    return int(b)


def group_batch_size(n_group: int, batch_size: int) -> int:
    """The batch size of a group: ``batch_size`` evened out over the group's tasks."""
    b = max(1, min(batch_size, n_group))
    tasks = math.ceil(n_group / b)
    return math.ceil(n_group / tasks)


def make_tasks(plan: Plan, batch_size: int, done: set[str] = frozenset()) -> list[dict]:
    """Tasks (dicts) for the runs of ``plan`` not in ``done``; each padded to its group's size."""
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
            tid = _hash(sorted(r.run_id for r in chunk))
            tasks.append(
                {
                    "task_id": tid,
                    "pad_to": size,
                    "features": hint,
                    "runs": [{"run_id": r.run_id, "scenario": r.scenario} for r in chunk],
                }
            )
    return tasks


def _flatten_metrics(m: dict) -> dict:
    out = {}
    for k, v in m.items():
        if k == "divergence":
            continue
        if isinstance(v, dict):
            for kk, vv in v.items():
                out[f"{k}_{kk}"] = vv
        else:
            out[k] = v
    div = m.get("divergence") or {}
    out["divergence_time_s"] = div.get("time_s", math.nan)
    out["divergence_robot"] = div.get("robot", math.nan)
    out["divergence_cause"] = div.get("cause")
    return out


def _downsample(built, tr, points: int) -> dict:
    import numpy as np

    from phalanx.analysis.metrics import lookahead_points, shape_error_series

    nv = max(int(tr.n_valid), 1)
    idx = np.unique(np.linspace(0, nv - 1, min(points, nv)).round().astype(int))
    idx = np.concatenate([idx, np.full(points - len(idx), idx[-1])]) if len(idx) < points else idx
    plant = np.asarray(tr.plant)[idx]
    z = lookahead_points(plant, np.asarray(built.system.robots.L))
    return {
        "t": np.asarray(tr.t)[idx],
        "x": plant[..., 0],
        "y": plant[..., 1],
        "theta": plant[..., 2],
        "potential": np.asarray(tr.potential)[idx],
        "shape_error": shape_error_series(z, built.system.formation.shape_pairs()),
    }


def _worker_setup(cache_dir: str | None) -> None:
    import jax

    from phalanx.sim import core as simulate  # noqa: F401 - sets its XLA flags before JAX's backend starts

    if not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    if cache_dir:
        from phalanx.studies.batch import enable_compilation_cache

        path = os.path.expanduser(cache_dir)
        try:
            os.makedirs(path, exist_ok=True)
            enable_compilation_cache(path)
        except OSError:
            pass  # no cache: compile as usual


def run_task(task: dict) -> dict:
    """Run one task on a worker: build its runs, batch them by exact signature, measure.

    Returns ``{"task_id", "rows", "trajectories", "worker", "wall_s", "compile_s"}``; a
    failure inside the task becomes rows with ``status = "error"`` (the task still counts).
    """
    t0 = time.perf_counter()
    _worker_setup(task.get("cache_dir"))
    from phalanx.studies import batch
    from phalanx.config.scenario import build, scenario_from_dict

    worker = f"{socket.gethostname()}:{os.getpid()}"
    hooks = task.get("hooks") or {}
    marker = hooks.get("kill_worker_once")
    if marker:
        try:
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            os.close(fd)
            os.kill(os.getpid(), signal.SIGKILL)
        except FileExistsError:
            pass
    rows: dict[str, dict] = {}
    trajs: list[dict] = []
    builts, ids = [], []
    for r in task["runs"]:
        try:
            builts.append(build(scenario_from_dict(r["scenario"], r["run_id"])))
            ids.append(r["run_id"])
        except Exception as e:  # noqa: BLE001 - recorded in the row, the sweep goes on
            rows[r["run_id"]] = {"status": "error", "error": _one_line(e)}
    compile_s = 0.0
    points = task.get("trajectory_points")
    for idx in batch.group_by_signature(builts).values():
        sub = [builts[i] for i in idx]
        try:
            res = batch.run_batch(sub, pad_to=task.get("pad_to"), keep_trajectories=bool(points),
                                  features_hint=task.get("features"),
                                  extra_metrics=task.get("extra_metrics", "ok"))
        except Exception as e:  # noqa: BLE001
            for i in idx:
                rows[ids[i]] = {"status": "error", "error": _one_line(e)}
            continue
        compile_s += res.compile_s
        for j, i in enumerate(idx):
            rows[ids[i]] = _flatten_metrics(res.metrics[j])
        if points:
            samples = [_downsample(sub[j], res.trajectories[j], points) for j in range(len(sub))]
            block = {k: _stack([s[k] for s in samples]) for k in samples[0]}
            block["run_id"] = [ids[i] for i in idx]
            block["status"] = [res.metrics[j]["status"] for j in range(len(sub))]
            trajs.append(block)
    wall = time.perf_counter() - t0
    ordered = []
    for r in task["runs"]:
        row = {"run_id": r["run_id"], **rows[r["run_id"]]}
        row["wall_time_s"] = row.get("wall_time_s", wall / len(task["runs"]))
        ordered.append(row)
    return {
        "task_id": task["task_id"],
        "rows": ordered,
        "trajectories": trajs,
        "worker": worker,
        "wall_s": wall,
        "compile_s": compile_s,
    }


def _stack(arrs):
    import numpy as np

    return np.stack(arrs)


def _one_line(e: Exception) -> str:
    msg = " ".join(str(e).split()) or e.__class__.__name__
    return f"{e.__class__.__name__}: {msg}"[:500]


# --- Output folder ----------------------------------------------------------------------


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: Path, write: Callable[[Path], None]) -> Path:
    """Write ``path`` through a hidden temporary file in the same folder and rename it into
    place: readers see the old file or the whole new one, never part of it."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    _fsync_dir(path.parent)
    return path


def _write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda p: p.write_text(text))


def _rows_frame(rows: list[dict], plan: Plan, by_id: dict[str, RunSpec], extra: dict):
    import pandas as pd

    recs = []
    for row in rows:
        spec = by_id[row["run_id"]]
        rec = {"run_id": row["run_id"], **spec.coords, "seed": spec.seed, "status": row.get("status", "error")}
        rec.update({k: v for k, v in row.items() if k not in rec})
        rec.update(extra)
        recs.append(rec)
    df = pd.DataFrame.from_records(recs)
    for c in STRING_COLUMNS + ("error",):
        if c not in df:
            df[c] = None
    for c in df.columns:
        if c in STRING_COLUMNS:
            df[c] = df[c].astype("str")
        elif c in plan.axes or c == "seed":
            continue
        elif df[c].dtype == object:
            try:
                df[c] = df[c].astype(float)
            except (TypeError, ValueError):
                df[c] = df[c].astype("str")
    return df


def write_part(out: Path, result: dict, plan: Plan, by_id: dict[str, RunSpec]) -> Path:
    """Write one finished task: its trajectories (if any) first, then its metrics part."""
    tid = result["task_id"]
    if result.get("trajectories"):
        tdir = out / "trajectories"
        tdir.mkdir(exist_ok=True)
        for k, block in enumerate(result["trajectories"]):
            name = f"batch-{tid}.nc" if len(result["trajectories"]) == 1 else f"batch-{tid}-{k}.nc"
            ds = _trajectory_dataset(block)
            atomic_write(tdir / name, lambda p, ds=ds: ds.to_netcdf(p, engine="h5netcdf"))
    extra = {
        "batch_id": tid,
        "batch_size": len(result["rows"]),
        "batch_wall_s": float(result["wall_s"]),
        "compile_s": float(result["compile_s"]),
        "worker": result["worker"],
    }
    df = _rows_frame(result["rows"], plan, by_id, extra)
    mdir = out / "metrics"
    mdir.mkdir(exist_ok=True)
    return atomic_write(mdir / f"part-{tid}.parquet", lambda p: df.to_parquet(p, index=False))


def _trajectory_dataset(block: dict):
    import numpy as np
    import xarray as xr

    n_robot = block["x"].shape[-1]
    return xr.Dataset(
        {
            "t": (("run", "sample"), block["t"], {"units": "s"}),
            "x": (("run", "sample", "robot"), block["x"], {"units": "m"}),
            "y": (("run", "sample", "robot"), block["y"], {"units": "m"}),
            "theta": (("run", "sample", "robot"), block["theta"], {"units": "rad"}),
            "potential": (("run", "sample"), block["potential"]),
            "shape_error": (("run", "sample"), block["shape_error"], {"units": "m"}),
            "status": (("run",), np.asarray(block["status"], dtype=str)),
        },
        coords={"run": np.asarray(block["run_id"], dtype=str), "robot": np.arange(1, n_robot + 1)},
    )


def _part_files(out: Path) -> list[Path]:
    return sorted((out / "metrics").glob("part-*.parquet"))


def completed_runs(out: Path, *, repair: bool = False) -> dict[str, str]:
    """run_id -> batch_id of every run in DIR's metrics parts.

    With ``repair``: remove leftover temporary files, move unreadable parts to
    ``metrics/unreadable/`` (their runs are run again) and drop trajectory files of tasks
    that have no metrics part.
    """
    import pyarrow.parquet as pq

    out = Path(out)
    done: dict[str, str] = {}
    if repair:
        for sub in ("metrics", "trajectories", "report", "."):
            for tmp in (out / sub).glob(".*.tmp"):
                tmp.unlink(missing_ok=True)
    parts = set()
    for p in _part_files(out):
        try:
            ids = pq.read_table(p, columns=["run_id"]).column("run_id").to_pylist()
        except Exception:  # noqa: BLE001 - any reader failure means the part is unusable
            if not repair:
                raise SweepError(f"{p}: unreadable metrics part: run phalanx sweep --resume to repair")
            bad = out / "metrics" / "unreadable"
            bad.mkdir(exist_ok=True)
            os.replace(p, bad / p.name)
            continue
        tid = p.stem.removeprefix("part-")
        parts.add(tid)
        for r in ids:
            if r in done:
                raise SweepError(f"{out}: run {r} is in two parts ({done[r]}, {tid}): remove one of them")
            done[r] = tid
    if repair and (out / "trajectories").is_dir():
        for f in (out / "trajectories").glob("batch-*.nc"):
            tid = f.stem.removeprefix("batch-").split("-")[0]
            if tid not in parts:
                f.unlink()
    return done


def _manifest(plan: Plan, batch_size: int, extra: dict | None = None) -> dict:
    from phalanx._version import __version__

    axes = []
    for a in plan.sweep.axes:
        axes.append({"name": a.label, "field": a.field, "values": plan.axis_values[a.label]})
    m = {
        "format_version": FORMAT_VERSION,
        "name": plan.sweep.name,
        "description": plan.sweep.description,
        "source": plan.source,
        "phalanx_version": __version__,
        "base_hash": plan.base_hash,
        "mode": plan.sweep.mode,
        "axes": axes,
        "seeds": plan.seeds,
        "n_runs": plan.size,
        "batch_size": batch_size,
        "groups": {g: len(v) for g, v in plan.groups.items()},
        "trajectories": plan.sweep.outputs.trajectories,
    }
    if extra:
        m.update(extra)
    return m


def _write_plan(out: Path, plan: Plan) -> None:
    import pandas as pd

    df = pd.DataFrame.from_records(
        [{"run_id": r.run_id, **r.coords, "seed": r.seed, "group": r.group} for r in plan.runs]
    )
    atomic_write(out / "plan.parquet", lambda p: df.to_parquet(p, index=False))


def read_manifest(out: Path) -> dict:
    p = Path(out) / "sweep.json"
    if not p.exists():
        raise SweepError(f"{out}: not a sweep output folder (no sweep.json): give the --out folder of phalanx sweep")
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SweepError(f"{p}: unreadable manifest ({e.__class__.__name__}): rerun the sweep into a new folder")


def prepare_output(out: Path, plan: Plan, *, resume: bool) -> dict[str, str]:
    """Check and prepare DIR; returns the runs already done (empty unless resuming)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out {out}: is a file: give a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics").mkdir(exist_ok=True)
    except OSError as e:
        raise SweepError(f"--out {out}: cannot create the folder ({e.strerror}): choose a writable path")
    if not os.access(out, os.W_OK):
        raise SweepError(f"--out {out}: the folder is not writable: choose a writable path")
    has_parts = bool(_part_files(out))
    if has_parts and not resume:
        raise SweepError(
            f"--out {out}: already holds results of a sweep: add --resume to continue it, "
            "or give another --out"
        )
    done: dict[str, str] = {}
    if resume and (out / "sweep.json").exists():
        old = read_manifest(out)
        if old.get("base_hash") != plan.base_hash:
            raise SweepError(
                f"--out {out}: its sweep has another base scenario (or seed fields) than {plan.source}: "
                "resume with the same sweep file, or give another --out"
            )
        done = completed_runs(out, repair=True)
        ids = {r.run_id for r in plan.runs}
        extra = [r for r in done if r not in ids]
        if extra:
            raise SweepError(
                f"--out {out}: holds {len(extra)} runs that {plan.source} does not define (its axes or "
                "seeds changed): resume with the same sweep file, or give another --out"
            )
    elif resume:
        done = completed_runs(out, repair=True)
    return done


# --- Engine -------------------------------------------------------------------------------


class Progress:
    """Runs done, rate and ETA on stderr: one line per finished task (rewritten on a TTY).

    The rate is the workers' throughput: ``workers`` x runs / busy seconds of the finished
    tasks, compilation left out (the first tasks carry it, and tasks finish in bursts, so
    the plain rate since the start is far off early on); without busy times, the rate
    since the first finished task.
    """

    def __init__(self, total: int, done: int, quiet: bool, stream=None, workers: int = 1):
        self.total, self.done, self.new = total, done, 0
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.workers = workers
        self.t0 = time.perf_counter()
        self.t_first: float | None = None
        self.n_first = 0
        self.busy_runs = 0
        self.busy_s = 0.0
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.issues = 0

    def rate(self) -> float:
        """Runs per second expected from here on."""
        if self.busy_s > 0:
            return self.workers * self.busy_runs / self.busy_s
        now = time.perf_counter()
        if self.t_first is not None and self.new > self.n_first and now - self.t_first > 1e-3:
            return (self.new - self.n_first) / (now - self.t_first)
        el = now - self.t0
        return self.new / el if el > 0 else float("nan")

    def update(self, n: int, issues: int = 0, busy_s: float | None = None) -> None:
        """n runs finished (issues of them diverged or failed), in a task that computed for
        busy_s seconds (compilation excluded)."""
        self.done += n
        self.new += n
        self.issues += issues
        if busy_s is not None and busy_s > 0:
            self.busy_runs += n
            self.busy_s += busy_s
        if self.t_first is None:
            self.t_first, self.n_first = time.perf_counter(), self.new
        if self.quiet:
            return
        el = time.perf_counter() - self.t0
        rate = self.rate()
        left = self.total - self.done
        eta = left / rate if rate > 0 else float("inf")
        line = (
            f"sweep: {self.done}/{self.total} runs ({100 * self.done / max(self.total, 1):.0f} %), "
            f"{rate:.2f} runs/s, elapsed {_fmt_s(el)}, ETA {_fmt_s(eta)}"
            + (f", {self.issues} diverged or failed" if self.issues else "")
        )
        if self.tty:
            self.stream.write("\r" + line.ljust(100) + ("\n" if left == 0 else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def say(self, msg: str) -> None:
        if not self.quiet:
            if self.tty:
                self.stream.write("\r" + " " * 100 + "\r")
            self.stream.write(msg + "\n")
            self.stream.flush()


def _fmt_s(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = round(s)
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


def _check_address(addr: str) -> str:
    if "://" not in addr:
        if ":" not in addr:
            raise SweepError(f"--scheduler {addr}: give the scheduler's address as tcp://HOST:PORT")
        addr = "tcp://" + addr
    scheme = addr.split("://", 1)[0]
    if scheme not in ("tcp", "tls", "ucx", "inproc", "ws", "wss"):
        raise SweepError(f"--scheduler {addr}: unknown protocol '{scheme}': use tcp://HOST:PORT")
    return addr


class _Engine:
    """A dask client on a fresh LocalCluster (started and stopped here) or an existing one."""

    def __init__(self, scheduler: str | None, workers: int | None, quiet: bool):
        self.scheduler, self.workers, self.quiet = scheduler, workers, quiet
        self.cluster = self.client = None

    def __enter__(self):
        import logging

        from distributed import Client, LocalCluster

        if self.scheduler:
            addr = _check_address(self.scheduler)
            try:
                self.client = Client(addr, timeout="20s")
            except (OSError, TimeoutError) as e:
                raise SweepError(
                    f"--scheduler {addr}: cannot connect ({e.__class__.__name__}): start one with "
                    "`dask scheduler` and `dask worker ADDRESS`, or leave --scheduler out for a local cluster"
                ) from None
        else:
            n = self.workers or os.cpu_count() or 1
            self.cluster = LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                silence_logs=logging.ERROR if self.quiet else logging.WARNING,
            )
            self.client = Client(self.cluster)
        return self

    def n_workers(self) -> int:
        if self.cluster is not None:
            return len(self.cluster.workers) or 1
        try:
            self.client.wait_for_workers(1, timeout=60)
        except (TimeoutError, OSError):
            raise SweepError(f"--scheduler {self.scheduler}: the cluster has no workers: start some with `dask worker`")
        return max(1, len(self.client.scheduler_info(n_workers=-1).get("workers", {})))

    def __exit__(self, *exc):
        try:
            if self.client is not None:
                self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()


@dataclass
class SweepOutcome:
    """What :func:`run_sweep` did: folder, sizes, timing, problems, report files."""

    out: Path
    n_runs: int
    n_before: int
    n_new: int
    wall_s: float
    failed_tasks: list[str]
    n_diverged: int = 0
    n_error: int = 0
    report: list[Path] = field(default_factory=list)

    @property
    def runs_per_s(self) -> float:
        return self.n_new / self.wall_s if self.wall_s > 0 else float("nan")


def run_sweep(
    sweep: str | Path | Plan,
    out: str | Path,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    batch_size: int | None = None,
    resume: bool = False,
    quiet: bool = False,
    report: bool | None = None,
    cache_dir: str | None = DEFAULT_CACHE,
    stream=None,
) -> SweepOutcome:
    """Run a sweep into folder ``out`` (see the module docstring for the layout).

    scheduler: address of an existing dask scheduler (default: a local cluster with
    ``workers`` processes, one per core). batch_size: runs per task (default: the sweep
    file's, else :func:`auto_batch_size`; a resumed sweep keeps its first batch size).
    report: write the report at the end (default: the sweep file's ``outputs.report``).
    cache_dir: JAX's persistent compilation cache on the workers (None: off).
    """
    t_start = time.perf_counter()
    plan = sweep if isinstance(sweep, Plan) else load_sweep_file(sweep)
    out = Path(out)
    if workers is not None and workers < 1:
        raise SweepError(f"--workers {workers}: give at least 1")
    if batch_size is not None and batch_size < 1:
        raise SweepError(f"--batch-size {batch_size}: give at least 1")
    if scheduler:
        _check_address(scheduler)
    done = prepare_output(out, plan, resume=resume)
    progress = Progress(plan.size, len(done), quiet, stream)
    by_id = {r.run_id: r for r in plan.runs}
    failed: list[str] = []
    hooks = {}
    if os.environ.get(HOOK_KILL):
        hooks["kill_worker_once"] = os.environ[HOOK_KILL]
    pause_after = int(os.environ.get(HOOK_PAUSE, "0") or 0)
    old_bs = None
    if resume and (out / "sweep.json").exists():
        old_bs = read_manifest(out).get("batch_size")
    if plan.sweep_text:
        _write_text(out / "sweep.toml", plan.sweep_text)
    _write_plan(out, plan)
    todo = plan.size - len(done)
    if todo == 0:
        progress.say(f"sweep: all {plan.size} runs are done in {out}")
        bs = batch_size or old_bs or plan.sweep.batch_size or plan.auto_batch_size(workers or 1)
        _write_text(out / "sweep.json", json.dumps(_manifest(plan, bs, {"complete": True}), indent=2) + "\n")
    else:
        progress.say(
            f"sweep {plan.sweep.name}: {plan.size} runs"
            + (f" ({len(done)} done, {todo} to run)" if done else "")
            + f", {len(plan.groups)} shape group(s); starting "
            + (f"scheduler {scheduler}" if scheduler else f"a local cluster of {workers or os.cpu_count()} workers")
        )
        with _Engine(scheduler, workers, quiet) as eng:
            n_workers = eng.n_workers()
            progress.workers = n_workers
            bs = batch_size or old_bs or plan.sweep.batch_size or plan.auto_batch_size(n_workers)
            _write_text(out / "sweep.json", json.dumps(_manifest(plan, bs, {"complete": False}), indent=2) + "\n")
            tasks = make_tasks(plan, bs, set(done))
            progress.say(f"sweep: {len(tasks)} tasks of up to {bs} runs on {n_workers} workers")
            nonce = uuid.uuid4().hex[:8]
            points = plan.sweep.outputs.trajectory_points if plan.sweep.outputs.trajectories else None
            futures = []
            for i, t in enumerate(tasks):
                t.update({"cache_dir": cache_dir, "hooks": hooks, "trajectory_points": points,
                          "extra_metrics": plan.sweep.outputs.extra_metrics})
                futures.append(
                    eng.client.submit(run_task, t, key=f"phalanx-sweep-{t['task_id']}-{nonce}",
                                      pure=False, priority=-i)
                )
            from distributed import as_completed

            written = 0
            try:
                for fut in as_completed(futures):
                    try:
                        res = fut.result()
                    except Exception as e:  # noqa: BLE001 - a task that failed for good
                        failed.append(_one_line(e))
                        progress.say(f"sweep: a task failed for good ({_one_line(e)}): its runs are left for --resume")
                        fut.release()
                        continue
                    fut.release()
                    write_part(out, res, plan, by_id)
                    written += 1
                    bad = sum(1 for r in res["rows"] if r.get("status") != "ok")
                    progress.update(len(res["rows"]), bad, res["wall_s"] - res["compile_s"])
                    if pause_after and written >= pause_after:
                        sys.stderr.write(f"phalanx-test-hook: paused after {written} parts\n")
                        sys.stderr.flush()
                        while True:
                            time.sleep(3600)
            except KeyboardInterrupt:
                progress.say(f"sweep: interrupted; {progress.done} of {plan.size} runs are in {out}: "
                             "continue with --resume")
                raise
        complete = not failed
        _write_text(out / "sweep.json", json.dumps(_manifest(plan, bs, {"complete": complete}), indent=2) + "\n")
    wall = time.perf_counter() - t_start
    outcome = SweepOutcome(out, plan.size, len(done), progress.new, wall, failed)
    df = load_sweep(out)
    outcome.n_diverged = int((df["status"].isin(["non-finite state", "state out of bound"])).sum()) if len(df) else 0
    outcome.n_error = int((df["status"] == "error").sum()) if len(df) else 0
    if report if report is not None else plan.sweep.outputs.report:
        from phalanx.studies.sweep.report import write_report

        outcome.report = write_report(out)
    progress.say(
        f"sweep: {len(df)}/{plan.size} runs in {out} ({outcome.n_new} new in {_fmt_s(wall)}, "
        f"{outcome.runs_per_s:.2f} runs/s; {outcome.n_diverged} diverged, {outcome.n_error} errors)"
    )
    return outcome


# --- Loading ----------------------------------------------------------------------------


def load_sweep(out: str | Path, kind: Literal["pandas", "xarray"] = "pandas"):
    """A sweep's results in one object: a pandas DataFrame (a row per run, in plan order) or,
    with ``kind="xarray"``, an xarray Dataset with the axes and ``seed`` as dimensions
    (``run`` for a zip sweep), one variable per column."""
    import pandas as pd

    out = Path(out)
    if not out.is_dir():
        raise SweepError(f"{out}: no such folder: give the --out folder of phalanx sweep")
    if not (out / "metrics").is_dir():
        raise SweepError(f"{out}: not a sweep output folder (no metrics/): give the --out folder of phalanx sweep")
    parts = []
    for p in _part_files(out):
        try:
            parts.append(pd.read_parquet(p))
        except Exception as e:  # noqa: BLE001
            raise SweepError(f"{p}: unreadable metrics part ({e.__class__.__name__}): run phalanx sweep --resume to repair")
    df = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame({"run_id": pd.Series([], dtype="str"),
                                                                         "status": pd.Series([], dtype="str")})
    if (out / "plan.parquet").exists() and len(df):
        order = pd.read_parquet(out / "plan.parquet", columns=["run_id"])["run_id"]
        rank = {r: i for i, r in enumerate(order)}
        df = df.assign(_rank=df["run_id"].map(rank)).sort_values("_rank", kind="stable").drop(columns="_rank")
        df = df.reset_index(drop=True)
    if kind == "pandas":
        return df
    if kind != "xarray":
        raise SweepError(f"kind = {kind!r}: use 'pandas' or 'xarray'")
    man = read_manifest(out)
    axes = [a["name"] for a in man.get("axes", [])]
    if man.get("mode") == "zip" or not axes:
        idx = ["seed"] if not axes else None
        if idx:
            return df.set_index("seed").to_xarray()
        return df.rename_axis("run").to_xarray().set_coords([*axes, "run_id"])
    return df.set_index([*axes, "seed"]).to_xarray()
