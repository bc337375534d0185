"""Streamed runs (``[outputs] stream``, :func:`phalanx.run_streamed`): the file holds every
record of the run, the metrics are those of the run in one piece, memory holds a bounded
number of records, and the metrics fold over chunks exactly (settling, contacts)."""

import json

import numpy as np
import pytest
import xarray as xr
from conftest import cli

import phalanx
from phalanx.analysis.chunked import MetricsFold
from phalanx.analysis.metrics import pair_contacts, settling_time
from phalanx.io.results import _clean

EXAMPLE = "examples/safety/crossing_cbf.toml"


def _crossing(**over):
    """Example I's robots with bodies and no filter (two touch on the way), 3 s."""
    d = phalanx.load_scenario(EXAMPLE).model_dump()
    d["safety"] = {"kind": "none"}
    d["simulation"]["duration"] = 3.0
    d["outputs"] = {"plots": False, "report": False, **over}
    return phalanx.scenario_from_dict(d)


def _same_metrics(a: dict, b: dict):
    assert set(a) == set(b)
    for k in a:
        if k == "wall_time_s":
            continue
        if isinstance(a[k], float) and isinstance(b[k], float):
            assert b[k] == pytest.approx(a[k], rel=1e-12, abs=1e-15), k
        else:
            assert b[k] == a[k], k


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    r = phalanx.run(_crossing())
    path = tmp_path_factory.mktemp("whole") / "result.nc"
    r.save(path)
    return r, path


@pytest.mark.parametrize("chunk", [12, 75])
def test_streamed_file_and_metrics_are_the_whole_runs(whole, tmp_path, chunk):
    r, path = whole
    assert r.metrics["collisions"] >= 1 and r.metrics["settling_time_s"] is not None
    rs = phalanx.run_streamed(_crossing(), tmp_path / "s.nc", chunk_records=chunk,
                              keep_records=40)
    _same_metrics(r.metrics, rs.metrics)
    a = xr.open_dataset(path, engine="h5netcdf").load()
    b = xr.open_dataset(tmp_path / "s.nc", engine="h5netcdf").load()
    assert a.sizes == b.sizes and a.sizes["time"] == 301
    for v in a.variables:
        if v == "potential":  # F of the records, evaluated in chunks: round-off
            np.testing.assert_allclose(b[v].values, a[v].values, rtol=1e-12, atol=1e-15)
        else:
            np.testing.assert_array_equal(b[v].values, a[v].values, err_msg=v)
    assert {k: v for k, v in a.attrs.items() if k != "metrics"} == {
        k: v for k, v in b.attrs.items() if k != "metrics"}
    _same_metrics(json.loads(a.attrs["metrics"]), json.loads(b.attrs["metrics"]))
    # in memory: every 8th record (300 / 40 rounded up) and the final one
    kept = rs.dataset
    assert kept.attrs["streamed_every"] == 8
    np.testing.assert_array_equal(kept["time"].values, a["time"].values[[*range(0, 300, 8), 300]])
    np.testing.assert_array_equal(kept["x"].values[-1], a["x"].values[-1])


def test_a_diverging_run_streams_its_valid_records_and_stops(tmp_path):
    d = {"name": "dense", "robots": {"count": 40, "m": 0.2, "J": 1.0, "L": 0.1,
                                     "random": {"seed": 1}},
         "formation": {"shape": "polygon", "radius": 1.0},
         "controller": {"kind": "feedback_linearization", "k1": 15.0, "k2": 4.0},
         "simulation": {"dt": 0.01, "duration": 0.4},
         "outputs": {"plots": False, "report": False}}
    s = phalanx.scenario_from_dict(d)
    r = phalanx.run(s)
    assert r.metrics["diverged"]
    seen = []
    rs = phalanx.run_streamed(s, tmp_path / "s.nc", chunk_records=4,
                              on_progress=lambda t, n, w: seen.append(n))
    _same_metrics(r.metrics, rs.metrics)
    assert seen[-1] < s.simulation.n_steps  # no chunks after the divergence
    b = xr.open_dataset(tmp_path / "s.nc", engine="h5netcdf").load()
    np.testing.assert_array_equal(b["time"].values, r.dataset["time"].values)
    np.testing.assert_array_equal(b["x"].values, r.dataset["x"].values)


def test_settling_and_contacts_fold_over_any_chunks():
    """Random error series and random walks of discs, cut at random places into chunks that
    share their boundary record: the folded settling time and contact count are the whole
    series'."""
    rng = np.random.default_rng(7)
    for trial in range(200):
        n_rec = int(rng.integers(2, 60))
        t = np.arange(n_rec) * 0.1
        err = rng.uniform(0, 1, n_rec) * (rng.uniform() < 0.5 or np.linspace(2, 0, n_rec))
        thr = 0.5
        xy = np.cumsum(rng.normal(0, 0.05, (n_rec, 4, 2)), 0) + rng.uniform(-0.3, 0.3, (4, 2))
        radius = np.full(4, 0.1)
        cuts = np.sort(rng.choice(np.arange(1, n_rec - 1), size=min(n_rec - 2, int(
            rng.integers(0, 6))), replace=False)) if n_rec > 2 else np.array([], int)
        bounds = [0, *cuts.tolist(), n_rec - 1]
        fold = MetricsFold(np.zeros(2))
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            sl = slice(a, b + 1)  # the chunk's records, its last shared with the next
            events, c_min, d_min = pair_contacts(xy[sl], radius)
            fold.add({"settling_time_s": settling_time(t[sl], err[sl], thr),
                      "collisions": events, "min_clearance": c_min, "min_distance": d_min},
                     t0=float(t[a]))
        m = fold.result(np.zeros(2))
        events, c_min, d_min = pair_contacts(xy, radius)
        assert m["settling_time_s"] == settling_time(t, err, thr), (trial, bounds)
        assert (m["collisions"], m["min_clearance"], m["min_distance"]) == (events, c_min, d_min)


def test_stream_from_the_command_line(tmp_path, capsys):
    """``[outputs] stream = true``: result.nc, metrics.json and the figures; the metrics are
    the run's in one piece; a moving formation is refused in one line, exit 2."""
    text = open(EXAMPLE).read()
    text = text[:text.index("[safety]")] + text[text.index("[[obstacles]]"):]
    text = text.replace("duration = 12.0", "duration = 3.0")
    path = tmp_path / "s.toml"
    path.write_text(text + "\n[outputs]\nreport = false\nstream = true\n")
    code, _, err = cli(capsys, "run", path, "--out", tmp_path / "o", "--quiet")
    assert code == 0, err
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    expect = _clean(phalanx.run(_crossing()).metrics)
    _same_metrics(expect, {**m, "wall_time_s": expect["wall_time_s"]})
    assert (tmp_path / "o" / "trajectory.png").exists()
    loaded = phalanx.load_result(tmp_path / "o" / "result.nc")
    assert loaded.dataset.sizes["time"] == 301
    path.write_text(text + "\n[formation.motion]\nkind = \"velocity\"\nvelocity = [0.1, 0.0]\n"
                    "\n[outputs]\nstream = true\n")
    code, _, err = cli(capsys, "run", path, "--out", tmp_path / "o2", "--quiet")
    assert code == 2 and err.count("\n") == 1, err
    assert "outputs.stream" in err and "formation.motion" in err, err
    assert not (tmp_path / "o2").exists()


def test_a_streamed_run_is_estimated_at_its_chunk_not_its_duration():
    """The resource check counts a streamed run's chunk and kept records: an hour of 100
    robots recorded every step is refused in memory under a 2 GB limit and fits streamed,
    and the streamed estimate does not grow with the duration."""
    from phalanx.config.scenario import check_resources, estimate, stream_keep_records
    from phalanx.errors import ScenarioError

    def hour(stream, duration=3600.0):
        return phalanx.Scenario.model_validate({
            "robots": {"count": 100, "random": {"seed": 0, "x": [-10, 10], "y": [-10, 10]}},
            "formation": {"shape": "polygon", "radius": 5.0, "graph": "knn", "neighbors": 6},
            "simulation": {"dt": 0.01, "duration": duration},
            "outputs": {"stream": stream}})

    with pytest.raises(ScenarioError, match="record_every"):
        check_resources(hour(False), limit_bytes=2 * 10**9)
    assert check_resources(hour(True), limit_bytes=2 * 10**9)["records"] == 360_001
    assert estimate(hour(True))["records_bytes"] == estimate(hour(True, 600.0))["records_bytes"]
    assert stream_keep_records(100) == 1747 and stream_keep_records(10**5) == 2
