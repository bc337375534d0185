"""Sweep files: the pydantic schema of a sweep (TOML), its error, and reading one.

A sweep file names a base scenario, axes over any scenario field and a number of seeds;
the sweep is every combination (``mode = "grid"``, the default) or the axes taken side by
side (``mode = "zip"``), times the seeds::

    name = "snr_failures"
    base = "../paper/example1.toml"     # a scenario file, relative to this file; or a [base] table
    seeds = 20                          # seeds 0 ... 19 (or a list); each sets simulation.seed
    batch_size = 32                     # runs per task (default: chosen from the sweep and workers)

    [overrides.simulation]              # optional changes to the base, before the axes
    duration = 10.0

    [[axes]]
    field = "sensing.snr_db"            # a dotted scenario field
    values = [10, 20, 30]               # or linspace = [a, b, n], logspace = [a, b, n],
                                        # range = [a, b, step]

    [[axes]]
    field = "failed_robot"              # special: "none" or a 1-based robot number
    failure_time = 5.0                  # [s] (default: the base's first failure time, else 0)
    values = ["none", 1, 2, 3, 4, 5, 6]

The value ``"none"`` removes a field (its default applies). An axis may set several fields
at once (``field = ["a", "b"]``; each value a scalar for all or a list with one entry per
field). This module checks the file's own structure; that every axis names a scenario
field and every variant is a valid scenario is checked when the sweep is expanded
(:func:`phalanx.studies.sweep.plan.plan_sweep`).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from phalanx.errors import ScenarioError, pydantic_one_line

SPECIAL_AXES = ("failed_robot",)
"""Axis fields that are no scenario field: ``failed_robot`` sets the ``failures`` table."""
NONE = "none"
"""The axis value that removes a field (its default applies)."""
RESERVED_NAMES = ("seed", "run_id", "status", "scenario_hash", "scenario_settings",
                  "group")
"""Columns of the results table that no axis may be named."""
MAX_RUNS = 100_000
"""The most runs one sweep may have (checked before the sweep is expanded: planning
validates every run, about 0.4 ms and a few kB each)."""
MAX_EXPONENT = 308
"""The largest ``logspace`` exponent (10^308 is about the largest float)."""


class SweepError(ScenarioError):
    """A sweep file, or a sweep output folder, that cannot be used as given (one line)."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _tidy(x: float) -> float:
    return float(f"{x:.12g}")


_Finite = Annotated[float, Field(allow_inf_nan=False)]
_Count = Annotated[int, Field(ge=1, le=1_000_000)]


def _num(x: float) -> str:
    """A number as written in a sweep file (``300`` rather than ``300.0``)."""
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e16 else repr(float(x))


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
    linspace: tuple[_Finite, _Finite, _Count] | None = None
    logspace: tuple[_Finite, _Finite, _Count] | None = None
    range: tuple[_Finite, _Finite, _Finite] | None = None
    name: str | None = None
    failure_time: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = None

    @model_validator(mode="after")
    def _one_source(self):
        sources = ("values", "linspace", "logspace", "range")
        given = [k for k in sources if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                f"axis '{self.label}' needs exactly one of values, linspace, logspace, range "
                f"(got {', '.join(given) or 'none'})"
            )
        if self.range is not None:
            a, b, step = self.range
            if step == 0 or (b - a) / step <= 0:
                raise ValueError(
                    f"axis '{self.label}': range = [{a}, {b}, {step}] is empty: "
                    "check the step's sign"
                )
            if not math.isfinite((b - a) / step) or (b - a) / step > 1_000_000:
                raise ValueError(
                    f"axis '{self.label}': range = [{a}, {b}, {step}] has too many values: "
                    "use a larger step"
                )
            if self.size < 1:
                raise ValueError(
                    f"axis '{self.label}': range = [{a}, {b}, {step}] is empty: "
                    "use a smaller step"
                )
        if self.logspace is not None:
            a, b, n = self.logspace
            top = max(a, b) if n > 1 else a
            if top > MAX_EXPONENT:
                raise ValueError(
                    f"axis '{self.label}': logspace = [{_num(a)}, {_num(b)}, {n}] reaches "
                    f"10^{_num(top)}, beyond the largest float (about 1.8e308): keep the "
                    f"exponents at most {MAX_EXPONENT}"
                )
        if self.values is not None and not self.values:
            raise ValueError(f"axis '{self.label}': values is empty: give at least one value")
        fields = self.fields
        if len(set(fields)) != len(fields):
            raise ValueError(f"axis '{self.label}' names a field twice")
        if self.failure_time is not None and fields != ["failed_robot"]:
            raise ValueError(
                f"axis '{self.label}': failure_time is only for field = 'failed_robot'"
            )
        return self

    @property
    def fields(self) -> list[str]:
        """The dotted fields this axis sets."""
        return [self.field] if isinstance(self.field, str) else list(self.field)

    @property
    def size(self) -> int:
        """The number of values, without expanding them."""
        if self.values is not None:
            return len(self.values)
        if self.linspace is not None:
            return self.linspace[2]
        if self.logspace is not None:
            return self.logspace[2]
        a, b, step = self.range
        return max(0, math.ceil((b - a) / step - 1e-9))

    @property
    def label(self) -> str:
        """The axis' column name: ``name``, else its fields joined by ``+``."""
        return self.name or "+".join(self.fields)

    def expanded(self) -> list:
        """The axis' values as a list (``linspace``, ``logspace`` and ``range`` expanded).

        Returns
        -------
        list
            The values in order; floats rounded to 12 significant digits, a ``range`` of
            integer start and step as ints.
        """
        if self.values is not None:
            return list(self.values)
        try:
            if self.linspace is not None:
                a, b, n = self.linspace
                if n == 1:
                    return [_tidy(a)]
                # a (1 - t) + b t: no overflow of b - a for huge ends
                return [_tidy(a * (1 - k / (n - 1)) + b * (k / (n - 1))) for k in range(n)]
            if self.logspace is not None:
                a, b, n = self.logspace
                if n == 1:
                    return [_tidy(10.0**a)]
                return [_tidy(10.0 ** (a * (1 - k / (n - 1)) + b * (k / (n - 1))))
                        for k in range(n)]
            a, b, step = self.range
            vals = [a + k * step for k in range(self.size)]
            if all(float(x).is_integer() for x in (a, step)):
                return [int(v) for v in vals]
            return [_tidy(v) for v in vals]
        except OverflowError:
            kind = "linspace" if self.linspace else "logspace" if self.logspace else "range"
            spec = ", ".join(_num(x) for x in getattr(self, kind))
            raise SweepError(
                f"axis '{self.label}': {kind} = [{spec}] gives a value beyond the largest "
                "float (about 1.8e308): use smaller ends"
            ) from None


class SweepOutputs(_Strict):
    """What a sweep writes besides its metrics table.

    trajectories: also store downsampled trajectories per task (NetCDF), with
    ``trajectory_points`` samples per run; report: write the report at the end;
    extra_metrics: the controller's extra metrics (e.g. the H-infinity criterion) for runs
    that did not diverge (``ok``), for ``all`` or for ``none``
    (:func:`phalanx.studies.batch.member_metrics` says why).
    """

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
            if lab in RESERVED_NAMES:
                raise ValueError(
                    f"an axis may not be named '{lab}' (a column of the results): set name = ..."
                )
        if isinstance(self.seeds, list) and len(set(self.seeds)) != len(self.seeds):
            raise ValueError("seeds lists a seed twice")
        if self.mode == "zip" and self.axes:
            lens = {a.label: a.size for a in self.axes}
            if len(set(lens.values())) > 1:
                raise ValueError(
                    "mode = 'zip' needs axes of equal length, got "
                    + ", ".join(f"{k}: {v}" for k, v in lens.items())
                )
        return self

    @property
    def n_runs(self) -> int:
        """The number of runs, from the axes' sizes and the seeds, without expanding them."""
        seeds = self.seeds if isinstance(self.seeds, int) else len(self.seeds)
        if not self.axes:
            return seeds
        if self.mode == "zip":
            return self.axes[0].size * seeds
        return math.prod(a.size for a in self.axes) * seeds

    def size_text(self) -> str:
        """How the number of runs comes about, e.g. ``100 x 100 values x 20 seeds``."""
        seeds = self.seeds if isinstance(self.seeds, int) else len(self.seeds)
        if not self.axes:
            return f"{seeds} seeds"
        if self.mode == "zip":
            return f"{self.axes[0].size} zipped values x {seeds} seeds"
        return " x ".join(str(a.size) for a in self.axes) + f" values x {seeds} seeds"

    def check_size(self, source: str = "sweep") -> int:
        """The number of runs; more than :data:`MAX_RUNS` raises :class:`SweepError`.

        Parameters
        ----------
        source
            Where the sweep comes from, the start of the message.

        Returns
        -------
        int
            :attr:`n_runs`.
        """
        n = self.n_runs
        if n > MAX_RUNS:
            raise SweepError(
                f"{source}: the sweep has {self.size_text()} = {n} runs, more than the "
                f"{MAX_RUNS} one sweep may have: split it into sweeps of at most {MAX_RUNS} "
                "runs (fewer values or seeds each, each with its own --out)"
            )
        return n

    @property
    def seed_list(self) -> list[int]:
        """The seeds: ``0 ... seeds - 1`` for a number, else the list as given."""
        return list(range(self.seeds)) if isinstance(self.seeds, int) else list(self.seeds)


def read_toml(path: str | Path, what: str = "sweep") -> tuple[dict, str]:
    """Read a TOML file, every problem one :class:`SweepError` line.

    Parameters
    ----------
    path
        The file.
    what
        What the file should be, for the messages (``"sweep"``).

    Returns
    -------
    tuple of (dict, str)
        The parsed tables and the file's text.
    """
    path = Path(path)
    if not path.exists():
        raise SweepError(f"{path}: no such file: check the path")
    if path.is_dir():
        raise SweepError(f"{path}: is a folder, not a {what} file: give a .toml file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise SweepError(
            f"{path}: cannot read it ({e.__class__.__name__}): give a readable TOML file"
        ) from None
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"{path}: not valid TOML ({e}): fix the syntax") from None


def validate_sweep(data: dict | SweepFile, source: str = "sweep") -> SweepFile:
    """Check a sweep's structure against :class:`SweepFile`.

    Parameters
    ----------
    data
        The sweep's tables (as read from TOML), or a :class:`SweepFile` (returned as it is).
    source
        Where the sweep comes from, the start of every message.

    Returns
    -------
    SweepFile
        The validated sweep; the first problem raises :class:`SweepError` (one line).
    """
    if isinstance(data, SweepFile):
        return data
    if not isinstance(data, dict) or not data:
        raise SweepError(f"{source}: the sweep is empty: it needs at least base = ...")
    try:
        return SweepFile.model_validate(data)
    except ValidationError as e:
        first = e.errors()[0]
        loc = [p for p in first.get("loc", ()) if not str(p).startswith("function-")]
        if not loc and first.get("type") == "value_error":  # a check of the whole file
            msg = str(first.get("msg", "")).removeprefix("Value error, ")
            raise SweepError(f"{source}: {msg}") from None
        raise SweepError(pydantic_one_line(e, source)) from None
