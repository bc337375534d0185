"""Helper processes that write part of a run's outputs beside the main process.

After its simulation, ``phalanx run`` spends seconds in single-threaded Python writing
result.nc, the figures and the report's animation (matplotlib holds the interpreter
lock, so threads cannot share that work). On a machine with a second core, helpers
(:class:`RenderWorker`, in a :class:`RenderPool` started with the command: one helper per
core beyond the first, at most :data:`POOL_MAX`) take part of it. A helper imports
matplotlib and xarray while the main process imports JAX and compiles the run, receives
the finished :class:`~phalanx.io.results.Result` and its share of the run's
:class:`~phalanx.io.outputs.OutputPlan` (piece objects) through a pipe, and writes them
with :func:`phalanx.io.outputs.write_outputs` while the main process writes the rest.

A helper changes nothing but the time. It draws with the same code, style and data, so
its files are byte for byte those the main process would write
(``tests/test_render_worker.py``). Whatever it does not deliver (it could not start,
failed on a piece, crashed or was killed) the main process writes itself, and an error
is then raised where it would have been without a helper.

Pieces are shared by their measured cost (:func:`cost`: seconds on one core for
Example I, 3001 records), the longest first, each to the side with the least work so
far. result.nc is the first helper's first piece (that helper is idle while the main
process compiles, and the main process then needs neither h5netcdf nor dask). With two
helpers or more the main process draws nothing: it writes metrics.json and the report.
The main process always writes metrics.json and report.html (the page needs every
figure).
"""

from __future__ import annotations

import os
import pickle
import struct
import subprocess
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from phalanx.io.outputs import (
    Animation,
    Figure,
    NetCDF,
    OutputPlan,
    Piece,
    Report,
    ReportAnimation,
)

#: seconds each kind of piece takes on one core (Example I, 3001 records)
COSTS: dict[type, float] = {NetCDF: 0.08, ReportAnimation: 0.60, Animation: 3.0}
#: seconds each figure (:class:`~phalanx.io.outputs.Figure` by name) takes, likewise
FIGURE_COSTS: dict[str, float] = {
    "trajectory": 0.17,
    "potential": 0.10,
    "shape_error": 0.16,
    "distances": 0.25,
    "inputs": 0.18,
    "speeds": 0.17,
    "controller": 0.25,
}
#: the cost assumed for a figure not in :data:`FIGURE_COSTS` [s]
DEFAULT_COST = 0.2
#: what handing a result to a helper costs the main process (pickling, the pipe) [s]
HANDOVER_COST = 0.02
#: the kinds of pieces a helper writes; the others are the main process's
SHAREABLE = (NetCDF, Figure, Animation, ReportAnimation)
#: most helpers a :class:`RenderPool` starts (one per core beyond the main process's)
POOL_MAX = 3
_HEADER = struct.Struct("<Q")


def available_cores() -> int:
    """The number of cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def cost(piece: Piece) -> float:
    """Seconds writing ``piece`` takes on one core (:data:`COSTS`, :data:`FIGURE_COSTS`).

    Parameters
    ----------
    piece : phalanx.io.outputs.Piece

    Returns
    -------
    float
    """
    if isinstance(piece, Figure):
        return FIGURE_COSTS.get(piece.name, DEFAULT_COST)
    return COSTS.get(type(piece), DEFAULT_COST)


def split(pieces: Sequence[Piece], loads: Sequence[float]) -> list[list[Piece]]:
    """Share pieces over sides that start with other work, balanced by :func:`cost`.

    The longest piece first, each to the side with the least work so far (ties to the
    first side).

    Parameters
    ----------
    pieces : sequence of Piece
        Each piece once.
    loads : sequence of float
        Seconds of work each side has already, one per side.

    Returns
    -------
    list of list of Piece
        One list per side, each in the order of ``pieces``.
    """
    load = list(loads)
    side = {}
    for p in sorted(pieces, key=lambda p: -cost(p)):
        k = min(range(len(load)), key=lambda i: (load[i], i))
        side[p] = k
        load[k] += cost(p)
    return [[p for p in pieces if side[p] == k] for k in range(len(load))]


def _frame(obj) -> bytes:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    return _HEADER.pack(len(data)) + data


def _write_frame(stream, obj) -> None:
    stream.write(_frame(obj))
    stream.flush()


def _read_frame(stream):
    head = stream.read(_HEADER.size)
    if len(head) < _HEADER.size:
        return None
    (n,) = _HEADER.unpack(head)
    data = stream.read(n)
    if len(data) < n:
        return None
    return pickle.loads(data)


class RenderWorker:
    """A helper process writing part of each run's outputs (see the module docstring;
    :class:`RenderPool` runs several).

    Per run: :meth:`submit` the result and the helper's pieces, write the others, and
    :meth:`collect` what the helper wrote. :meth:`close` (or ``with``) ends the helper.
    """

    def __init__(self):
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "phalanx.cli.render_worker"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
        )
        self._sender: threading.Thread | None = None
        self._sent = False
        self._used = False
        self._broken = False

    def submit(self, result, pieces: Sequence[Piece], out_dir: Path) -> bool:
        """Hand the helper a result and the pieces it writes; returns at once.

        The data go through the pipe from a thread, as the helper may still be importing.

        Parameters
        ----------
        result : phalanx.io.results.Result
            The run.
        pieces : sequence of phalanx.io.outputs.Piece
            What the helper writes, in this order.
        out_dir : Path
            The output folder.

        Returns
        -------
        bool
            Whether the helper took them (False: it is broken, busy, or there is nothing
            to do; the caller writes them).
        """
        if self._broken or self._sent or not pieces:
            return False
        try:
            # pickled here, so that the thread only writes bytes
            frame = _frame((result, tuple(pieces), str(out_dir)))
        except (pickle.PicklingError, TypeError, AttributeError):
            return False
        self._sender = threading.Thread(target=self._send, args=(frame,), daemon=True)
        self._sender.start()
        self._sent = self._used = True
        return True

    def _send(self, frame: bytes) -> None:
        try:
            self._proc.stdin.write(frame)
            self._proc.stdin.flush()
        except (OSError, ValueError):
            self._broken = True

    def collect(self) -> dict:
        """What the helper wrote; waits for it to finish.

        Returns
        -------
        dict
            {piece: the value of :func:`phalanx.io.outputs.write_piece`} for every piece
            it wrote (failed pieces are left out).
        """
        if not self._sent:
            return {}
        self._sent = False
        if self._sender is not None:
            self._sender.join()
        if self._broken:
            return {}
        try:
            reply = _read_frame(self._proc.stdout)
        except (OSError, ValueError, EOFError, pickle.UnpicklingError):
            reply = None
        if not isinstance(reply, dict):
            self._broken = True
            return {}
        return {k: v for k, (ok, v) in reply.items() if ok}

    def close(self) -> None:
        """End the helper: at once if it was never given work (it may still be importing:
        a command that stops on a bad input should not wait for it) or still works on
        pieces nobody will collect (an error in the main process), else when it has read
        the end of its input."""
        if self._sent or not self._used:
            self._proc.kill()
        try:
            self._proc.stdin.close()
        except OSError:
            pass
        try:
            self._proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._proc.stdout.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class RenderPool:
    """Helpers (:class:`RenderWorker`) sharing each run's outputs with the main process.

    With two helpers or more the main process draws nothing (it writes metrics.json and
    the report); with one it takes a share. Implements
    :class:`phalanx.io.outputs.Helpers`: pass it to :func:`phalanx.io.outputs.write_outputs`.

    Parameters
    ----------
    workers : list of RenderWorker
        The started helpers.
    """

    def __init__(self, workers: list[RenderWorker]):
        self.workers = workers
        self._submitted: list[RenderWorker] = []

    @classmethod
    def start(cls, size: int | None = None, *, enabled: bool = True) -> RenderPool | None:
        """Start helpers where they help.

        Parameters
        ----------
        size : int or None
            How many helpers; None: one per core beyond the first, at most :data:`POOL_MAX`.
        enabled : bool
            False: start none (the command line's ``PHALANX_RENDER_WORKER=0``).

        Returns
        -------
        RenderPool or None
            None when not enabled, on one core, or when no helper could be started.
        """
        if not enabled or available_cores() < 2:
            return None
        workers = []
        for _ in range(min(POOL_MAX, available_cores() - 1) if size is None else size):
            try:
                workers.append(RenderWorker())
            except OSError:
                break
        return cls(workers) if workers else None

    @property
    def draws_locally(self) -> bool:
        """Whether the main process takes a share of the drawing."""
        return len(self.workers) < 2

    def expected_local(self, plan: OutputPlan) -> OutputPlan:
        """The pieces of ``plan`` the main process may write, known before the run ends
        (for importing their writers while it compiles): not result.nc, and with two
        helpers or more only what no helper writes."""
        if self.draws_locally:
            return plan.only(lambda p: not isinstance(p, NetCDF))
        return plan.only(lambda p: not isinstance(p, SHAREABLE))

    def submit(self, result, plan: OutputPlan, out_dir: Path) -> OutputPlan:
        """Hand the helpers their shares of a run's outputs.

        Only pieces of the :data:`SHAREABLE` kinds go to helpers, split by :func:`cost`;
        result.nc goes first to the first helper.

        Parameters
        ----------
        result : phalanx.io.results.Result
            The run.
        plan : phalanx.io.outputs.OutputPlan
            Everything left to write.
        out_dir : Path
            The output folder.

        Returns
        -------
        phalanx.io.outputs.OutputPlan
            What the main process writes: its share, the pieces no helper writes, and the
            share of a helper that could not take it; in the order of ``plan``.
        """
        helpers = [w for w in self.workers if not w._broken]
        if not helpers:
            return plan
        shared = [p for p in plan if isinstance(p, SHAREABLE)]
        pinned = [p for p in shared if isinstance(p, NetCDF)]
        rest = [p for p in shared if not isinstance(p, NetCDF)]
        loads = [sum(cost(p) for p in pinned)] + [0.0] * (len(helpers) - 1)
        if self.draws_locally:
            groups = split(rest, [HANDOVER_COST, *loads])[1:]  # the first share stays here
        else:
            groups = split(rest, loads)
        groups[0] = pinned + groups[0]
        self._submitted = []
        given: set[Piece] = set()
        for w, group in zip(helpers, groups, strict=True):
            if group and w.submit(result, group, out_dir):
                self._submitted.append(w)
                given.update(group)
        return plan.without(given)

    def collect(self) -> dict:
        """What every helper delivered (see :meth:`RenderWorker.collect`)."""
        done = {}
        for w in self._submitted:
            done.update(w.collect())
        self._submitted = []
        return done

    def close(self) -> None:
        """End every helper (see :meth:`RenderWorker.close`)."""
        for w in self.workers:
            w.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _serve(inp, out) -> None:
    """The helper's loop: a (result, pieces, folder) frame in, {piece: (ok, value)} out."""
    from phalanx.io.outputs import import_writers, write_outputs

    # imported while the main process compiles the run
    import_writers([NetCDF(), Figure("trajectory"), Report()])

    while True:
        msg = _read_frame(inp)
        if msg is None:
            return
        result, pieces, folder = msg
        written, failed = {}, {}
        write_outputs(result, OutputPlan(tuple(pieces)), Path(folder), done=written, errors=failed)
        reply = {p: (True, v) for p, v in written.items()}
        reply.update({p: (False, e) for p, e in failed.items()})
        _write_frame(out, reply)


def main() -> None:
    """The helper process (``python -m phalanx.cli.render_worker``): frames on stdin,
    replies on stdout."""
    # the pipe to the main process is a copy of fd 1; fd 1 itself goes to stderr, so that
    # nothing printed while drawing can reach the pipe
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    try:
        _serve(sys.stdin.buffer, out)
    except (BrokenPipeError, KeyboardInterrupt):
        pass
    # every reply is flushed and every file closed: skip the interpreter's teardown of
    # matplotlib and xarray (0.2 s the caller would wait for in close())
    os._exit(0)


if __name__ == "__main__":
    main()
