"""What a run writes: an explicit plan of its outputs, and the one function that writes it.

A plan (:class:`OutputPlan`) is a tuple of pieces, each a small frozen dataclass saying
what to write:

===================  ================  =====================================================
piece                file              what
===================  ================  =====================================================
:class:`Metrics`     ``metrics.json``  the metrics dict, strict JSON (NaN and inf as null)
:class:`NetCDF`      ``result.nc``     the run's Dataset (layout: :mod:`phalanx.io.results`)
:class:`Figure`      ``NAME.FMT``      one figure of :data:`phalanx.io.plotting.FIGURES`
:class:`Animation`   ``animation.gif`` the full animation (:func:`phalanx.io.animation.animate`)
:class:`ReportAnimation`  (none)       the report's preview GIF, as bytes
:class:`Report`      ``report.html``   the report page, showing the plan's figures and the
                                       preview GIF (:func:`phalanx.io.report.write_report`)
===================  ================  =====================================================

:func:`plan_outputs` makes the plan of a scenario's ``[outputs]``; :func:`write_outputs`
writes a plan (or the part of it that nobody else has written) into a folder. Pieces are
values: equal when they say the same thing, hashable (``done`` dicts are keyed by them)
and picklable (a helper process can be handed some of them, see
:mod:`phalanx.cli.render_worker`).

This module imports nothing heavy: matplotlib, xarray and h5netcdf are imported by the
writers of the pieces that need them (:func:`import_writers` imports them ahead).

>>> plan = plan_outputs(scenario.outputs, source="ex1.toml")     # doctest: +SKIP
>>> done = write_outputs(result, plan, "out/ex1")                # doctest: +SKIP
>>> done[NetCDF()]                                               # doctest: +SKIP
PosixPath('out/ex1/result.nc')
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

#: the figures a run can have, in the order they are written: the keys of
#: :data:`phalanx.io.plotting.FIGURES`, named here so that planning imports no matplotlib
FIGURE_NAMES = ("trajectory", "potential", "shape_error", "distances", "inputs", "speeds",
                "controller")
#: file formats of the figures
FIGURE_FORMATS = ("png", "svg", "pdf")


@dataclass(frozen=True)
class Piece:
    """One output of a run (a base class: use one of its subclasses)."""

    @property
    def file(self) -> str | None:
        """The name of the file this piece writes in the output folder (None: none)."""
        return None

    @property
    def needs(self) -> tuple[Piece, ...]:
        """The pieces whose outputs this one uses; they are written before it."""
        return ()


@dataclass(frozen=True)
class Metrics(Piece):
    """``metrics.json``: the run's metrics (:meth:`phalanx.io.results.Result.write_metrics`)."""

    @property
    def file(self) -> str:
        return "metrics.json"


@dataclass(frozen=True)
class NetCDF(Piece):
    """``result.nc``: the run's Dataset with its metrics
    (:meth:`phalanx.io.results.Result.save`)."""

    @property
    def file(self) -> str:
        return "result.nc"


@dataclass(frozen=True)
class Figure(Piece):
    """``NAME.FMT``: one figure of the run.

    Parameters
    ----------
    name : str
        One of :data:`FIGURE_NAMES`.
    fmt : str
        ``png``, ``svg`` or ``pdf``.
    """

    name: str
    fmt: str = "png"

    @property
    def file(self) -> str:
        return f"{self.name}.{self.fmt}"


@dataclass(frozen=True)
class Animation(Piece):
    """``animation.gif``: the full animation of the run (default settings of
    :func:`phalanx.io.animation.animate`)."""

    @property
    def file(self) -> str:
        return "animation.gif"


@dataclass(frozen=True)
class ReportAnimation(Piece):
    """The preview GIF embedded in the report (:func:`phalanx.io.report.report_animation`):
    written to no file, its value is the GIF's bytes."""


@dataclass(frozen=True)
class Report(Piece):
    """``report.html``: the run's report page.

    Parameters
    ----------
    figures : tuple of Figure, or None
        The figures the page shows, read from their files (written before the page);
        None: the page draws its own.
    source : str or None
        The scenario file's path, shown on the page.
    """

    figures: tuple[Figure, ...] | None = None
    source: str | None = None

    @property
    def file(self) -> str:
        return "report.html"

    @property
    def needs(self) -> tuple[Piece, ...]:
        return (*(self.figures or ()), ReportAnimation())


@dataclass(frozen=True)
class OutputPlan:
    """The outputs of a run, in the order they are written.

    Parameters
    ----------
    pieces : tuple of Piece
        Each piece once; a piece's :attr:`Piece.needs` that are in the plan come before it.
    """

    pieces: tuple[Piece, ...] = ()

    def __iter__(self) -> Iterator[Piece]:
        return iter(self.pieces)

    def __len__(self) -> int:
        return len(self.pieces)

    def __contains__(self, piece: object) -> bool:
        return piece in self.pieces

    def only(self, keep: Callable[[Piece], bool]) -> OutputPlan:
        """The plan of the pieces for which ``keep(piece)`` is true, in this plan's order."""
        return OutputPlan(tuple(p for p in self.pieces if keep(p)))

    def without(self, pieces: Iterable[Piece]) -> OutputPlan:
        """This plan less ``pieces``, in this plan's order."""
        drop = set(pieces)
        return self.only(lambda p: p not in drop)

    @property
    def files(self) -> tuple[str, ...]:
        """The names of the files the plan writes, in order."""
        return tuple(p.file for p in self.pieces if p.file is not None)


def plan_outputs(outputs, *, fmt: str = "png", source: str | None = None) -> OutputPlan:
    """The plan of what ``phalanx run`` writes for a scenario.

    metrics.json and result.nc always; the seven figures of :data:`FIGURE_NAMES` with
    ``outputs.plots``; animation.gif with ``outputs.animation``; the report's preview GIF
    and report.html (showing the figures when there are any) with ``outputs.report``.

    Parameters
    ----------
    outputs : phalanx.config.scenario.Outputs
        A scenario's ``[outputs]`` (``plots``, ``animation``, ``report``: bools).
    fmt : str
        Format of the figures (``png``, ``svg`` or ``pdf``).
    source : str or None
        The scenario file's path, shown in the report.

    Returns
    -------
    OutputPlan
    """
    if fmt not in FIGURE_FORMATS:
        raise ValueError(f"figure format {fmt!r}: use one of {', '.join(FIGURE_FORMATS)}")
    figures = tuple(Figure(name, fmt) for name in FIGURE_NAMES) if outputs.plots else ()
    pieces: list[Piece] = [Metrics(), NetCDF(), *figures]
    if outputs.animation:
        pieces.append(Animation())
    if outputs.report:
        pieces += [ReportAnimation(), Report(figures if outputs.plots else None, source)]
    return OutputPlan(tuple(pieces))


def write_piece(result, piece: Piece, out_dir: Path, done: dict | None = None):
    """Write one piece of a run's outputs into a folder.

    Parameters
    ----------
    result : phalanx.io.results.Result
        The run.
    piece : Piece
        What to write.
    out_dir : Path
        The output folder (it exists).
    done : dict or None
        {piece: value} of the pieces written already: a :class:`Report` takes its figures'
        paths and the preview GIF from there (missing ones: drawn for the page).

    Returns
    -------
    Path, bytes or None
        The file's path; None for a figure the run has no data for (``controller``
        without diagnostics); the GIF's bytes for a :class:`ReportAnimation`.
    """
    out_dir = Path(out_dir)
    done = {} if done is None else done
    if isinstance(piece, Metrics):
        return result.write_metrics(out_dir / piece.file)
    if isinstance(piece, NetCDF):
        return result.save(out_dir / piece.file)
    if isinstance(piece, Figure):
        if piece.name not in FIGURE_NAMES:
            raise ValueError(
                f"figure {piece.name!r}: no such figure: use one of {', '.join(FIGURE_NAMES)}"
            )
        from phalanx.io.plotting import write_all_figures

        return write_all_figures(result.dataset, out_dir, piece.fmt, names=[piece.name]).get(
            piece.name
        )
    if isinstance(piece, Animation):
        from phalanx.io.animation import animate

        animate(result, out_dir / piece.file)
        return out_dir / piece.file
    if isinstance(piece, ReportAnimation):
        from phalanx.io.report import report_animation

        return report_animation(result)
    if isinstance(piece, Report):
        from phalanx.io.report import write_report

        figures = None
        if piece.figures is not None:
            figures = {f.name: done[f] for f in piece.figures if done.get(f) is not None}
        return write_report(
            result,
            out_dir,
            figures=figures,
            animation=done.get(ReportAnimation(), True),
            source=piece.source,
        )
    raise ValueError(f"output piece {piece!r}: not a piece of phalanx.io.outputs")


class Helpers(Protocol):
    """Other processes sharing the writing (:class:`phalanx.cli.render_worker.RenderPool`)."""

    def submit(self, result, plan: OutputPlan, out_dir: Path) -> OutputPlan:
        """Hand the helpers their share; returns the rest, for the caller to write."""

    def collect(self) -> dict:
        """{piece: value} of every piece the helpers wrote; waits for them."""


def write_outputs(
    result,
    plan: OutputPlan,
    out_dir: str | Path,
    *,
    done: dict | None = None,
    errors: dict | None = None,
    helpers: Helpers | None = None,
    on_stage: Callable[[str], Any] | None = None,
) -> dict:
    """Write a run's outputs as planned.

    Every piece of ``plan`` not in ``done`` is written, in the plan's order. With
    ``helpers``, they are handed their share first and this process writes the rest;
    what they do not deliver (they failed, or died) is written here afterwards. A
    piece that :attr:`Piece.needs` others is written once they are all written.
    result.nc (when planned) is written also when another piece fails here: the error
    is raised after it.

    Parameters
    ----------
    result : phalanx.io.results.Result
        The run.
    plan : OutputPlan
        What to write.
    out_dir : str or Path
        The output folder (it exists).
    done : dict or None
        {piece: value} of what is written already; updated in place with every piece
        written here.
    errors : dict or None
        When given, a piece that fails is recorded here ({piece: "Type: message"}) and
        the others are written; when None, the first failure is raised.
    helpers : Helpers or None
        Other processes sharing the work.
    on_stage : callable or None
        Told (``on_stage(text)``) what is being written, for a progress display.

    Returns
    -------
    dict
        ``done``: {piece: the value of :func:`write_piece`}.
    """
    out_dir = Path(out_dir)
    done = {} if done is None else done
    stage = on_stage or (lambda text: None)
    failed: set[Piece] = set()

    def write(pieces: Iterable[Piece]) -> None:
        for piece in pieces:
            if piece in done or piece in failed:
                continue
            if isinstance(piece, (Animation, Report)):
                stage(f"writing {piece.file}")
            try:
                done[piece] = write_piece(result, piece, out_dir, done)
            except Exception as e:
                if errors is None:
                    raise
                failed.add(piece)
                errors[piece] = f"{type(e).__name__}: {e}"

    todo = OutputPlan(tuple(p for p in plan if p not in done))
    local = todo if helpers is None else helpers.submit(result, todo, out_dir)
    stage("writing result.nc and figures")
    later = {p for p in local if p.needs}
    try:
        write(p for p in local if p not in later)
    finally:  # also when a piece failed here: what the helpers wrote, and the data, are kept
        if helpers is not None:
            done.update(helpers.collect())
        if NetCDF() in todo and NetCDF() not in done:
            write([NetCDF()])
    write(todo)  # what the helpers did not deliver, and the pieces that need others
    return done


def import_writers(pieces: Iterable[Piece]) -> None:
    """Import what writing these pieces needs (xarray, h5netcdf and dask.array for
    result.nc, matplotlib and a first figure drawn off screen for figures and
    animations), e.g. in a thread while a run compiles. Failures are ignored: the
    modules are imported again, and errors reported, where they are used."""
    pieces = list(pieces)
    kinds = {type(p) for p in pieces}
    draws = kinds & {Figure, Animation, ReportAnimation} or any(
        isinstance(p, Report) and p.figures is None for p in pieces
    )
    try:
        from phalanx.io import results  # noqa: F401 - xarray

        if NetCDF in kinds:
            results._import_netcdf_writer()
        if draws:
            from phalanx.io import plotting

            plotting.warm_up()
        if kinds & {Animation, ReportAnimation}:
            from phalanx.io import animation  # noqa: F401
        if Report in kinds:
            from phalanx.io import report  # noqa: F401
    except Exception:  # noqa: BLE001 - imported again (and reported) where they are used
        pass
