"""Outputs of a run written by a helper process, beside the main one.

After its simulation, ``phalanx run`` spends about two seconds in single-threaded
Python: result.nc, seven figures and the report's animation (matplotlib holds the
interpreter lock, so threads cannot share that work). On a machine with a second
core, a helper (:class:`RenderWorker`, in a :class:`RenderPool` started with the
command: one helper per core beyond the first, at most :data:`POOL_MAX`) takes part of
it. The helper process imports matplotlib and xarray while the main process imports
JAX and compiles the run, receives the finished :class:`~phalanx.io.results.Result`
through a pipe, and writes its share of the files while the main process writes the
rest.

The helper changes nothing but the time. It draws with the same code, style and data,
so its files are byte for byte those the main process would write
(``tests/test_render_worker.py``). Whatever it does not deliver (it could not start,
failed on a piece, crashed or was killed) the main process writes itself, and then an
error is raised where it would have been without a helper. It is not started on one
core, or when ``PHALANX_RENDER_WORKER=0``.

The pieces are split by their measured cost (:data:`COSTS`, seconds on one core of
the benchmark machine for Example I), the longest first, each to the side with less
work so far. result.nc is the first helper's first piece; if it is not delivered, or
anything fails in the main process, the main process waits for the helpers and then
writes result.nc itself (see :func:`phalanx.cli.app.run_to_folder`).
"""

from __future__ import annotations

import os
import pickle
import struct
import subprocess
import sys
import threading
from pathlib import Path

#: seconds each piece takes on one core (Example I, 3001 records, the benchmark machine);
#: ``figure:NAME`` is one figure of :data:`phalanx.io.plotting.FIGURES`
COSTS = {
    "netcdf": 0.08,
    "report_animation": 0.60,
    "animation": 3.0,
    "figure:trajectory": 0.17,
    "figure:potential": 0.10,
    "figure:shape_error": 0.16,
    "figure:distances": 0.25,
    "figure:inputs": 0.18,
    "figure:speeds": 0.17,
    "figure:controller": 0.25,
}
#: what handing a result to the helper costs the main process (pickling, the pipe)
HANDOVER_COST = 0.02
#: the figures of :data:`phalanx.io.plotting.FIGURES`, named here so that splitting the work
#: does not import matplotlib
FIGURE_NAMES = ("trajectory", "potential", "shape_error", "distances", "inputs", "speeds",
                "controller")
#: most helpers a :class:`RenderPool` starts: one per core beyond the main process's
#: (on 2 cores, 1 helper: 3.2 s for ``phalanx run`` of Example I; 2 helpers: 3.7 s, their
#: imports slowing the compilation)
POOL_MAX = 3
_HEADER = struct.Struct("<Q")


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def split(pieces: list[str], loads: list[float]) -> list[list[str]]:
    """The pieces over ``len(loads)`` sides that start with ``loads`` seconds of other
    work, balanced by :data:`COSTS`: the longest first, each to the side with the least
    work so far (ties to the first). Each list keeps the order of ``pieces``."""
    load = list(loads)
    side = {}
    for p in sorted(pieces, key=lambda p: -COSTS.get(p, 0.2)):
        k = min(range(len(load)), key=lambda i: (load[i], i))
        side[p] = k
        load[k] += COSTS.get(p, 0.2)
    return [[p for p in pieces if side[p] == k] for k in range(len(load))]


def output_pieces(outputs) -> list[str]:
    """What a run writes besides result.nc and metrics.json (``outputs``: a scenario's
    [outputs]), as pieces of :func:`write_piece`, in the order they are written."""
    pieces = [f"figure:{name}" for name in FIGURE_NAMES] if outputs.plots else []
    if outputs.animation:
        pieces.append("animation")
    if outputs.report:
        pieces.append("report_animation")
    return pieces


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


def write_piece(result, piece: str, out: Path, fmt: str = "png"):
    """Write one piece of a run's outputs into folder out; returns what the caller keeps:
    the file's path (``None`` for a figure the run has no data for), or the report
    animation's GIF bytes."""
    if piece == "netcdf":
        return result.save(out / "result.nc")
    if piece == "report_animation":
        from phalanx.io.report import report_animation

        return report_animation(result)
    if piece == "animation":
        from phalanx.io.animation import animate

        animate(result, out / "animation.gif")
        return out / "animation.gif"
    if piece.startswith("figure:"):
        from phalanx.io.plotting import write_all_figures

        name = piece.split(":", 1)[1]
        return write_all_figures(result.dataset, out, fmt, names=[name]).get(name)
    raise ValueError(f"output piece {piece!r}: not one of {', '.join(COSTS)}")


class RenderWorker:
    """A helper process writing part of each run's outputs (see the module docstring;
    :class:`RenderPool` runs several). Per run: :meth:`submit` the result and the
    helper's pieces, write the others, and :meth:`collect` what the helper wrote.
    :meth:`close` (or ``with``) ends the helper.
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

    def submit(self, result, pieces: list[str], out: Path, fmt: str = "png") -> bool:
        """Hand the helper a result and its pieces; returns at once (the data go through
        the pipe from a thread, as the helper may still be importing)."""
        if self._broken or self._sent or not pieces:
            return False
        try:
            # pickled here (3 ms for Example I), so that the thread only writes bytes
            frame = _frame((result, list(pieces), str(out), fmt))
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
        """{piece: what :func:`write_piece` returned} for every piece the helper wrote
        (failed pieces are left out); waits for the helper to finish."""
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
    """Helpers (:class:`RenderWorker`) sharing each run's outputs.

    With two helpers or more the main process draws nothing (it writes metrics.json and
    the report); with one it takes a share. ``RenderPool.start()``
    returns a pool, or ``None`` where helpers would not help (one core,
    ``PHALANX_RENDER_WORKER=0``).
    """

    def __init__(self, workers: list[RenderWorker]):
        self.workers = workers
        self._submitted: list[RenderWorker] = []

    @classmethod
    def start(cls, size: int | None = None) -> RenderPool | None:
        if os.environ.get("PHALANX_RENDER_WORKER", "1") == "0" or available_cores() < 2:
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

    def submit(self, result, pieces: list[str], out: Path, fmt: str = "png") -> list[str]:
        """Hand the helpers their shares; returns the pieces the main process writes (its
        share, and the share of a helper that could not take it). ``netcdf`` goes first
        to the first helper, which is idle while the main process compiles: the main
        process then needs neither h5netcdf nor dask (0.3 s of imports)."""
        helpers = [w for w in self.workers if not w._broken]
        if not helpers:
            return list(pieces)
        pinned = [p for p in pieces if p == "netcdf"]
        rest = [p for p in pieces if p != "netcdf"]
        loads = [COSTS["netcdf"] * len(pinned)] + [0.0] * (len(helpers) - 1)
        if self.draws_locally:
            groups = split(rest, [HANDOVER_COST, *loads])
            local, groups = groups[0], groups[1:]
        else:
            local, groups = [], split(rest, loads)
        groups[0] = pinned + groups[0]
        self._submitted = []
        for w, group in zip(helpers, groups):
            if group and w.submit(result, group, out, fmt):
                self._submitted.append(w)
            else:
                local += group
        return [p for p in pieces if p in local]

    def collect(self) -> dict:
        """What every helper delivered (see :meth:`RenderWorker.collect`)."""
        done = {}
        for w in self._submitted:
            done.update(w.collect())
        self._submitted = []
        return done

    def close(self) -> None:
        for w in self.workers:
            w.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _serve(inp, out) -> None:
    """The helper's loop: a (result, pieces, folder, fmt) frame in, {piece: (ok, value)} out."""
    from phalanx.io import plotting  # noqa: F401 - imported while the run compiles
    from phalanx.io import report
    from phalanx.io import results
    from phalanx.io.results import _import_netcdf_writer

    _import_netcdf_writer()
    plotting.warm_up()

    while True:
        msg = _read_frame(inp)
        if msg is None:
            return
        result, pieces, folder, fmt = msg
        reply = {}
        for piece in pieces:
            try:
                reply[piece] = (True, write_piece(result, piece, Path(folder), fmt))
            except Exception as e:  # noqa: BLE001 - the main process writes it again and reports
                reply[piece] = (False, f"{type(e).__name__}: {e}")
        _write_frame(out, reply)


def main() -> None:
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
