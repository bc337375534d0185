"""Progress of long runs: the simulation in chunks, and a rich progress bar on a terminal.

A run is one compiled loop, which says nothing until it ends. :func:`simulate_chunked`
runs it as a sequence of :func:`phalanx.sim.run` calls of ``length`` records each, every
one resuming from the carry the previous one returned (one compiled program for all
chunks), and reports the simulated time after each. Its trajectory is that of the
one-call run (the PRNG draws of step k come from ``fold_in(key, k)``; the tests check it).

Short runs gain nothing from a bar: runs under :data:`MIN_CHUNKED_STEPS` steps, or whose
record count has no divisor giving :data:`MIN_CHUNKS`-:data:`MAX_CHUNKS` chunks, are one
call.

:class:`ProgressBar` draws the bars (simulated time, steps per second, time left) with
rich on standard error; the CLI uses it only on a terminal, never with ``--quiet`` or
``--json``. :func:`run` is :func:`phalanx.runner.run` with a progress callback.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

MIN_CHUNKED_STEPS = 2000
MIN_CHUNKS, TARGET_CHUNKS, MAX_CHUNKS = 20, 100, 400

ProgressCallback = Callable[[float, int, float], None]
"""on_progress(simulated time reached [s], steps done, wall time so far [s])."""


def chunk_length(n_records: int) -> int | None:
    """Records per chunk: the divisor of n_records giving the number of chunks closest to
    :data:`TARGET_CHUNKS` within [MIN_CHUNKS, MAX_CHUNKS]; None when there is none."""
    best = None
    for k in range(MIN_CHUNKS, min(MAX_CHUNKS, n_records) + 1):
        if n_records % k == 0 and (
            best is None or abs(k - TARGET_CHUNKS) < abs(best - TARGET_CHUNKS)
        ):
            best = k
    return None if best is None else n_records // best


def plan_chunks(built) -> int | None:
    """Records per chunk for this run, or None when it runs as one call."""
    cfg = built.cfg
    if cfg.n_steps < MIN_CHUNKED_STEPS:
        return None
    return chunk_length(cfg.n_records)


def simulate_chunked(built, on_progress: ProgressCallback | None = None, length: int | None = None):
    """Simulate a :class:`phalanx.config.scenario.BuiltRun` in chunks of ``length`` records
    (default :func:`plan_chunks`), calling ``on_progress(t, steps, wall)`` after each.

    Returns
    -------
    (Trajectory, wall seconds including compilation), as :func:`phalanx.runner.simulate_built`.
    Runs that are not split are one call, with a single report at the end.
    """
    import jax

    from phalanx.runner import SERIES, chunks, simulate_built

    cfg = built.cfg
    t0 = time.perf_counter()
    length = length or plan_chunks(built)
    if length is None or cfg.n_records % length:
        traj, wall = simulate_built(built)
        if on_progress is not None:
            on_progress(float(np.asarray(traj.t)[-1]), cfg.n_steps, wall)
        return traj, wall
    parts, done = [], 0
    for part in chunks(built, length):
        done += length
        parts.append(part)
        if on_progress is not None:
            on_progress(float(part.t[-1]), done * cfg.record_every, time.perf_counter() - t0)

    def join(*leaves):  # every chunk's last record is the next one's first: keep it once
        return np.concatenate([a[:-1] for a in leaves[:-1]] + [leaves[-1]], axis=0)

    last = parts[-1]
    series = {f: jax.tree.map(join, *[getattr(p, f) for p in parts]) for f in SERIES}
    n_valid = np.int32(np.sum(series["t"] < np.asarray(last.t_fail)))
    traj = last._replace(**series, n_valid=n_valid)
    return traj, time.perf_counter() - t0


def run(scenario, on_progress: ProgressCallback | None = None):
    """:func:`phalanx.runner.run` with progress: simulate a scenario (object or TOML path),
    calling ``on_progress(t_sim [s], steps, wall [s])`` as it goes; returns the Result."""
    from phalanx.config.scenario import Scenario, build, load_scenario
    from phalanx.runner import result_of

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
