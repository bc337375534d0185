"""Progress of long runs: the simulation in chunks, and a rich progress bar on a terminal.

A run is one compiled ``lax.scan`` (:func:`phalanx.sim.core.simulate`), which says
nothing until it ends. :func:`simulate_chunked` runs the same loop as a sequence of
shorter runs of :func:`phalanx.sim.core.simulate`, each starting from the state where
the previous one stopped (time, plant, controller state, divergence status and step
counter, so the PRNG keys are those of one long run), all with one compiled program,
and reports the simulated time after each. Its trajectory is that of the one-call run
(the tests check it to rounding).

The simulator has no public way to start from a given state yet, so the chunk program
is traced with :func:`phalanx.sim.core.initial_carry` answering with the state carried
over (for this thread only, while tracing). If the simulator's loop state ever gains
fields (or its trajectory record fields) this module does not know, chunking turns itself
off and runs stay one call (with a pulsing bar instead); ``chunking_supported()`` says which,
and the tests fail when it is off. A public way to resume :func:`~phalanx.sim.core.simulate`
from a state would remove this coupling.

Short runs gain nothing from a bar: runs under :data:`MIN_CHUNKED_STEPS` steps, or whose
record count has no divisor giving :data:`MIN_CHUNKS`-:data:`MAX_CHUNKS` chunks (one
compilation for all chunks), are one call.

:class:`ProgressBar` draws the bars (simulated time, steps per second, time left) with
rich on standard error; the CLI uses it only on a terminal, never with ``--quiet`` or
``--json``. :func:`run` is :func:`phalanx.runner.run` with a progress callback.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import threading
import time
from collections.abc import Callable

import numpy as np

MIN_CHUNKED_STEPS = 2000
MIN_CHUNKS, TARGET_CHUNKS, MAX_CHUNKS = 20, 100, 400
_CARRY_FIELDS = {"t", "plant", "cstate", "status", "t_fail", "robot_fail", "step"}
_SERIES = ("t", "plant", "u_cmd", "u", "d", "potential", "aux")  # per-record fields, joined
_TRAJECTORY_FIELDS = {*_SERIES, "cstate", "status", "t_fail", "robot_fail", "n_valid"}

ProgressCallback = Callable[[float, int, float], None]
"""on_progress(simulated time reached [s], steps done, wall time so far [s])."""

_tls = threading.local()
_patch_lock = threading.Lock()


def _sim():
    from phalanx.sim import core as simulate

    return simulate


def chunking_supported() -> bool:
    """Whether :func:`simulate_chunked` can split runs with this version of the simulator."""
    S = _sim()
    carry_cls = getattr(S, "_Carry", None)
    traj_cls = getattr(S, "Trajectory", None)
    return (
        callable(getattr(S, "initial_carry", None)) and callable(getattr(S, "simulate", None))
        and carry_cls is not None and set(getattr(carry_cls, "_fields", ())) == _CARRY_FIELDS
        and traj_cls is not None and set(getattr(traj_cls, "_fields", ())) == _TRAJECTORY_FIELDS
    )


def chunk_length(n_records: int) -> int | None:
    """Records per chunk: the divisor of n_records giving the number of chunks closest to
    :data:`TARGET_CHUNKS` within [MIN_CHUNKS, MAX_CHUNKS]; None when there is none."""
    best = None
    for k in range(MIN_CHUNKS, min(MAX_CHUNKS, n_records) + 1):
        if n_records % k == 0 and (best is None or abs(k - TARGET_CHUNKS) < abs(best - TARGET_CHUNKS)):
            best = k
    return None if best is None else n_records // best


_patch_depth = [0]


@contextlib.contextmanager
def _start_from(carry):
    """While tracing in this thread, ``simulate.initial_carry`` returns ``carry``; other
    threads (and this one outside the block) get the original. The original is put back
    when the last block ends."""
    S = _sim()
    with _patch_lock:
        if _patch_depth[0] == 0:
            original = S.initial_carry

            def initial_carry(system, plant0, *args, **kwargs):
                c = getattr(_tls, "carry", None)
                return original(system, plant0, *args, **kwargs) if c is None else c

            initial_carry._original = original
            S.initial_carry = initial_carry
        _patch_depth[0] += 1
    _tls.carry = carry
    try:
        yield
    finally:
        _tls.carry = None
        with _patch_lock:
            _patch_depth[0] -= 1
            if _patch_depth[0] == 0:
                S.initial_carry = S.initial_carry._original


@functools.lru_cache(maxsize=16)
def _chunk_program(cfg, features):
    import jax

    S = _sim()
    kw = {} if features is None else {"features": features}

    def chunk(system, key, carry):
        with _start_from(carry):
            return S.simulate(system, carry.plant, key, cfg, **kw)

    return jax.jit(chunk)


def _features(system):
    S = _sim()
    if "features" in inspect.signature(S.simulate).parameters and hasattr(S, "system_features"):
        return S.system_features(system)
    return None


def plan_chunks(built) -> int | None:
    """Records per chunk for this run, or None when it runs as one call."""
    cfg = built.cfg
    if cfg.n_steps < MIN_CHUNKED_STEPS or not chunking_supported():
        return None
    return chunk_length(cfg.n_records)


def simulate_chunked(built, on_progress: ProgressCallback | None = None, length: int | None = None):
    """Simulate a :class:`phalanx.config.scenario.BuiltRun` in chunks of ``length`` records (default
    :func:`plan_chunks`), calling ``on_progress(t, steps, wall)`` after each; returns
    (Trajectory, wall seconds including compilation) like :func:`phalanx.runner.simulate_built`.
    Runs that are not split are one call, with a single report at the end."""
    import jax

    S = _sim()
    cfg = built.cfg
    t0 = time.perf_counter()
    length = length or plan_chunks(built)
    if length is None or cfg.n_records % length:
        from phalanx.runner import simulate_built

        traj, wall = simulate_built(built)
        if on_progress is not None:
            on_progress(float(np.asarray(traj.t)[-1]), cfg.n_steps, wall)
        return traj, wall
    system, key = built.system, built.key
    from phalanx.runner import once

    program = _chunk_program(once(cfg)._replace(n_records=length), _features(system))
    carry = S.initial_carry(system, built.plant0)
    parts, done = [], 0
    while done < cfg.n_records:
        traj = program(system, key, carry)
        done += length
        carry = carry._replace(
            t=traj.t[-1], plant=traj.plant[-1], cstate=traj.cstate, status=traj.status,
            t_fail=traj.t_fail, robot_fail=traj.robot_fail,
            step=carry.step + length * cfg.record_every,
        )
        parts.append(jax.tree.map(np.asarray, traj))
        if on_progress is not None:
            on_progress(float(parts[-1].t[-1]), done * cfg.record_every, time.perf_counter() - t0)

    def join(*leaves):  # every chunk's last record is the next one's first: keep it once
        return np.concatenate([a[:-1] for a in leaves[:-1]] + [leaves[-1]], axis=0)

    last = parts[-1]
    series = {f: jax.tree.map(join, *[getattr(p, f) for p in parts]) for f in _SERIES}
    n_valid = np.int32(np.sum(series["t"] < np.asarray(last.t_fail)))
    traj = last._replace(**series, n_valid=n_valid)
    return traj, time.perf_counter() - t0


def run(scenario, on_progress: ProgressCallback | None = None):
    """:func:`phalanx.runner.run` with progress: simulate a scenario (object or TOML path),
    calling ``on_progress(t_sim [s], steps, wall [s])`` as it goes; returns the Result."""
    from phalanx.runner import result_of
    from phalanx.config.scenario import Scenario, build, load_scenario

    s = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    built = build(s)
    traj, wall = simulate_chunked(built, on_progress)
    return result_of(built, traj, wall)


class ProgressBar:
    """A rich progress display on standard error: one bar per run (simulated time, steps
    per second, time left) and, for several runs, an overall bar.

    >>> with ProgressBar(total_runs=3) as bar:                 # doctest: +SKIP
    ...     cb = bar.start_run("example1", duration_s=30.0, steps=3000)
    ...     result = progress.run(scenario, cb)
    ...     bar.finish_run()
    """

    def __init__(self, total_runs: int = 1, console=None):
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.console = console or Console(stderr=True)
        self.progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            TextColumn("{task.fields[sim]}"),
            TextColumn("{task.fields[rate]}"),
            TextColumn("elapsed"),
            TimeElapsedColumn(),
            TextColumn("left"),
            TimeRemainingColumn(),
            console=self.console,
            transient=False,
        )
        self.total_runs = total_runs
        self._overall = None
        self._task = None

    def __enter__(self):
        self.progress.__enter__()
        if self.total_runs > 1:
            self._overall = self.progress.add_task(
                f"{self.total_runs} runs", total=self.total_runs, sim="", rate=""
            )
        return self

    def __exit__(self, *exc):
        self.progress.__exit__(*exc)

    def start_run(self, name: str, duration_s: float, steps: int) -> ProgressCallback:
        """Add a bar for one run; returns the callback to hand to :func:`run`. Until the first
        report (compilation, or the whole of a run too short to split) the bar pulses."""
        self._task = task = self.progress.add_task(
            f"{name} (compiling, running)", total=None, sim=f"t = 0/{duration_s:g} s", rate=""
        )
        self._duration = duration_s
        self._name = name
        first: list[tuple[float, int]] = []

        def on_progress(t_sim: float, steps_done: int, wall: float):
            if not first:
                first.append((wall, steps_done))
                rate = ""
            else:  # steps per second of simulation, compilation left out
                w0, s0 = first[0]
                rate = f"{(steps_done - s0) / max(wall - w0, 1e-9):,.0f} steps/s"
            self.progress.update(
                task, total=duration_s, completed=min(t_sim, duration_s), description=name,
                sim=f"t = {t_sim:.3g}/{duration_s:g} s", rate=rate,
            )

        return on_progress

    def stage(self, text: str):
        """Say what the current run is doing after its simulation (figures, report)."""
        if self._task is not None:
            self.progress.update(self._task, description=f"{self._name}: {text}")

    def finish_run(self):
        if self._task is not None:
            self.progress.update(self._task, completed=self._duration, description=self._name)
        if self._overall is not None:
            self.progress.advance(self._overall)
