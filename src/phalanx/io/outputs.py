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

import json
import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from phalanx.errors import PhalanxError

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

        return write_all_figures(result.records, out_dir, piece.fmt, names=[piece.name]).get(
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
        from phalanx.io import results  # noqa: F401 - no xarray (Records) until result.nc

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


# --- the output folder: refused when it holds other files, written aside, moved into place --

#: the file naming what a run (or ``reproduce``) wrote into its output folder
MANIFEST = "manifest.json"
#: the files that mark a folder written before manifests (a run's, a ``reproduce``'s)
_LEGACY_MARKS = (("metrics.json", "result.nc"), ("summary.json", "summary.md"))
#: the files that mark a folder a study command wrote before it kept a manifest
_LEGACY_STUDY_MARKS = (("comparison.md", "comparison.json", "comparison.csv"),
                       ("adaptation.md", "adaptation.json"), ("complexity.md", "complexity.json"))


class OutputFolderError(PhalanxError):
    """An output folder that cannot be used as asked (it holds other files, it cannot be
    written): one line naming the folder and what to do."""


def safe_name(name: str, taken: Iterable[str] = ()) -> str:
    """A folder name made from ``name`` (e.g. a scenario's) that stays inside its parent.

    Letters, digits, ``.``, ``-`` and ``_`` are kept and every other character becomes
    ``_``; leading dots and ``_`` are dropped (no ``..``, no hidden folder), the name is cut to 100
    characters, and an empty result is ``run``. A name in ``taken`` (compared without
    case) gets ``-2``, ``-3``, ... .

    Parameters
    ----------
    name : str
        The name to use.
    taken : iterable of str
        Names already used in the same folder.

    Returns
    -------
    str
    """
    clean = "".join(c if (c.isascii() and c.isalnum()) or c in "-_." else "_" for c in name)
    clean = clean.lstrip("._")[:100].rstrip(".") or "run"
    used = {t.casefold() for t in taken}
    out, k = clean, 1
    while out.casefold() in used:
        k += 1
        out = f"{clean}-{k}"
    return out


def _files_below(folder: Path) -> list[str]:
    """Every file (and link) below ``folder``, as sorted POSIX paths relative to it."""
    found = []
    for root, dirs, files in os.walk(folder):
        rel = Path(root).relative_to(folder)
        found += [(rel / f).as_posix() for f in files]
        found += [(rel / d).as_posix() for d in dirs if (Path(root) / d).is_symlink()]
    return sorted(found)


def foreign_files(folder: Path) -> list[str] | None:
    """What in an existing output folder a run did not write.

    Returns
    -------
    list of str or None
        [] for an empty folder or one holding only a run's files (listed in its
        :data:`MANIFEST`, or a folder written before manifests: ``metrics.json`` and
        ``result.nc``, or ``summary.json`` and ``summary.md``, at its top); the other
        files otherwise; None when ``folder`` does not exist.
    """
    folder = Path(folder)
    if not folder.exists():
        return None
    present = _files_below(folder)
    try:
        listed = set(json.loads((folder / MANIFEST).read_text())["files"])
    except (OSError, ValueError, KeyError, TypeError):
        listed = None
    if listed is None:
        return [] if _marked(present, _LEGACY_MARKS) else present
    return [p for p in present if p not in listed and p != MANIFEST]


def _marked(files: Iterable[str], marks) -> bool:
    """Whether the files (relative paths) hold at their top all the files of one of marks."""
    top = {p for p in files if "/" not in p}
    return any(set(m) <= top for m in marks)


def _manifest(folder: Path) -> dict | None:
    """The folder's :data:`MANIFEST` when phalanx wrote it (None: none, unreadable, or a
    file of that name that is not phalanx's)."""
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    if (not isinstance(manifest, dict) or manifest.get("written_by") != "phalanx"
            or not isinstance(manifest.get("files"), list)):
        return None
    return manifest


def _listed(folder: Path) -> set[str] | None:
    """The files a folder's phalanx :data:`MANIFEST` lists (None: no such manifest)."""
    manifest = _manifest(folder)
    return None if manifest is None else set(map(str, manifest["files"]))


def unlisted_files(folder: str | Path, names: Iterable[str]) -> list[str]:
    """Of ``names`` (paths relative to ``folder``), those that exist there and that no phalanx
    command wrote: not listed in the folder's :data:`MANIFEST` (a folder a run, a
    comparison, ``adaptation`` or ``complexity`` wrote before they kept manifests counts as
    phalanx's, by the files that mark it). A command that writes
    files into a folder it does not own checks its names here first, so that it replaces
    its own earlier files but never a user's."""
    folder = Path(folder)
    present = [n for n in names if (folder / n).exists() or (folder / n).is_symlink()]
    if not present:
        return []
    listed = _listed(folder)
    if listed is None:
        earlier = _files_below(folder) if folder.is_dir() else []
        return [] if _marked(earlier, _LEGACY_MARKS + _LEGACY_STUDY_MARKS) else present
    return [n for n in present if n not in listed]


def list_files(folder: str | Path, names: Iterable[str], command: str) -> None:
    """Add ``names`` (written into ``folder`` by ``command``) to the folder's
    :data:`MANIFEST`, made when there is none, so that :func:`unlisted_files` and
    :func:`foreign_files` count them as phalanx's. A ``manifest.json`` that phalanx did not
    write is left as it is (the names are then not recorded)."""
    from phalanx._version import __version__

    folder = Path(folder)
    manifest = _manifest(folder)
    if manifest is None:
        if (folder / MANIFEST).exists():
            return  # a file of that name that is not phalanx's: left as it is
        earlier = _files_below(folder) if folder.is_dir() else []
        legacy = _marked(earlier, _LEGACY_MARKS + _LEGACY_STUDY_MARKS)
        manifest = {"written_by": "phalanx", "phalanx_version": __version__,
                    "command": command, "files": earlier if legacy else []}
    files = set(manifest["files"]) | {Path(n).as_posix() for n in names}
    manifest["files"] = sorted(files - {MANIFEST})
    (folder / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")


@contextmanager
def deferred_interrupt():
    """Hold back SIGINT (Ctrl-C) for the duration of the block: a SIGINT that arrives is
    raised as KeyboardInterrupt when the block ends (outside the main thread, or where
    signals cannot be handled, the block runs as it is)."""
    import signal

    got: list[int] = []
    try:
        previous = signal.signal(signal.SIGINT, lambda sig, frame: got.append(sig))
    except (ValueError, OSError):  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if got:
            raise KeyboardInterrupt


class StagedFolder:
    """An output folder written aside and moved into place when complete.

    :meth:`open` checks the folder (refused when it holds files a run did not write, and,
    without ``overwrite``, when it holds any file) and makes an empty folder beside it
    (``.NAME.phalanx-tmp-PID``) to write into (:attr:`path`). :meth:`commit` writes the
    :data:`MANIFEST` and renames that folder into place: the earlier run is moved aside and
    removed only once the new one is in place, with SIGINT held back meanwhile, so the
    folder is at any moment the complete earlier run or the complete new one. :meth:`discard`
    (also what leaving a ``with`` block without :meth:`commit` does) removes the folder
    aside and leaves the earlier run as it was. When no folder can be made beside it (an
    unwritable parent, a mount point) the run is written into ``OUT/.phalanx-tmp-PID`` and
    its files moved up at the end, the earlier run's removed first.

    Parameters
    ----------
    target : Path
        The output folder.
    path : Path
        Where the run is written meanwhile.
    inside : bool
        Whether ``path`` is inside ``target`` (see above).
    command : str
        The command writing it, for the manifest.
    """

    def __init__(self, target: Path, path: Path, inside: bool, command: str = "run"):
        self.target, self.path, self.inside, self.command = target, path, inside, command
        self.committed = False

    @classmethod
    def open(cls, out: str | Path, *, overwrite: bool = False, option: str = "--out",
             command: str = "run") -> StagedFolder:
        """Check an output folder and make the folder the run is written into.

        Parameters
        ----------
        out : str or Path
            The output folder (it may not exist yet).
        overwrite : bool
            Replace an earlier run in it (never files a run did not write).
        option : str
            The command-line option that named it, for the messages.
        command : str
            The command (``run``, ``reproduce``), written in the manifest.

        Returns
        -------
        StagedFolder
            Raises :class:`OutputFolderError` when the folder cannot be used.
        """
        given = Path(out)
        where = f"{option} {given}"
        target = Path(os.path.abspath(given))
        if target.is_symlink() and target.is_dir():
            target = target.resolve()
        if target.exists() and not target.is_dir():
            raise OutputFolderError(f"{where}: is a file, not a folder: choose a folder")
        cwd = Path.cwd().resolve()
        real = target.resolve()
        if real == cwd or real in cwd.parents:
            raise OutputFolderError(
                f"{where}: is the current folder or holds it: choose a folder below it, "
                "e.g. --out out"
            )
        if target.is_dir() and _files_below(target):
            foreign = foreign_files(target)
            if foreign:
                shown = ", ".join(foreign[:3])
                if len(foreign) > 3:
                    shown += f" and {len(foreign) - 3} more"
                raise OutputFolderError(
                    f"{where}: holds files that no phalanx run wrote ({shown}): choose "
                    "another folder, or move them away"
                )
            if not overwrite:
                raise OutputFolderError(
                    f"{where}: holds an earlier run: add --overwrite to replace it (its "
                    "files are removed), or choose another folder"
                )
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputFolderError(
                f"{where}: cannot create the folder ({e.strerror}): choose a writable path"
            ) from e
        if target.exists() and not os.access(target, os.W_OK):
            raise OutputFolderError(f"{where}: the folder is not writable: choose a writable path")
        beside = os.access(target.parent, os.W_OK) and not (
            target.exists() and os.stat(target).st_dev != os.stat(target.parent).st_dev
        )
        if beside:
            base = target.parent / f".{target.name[:150]}.phalanx-tmp"
        else:
            base = target / ".phalanx-tmp"
        try:
            path = _fresh_folder(base)
        except OSError as e:
            raise OutputFolderError(
                f"{where}: cannot create the folder ({e.strerror}): choose a writable path"
            ) from e
        return cls(target, path, inside=not beside, command=command)

    def commit(self, meta: dict | None = None) -> Path:
        """Write the manifest and put the run in place (see the class docstring).

        Parameters
        ----------
        meta : dict or None
            Added to the manifest (e.g. the scenario's name).

        Returns
        -------
        Path
            The output folder.
        """
        from phalanx._version import __version__

        files = _files_below(self.path)
        manifest = {"written_by": "phalanx", "phalanx_version": __version__,
                    "command": self.command, **(meta or {}),
                    "files": [f for f in files if f != MANIFEST]}
        (self.path / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        with deferred_interrupt():
            if self.inside:
                for entry in list(self.target.iterdir()):
                    if entry != self.path:
                        _remove(entry)
                for entry in list(self.path.iterdir()):
                    os.replace(entry, self.target / entry.name)
                self.path.rmdir()
            else:
                old = None
                if self.target.exists():
                    if any(self.target.iterdir()):
                        aside = self.target.parent / f".{self.target.name[:150]}.phalanx-old"
                        old = _fresh_folder(aside, make=False)
                        os.rename(self.target, old)
                    else:
                        self.target.rmdir()
                os.rename(self.path, self.target)
                if old is not None:
                    _remove(old)
            self.committed = True
        return self.target

    def discard(self) -> None:
        """Remove what was written aside; the output folder stays as it was."""
        if self.committed or not self.path.exists():
            return
        with deferred_interrupt():
            _remove(self.path)

    def __enter__(self) -> StagedFolder:
        return self

    def __exit__(self, *exc) -> None:
        self.discard()


def _fresh_folder(base: Path, make: bool = True) -> Path:
    """A path ``BASE-PID[-K]`` that does not exist yet, made as an empty folder (``make``)."""
    k = 0
    while True:
        path = base.with_name(f"{base.name}-{os.getpid()}" + (f"-{k}" if k else ""))
        k += 1
        if make:
            try:
                path.mkdir()
            except FileExistsError:
                continue
            return path
        if not os.path.lexists(path):
            return path


def _remove(path: Path) -> None:
    import shutil

    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)
