"""The helper process that writes part of a run's outputs: same files, nothing lost."""

import os
import signal
from pathlib import Path

import pytest

from phalanx.cli import render_worker as rw
from phalanx.cli.app import run_to_folder
from phalanx.io import outputs
from phalanx.io.outputs import (
    FIGURE_NAMES,
    Animation,
    Figure,
    Metrics,
    NetCDF,
    Report,
    ReportAnimation,
    plan_outputs,
)

EX1 = Path("examples/paper/example1.toml").read_text()


def short_scenario(tmp_path):
    p = tmp_path / "short.toml"
    p.write_text(EX1.replace("duration = 30.0", "duration = 2.0"))
    from phalanx.config.scenario import load_scenario

    return load_scenario(p)


def written(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_split_balances_costs_and_keeps_order():
    pieces = [Figure(n) for n in FIGURE_NAMES] + [ReportAnimation()]
    for loads in ([rw.cost(NetCDF()), 0.0], [0.0, 0.0], [0.5, 0.0, 0.0]):
        groups = rw.split(pieces, loads)
        assert len(groups) == len(loads)
        assert sorted(map(repr, (p for g in groups for p in g))) == sorted(map(repr, pieces))
        for g in groups:
            assert g == [p for p in pieces if p in g]  # in the given order
        total = [l0 + sum(rw.cost(p) for p in g) for l0, g in zip(loads, groups, strict=True)]
        # longest-first greedy: every side ends within the largest piece of the least loaded
        assert max(total) - min(total) <= max(rw.cost(p) for p in pieces) + 1e-12
    _, remote = rw.split(pieces, [rw.cost(NetCDF()), 0.0])
    assert ReportAnimation() in remote  # the longest piece goes to the idle side
    assert rw.split([], [1.0, 0.0]) == [[], []]
    assert rw.split([Figure("potential")], [1.0, 0.0]) == [[], [Figure("potential")]]


def test_figure_names_are_the_plotting_figures():
    from phalanx.io.plotting import FIGURES

    assert FIGURE_NAMES == tuple(FIGURES)
    assert set(rw.FIGURE_COSTS) == set(FIGURE_NAMES)


@pytest.mark.parametrize("size", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_helpers_write_the_same_files(tmp_path, size):
    """Every figure and the report's animation are byte for byte those the main process
    writes alone, with one helper (sharing with the main process) or two (the main
    process draws nothing)."""
    s = short_scenario(tmp_path)
    alone, helped = tmp_path / "alone", tmp_path / "helped"
    alone.mkdir()
    helped.mkdir()
    m1 = run_to_folder(s, alone)
    pool = rw.RenderPool.start(size)
    assert pool is not None and len(pool.workers) == size
    assert pool.draws_locally == (size == 1)
    try:
        m2 = run_to_folder(s, helped, pool=pool)
        assert all(w._proc.poll() is None for w in pool.workers)  # still serving
    finally:
        pool.close()
    assert all(w._proc.returncode == 0 for w in pool.workers)
    a, b = written(alone), written(helped)
    assert set(a) == set(b) == set(plan_outputs(s.outputs).files)
    assert {"result.nc", "metrics.json", "report.html", "trajectory.png"} <= set(a)
    for name in a:
        if name in ("result.nc", "metrics.json", "report.html"):
            continue  # wall time differs between the runs
        assert a[name] == b[name], name
    assert m1["final_potential"] == m2["final_potential"]
    # the report embeds the helpers' animation and figures: the same bytes as drawn alone
    ra, rb = a["report.html"].decode(), b["report.html"].decode()
    assert ra.count("data:image/png;base64,") == rb.count("data:image/png;base64,") == 7
    gif_a = ra.split("data:image/gif;base64,")[1].split('"')[0]
    gif_b = rb.split("data:image/gif;base64,")[1].split('"')[0]
    assert gif_a == gif_b and len(gif_a) > 1000


def test_two_helpers_leave_the_main_process_nothing_to_draw(tmp_path, monkeypatch):
    s = short_scenario(tmp_path)
    written_here = []
    real = outputs.write_piece
    monkeypatch.setattr(outputs, "write_piece",
                        lambda r, p, *a, **k: written_here.append(p) or real(r, p, *a, **k))
    out = tmp_path / "out"
    out.mkdir()
    with rw.RenderPool.start(2) as pool:
        run_to_folder(s, out, pool=pool)
    assert [type(p) for p in written_here] == [Metrics, Report]
    assert (out / "trajectory.png").stat().st_size > 0


def test_a_dead_helper_loses_nothing(tmp_path):
    """A helper killed before the run ends: the main process writes its pieces."""
    s = short_scenario(tmp_path)
    pool = rw.RenderPool.start(2)
    victim = pool.workers[1]
    os.kill(victim._proc.pid, signal.SIGKILL)
    victim._proc.wait()
    out = tmp_path / "out"
    out.mkdir()
    try:
        run_to_folder(s, out, pool=pool)
    finally:
        pool.close()
    names = set(written(out))
    assert {"result.nc", "metrics.json", "report.html", "trajectory.png", "controller.png"} <= names
    assert "data:image/gif;base64," in (out / "report.html").read_text()


def test_a_failed_piece_is_redone_and_its_error_raised(tmp_path):
    """A piece the helper cannot write is not delivered; the main process then raises
    the error it would have raised alone."""
    s = short_scenario(tmp_path)
    from phalanx.runner import run

    result = run(s)
    worker = rw.RenderWorker()
    bad = Figure("no_such_figure")
    try:
        assert worker.submit(result, [Figure("potential"), bad], tmp_path)
        got = worker.collect()
        assert set(got) == {Figure("potential")}  # the bad piece is left out
        assert got[Figure("potential")] == tmp_path / "potential.png"
        assert (tmp_path / "potential.png").stat().st_size > 0
        # the helper keeps serving after a failed piece
        assert worker.submit(result, [Figure("speeds")], tmp_path)
        assert set(worker.collect()) == {Figure("speeds")}
    finally:
        worker.close()
    with pytest.raises(ValueError, match="no_such_figure"):
        outputs.write_outputs(result, outputs.OutputPlan((bad,)), tmp_path)
    errors = {}
    plan = outputs.OutputPlan((bad, Figure("inputs")))
    outputs.write_outputs(result, plan, tmp_path, errors=errors)
    assert set(errors) == {bad} and (tmp_path / "inputs.png").exists()


def test_an_idle_helper_is_not_waited_for():
    """A command that stops before its run (a bad input) closes a helper that may still
    be importing: at once."""
    import time

    worker = rw.RenderWorker()
    t0 = time.perf_counter()
    worker.close()
    assert time.perf_counter() - t0 < 0.3  # its imports alone take longer
    assert worker._proc.returncode is not None


def test_not_started_where_it_cannot_help(monkeypatch):
    from phalanx.cli.app import Settings

    assert not Settings.from_env({"PHALANX_RENDER_WORKER": "0"}).render_worker
    assert Settings.from_env({}).render_worker
    assert rw.RenderPool.start(enabled=False) is None
    monkeypatch.setattr(rw, "available_cores", lambda: 1)
    assert rw.RenderPool.start() is None


def test_pieces_follow_the_outputs_asked_for():
    from phalanx.config.scenario import Outputs

    assert plan_outputs(Outputs(plots=False, report=False)).pieces == (Metrics(), NetCDF())
    no_plots = plan_outputs(Outputs(plots=False, report=True, animation=True), source="a.toml")
    assert no_plots.pieces == (
        Metrics(), NetCDF(), Animation(), ReportAnimation(), Report(None, "a.toml"))
    plan = plan_outputs(Outputs(report=False), fmt="svg")
    assert plan.files == ("metrics.json", "result.nc", *(f"{n}.svg" for n in FIGURE_NAMES))
    full = plan_outputs(Outputs())
    report = full.pieces[-1]
    assert report.figures == tuple(Figure(n) for n in FIGURE_NAMES)
    assert all(full.pieces.index(p) < len(full) - 1 for p in report.needs)  # written before it
    with pytest.raises(ValueError, match="figure format"):
        plan_outputs(Outputs(), fmt="jpg")


def test_close_with_uncollected_work_ends_the_helper_at_once(tmp_path):
    """An error in the main process between submit and collect: close() does not wait
    for pieces nobody will read."""
    import time

    s = short_scenario(tmp_path)
    from phalanx.runner import run

    result = run(s)
    worker = rw.RenderWorker()
    assert worker.submit(result, [ReportAnimation(), Figure("trajectory")], tmp_path)
    t0 = time.perf_counter()
    worker.close()
    assert time.perf_counter() - t0 < 2.0  # not the 5 s a waiting close() allows
    assert worker._proc.returncode is not None


def test_a_failure_in_the_main_process_keeps_the_data(tmp_path, monkeypatch):
    """A figure of the main process's share fails: the error reaches the caller, and the
    helper's pieces and result.nc (the helper's first piece) are on disk."""
    s = short_scenario(tmp_path)
    real = outputs.write_piece

    def failing(r, piece, *a, **k):
        if isinstance(piece, Figure):
            raise RuntimeError(f"drawing {piece} failed")
        return real(r, piece, *a, **k)

    monkeypatch.setattr(outputs, "write_piece", failing)
    out = tmp_path / "out"
    out.mkdir()
    with rw.RenderPool.start(1) as pool, pytest.raises(RuntimeError, match="failed"):
        run_to_folder(s, out, pool=pool)
    from phalanx.io.results import load_result

    assert load_result(out / "result.nc").dataset.sizes["time"] == 201
    assert (out / "metrics.json").exists()
    assert any(p.suffix == ".png" for p in out.iterdir())  # the helper's share


def test_without_helpers_the_data_come_first(tmp_path, monkeypatch):
    s = short_scenario(tmp_path)
    order = []
    real = outputs.write_piece
    monkeypatch.setattr(outputs, "write_piece",
                        lambda r, p, *a, **k: order.append(p) or real(r, p, *a, **k))
    run_to_folder(s, tmp_path)
    assert order[:2] == [Metrics(), NetCDF()] and len(order) == 11
    assert order[-1] == Report(tuple(Figure(n) for n in FIGURE_NAMES), None)
