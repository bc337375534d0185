"""A run's records without xarray (phalanx.io.records): the same Dataset when asked for,
the same figures, and a run that draws its figures without importing xarray."""

import pickle
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from phalanx.io.records import Records


def _records():
    t = np.linspace(0.0, 1.0, 5)
    return Records(
        {"x": (("time", "robot"), np.arange(10.0).reshape(5, 2), {"units": "m"}),
         "target_points": (("robot", "axis"), np.ones((2, 2)))},
        {"time": (("time",), t), "robot": (("robot",), [1, 2]), "axis": (("axis",), ["x", "y"])},
        {"title": "t"},
    )


def test_records_answer_the_dataset_interface_and_make_the_same_dataset():
    import xarray as xr

    r = _records()
    ds = r.to_dataset()
    assert isinstance(ds, xr.Dataset)
    assert dict(r.sizes) == dict(ds.sizes) == {"time": 5, "robot": 2, "axis": 2}
    assert list(r.data_vars) == list(ds.data_vars) == ["x", "target_points"]
    for name in ("x", "target_points", "time", "robot", "axis"):
        assert name in r and name in ds
        np.testing.assert_array_equal(r[name].values, ds[name].values)
        assert r[name].dims == ds[name].dims
    assert r["x"].attrs == ds["x"].attrs == {"units": "m"}
    assert ds.attrs == {"title": "t"}
    cut = r.isel(time=slice(0, 3))
    np.testing.assert_array_equal(cut["x"].values, ds.isel(time=slice(0, 3))["x"].values)
    assert cut.sizes["time"] == 3 and cut["target_points"].shape == (2, 2)
    assert cut.to_dataset().identical(ds.isel(time=slice(0, 3)))
    assert "nope" not in r


def test_records_refuse_inconsistent_dimensions():
    with pytest.raises(ValueError, match="'time' has length 4"):
        Records({"x": (("time",), np.zeros(5)), "y": (("time",), np.zeros(4))}, {})
    with pytest.raises(ValueError, match="1 dimension names for an array of 2"):
        Records({"x": (("time",), np.zeros((5, 2)))}, {})


def test_a_result_of_records_gives_the_dataset_of_the_trajectory_and_survives_pickling(tmp_path):
    import phalanx
    from phalanx.config.scenario import build
    from phalanx.io.results import Result, load_result, trajectory_to_dataset

    s = phalanx.load_scenario("examples/paper/example1.toml")
    s = s.model_copy(update={"simulation": s.simulation.model_copy(update={"duration": 1.0})})
    res = phalanx.run(s)
    assert isinstance(res.records, Records)
    b = build(s)
    traj, _ = phalanx.runner.simulate_built(b)
    ref = trajectory_to_dataset(traj, b, res.metrics)
    ds = res.dataset
    assert res.records is ds  # once made, the Dataset is what the writers read
    for k in ref.variables:
        np.testing.assert_array_equal(ds[k].values, ref[k].values)
        assert ds[k].dims == ref[k].dims and ds[k].attrs == ref[k].attrs
    assert set(ds.attrs) == set(ref.attrs)
    back = pickle.loads(pickle.dumps(Result(res._records, res.metrics)))
    assert isinstance(back.records, Records) and back.metrics == res.metrics
    np.testing.assert_array_equal(back.records["z"].values, ds["z"].values)
    saved = load_result(back.save(tmp_path / "result.nc"))
    np.testing.assert_array_equal(saved.dataset["x"].values, ds["x"].values)


def test_a_run_writes_its_figures_and_report_without_importing_xarray(tmp_path):
    code = textwrap.dedent(f"""
        import sys
        import phalanx
        from phalanx.io import outputs
        s = phalanx.load_scenario("examples/paper/example1.toml")
        sim = s.simulation.model_copy(update={{"duration": 1.0}})
        s = s.model_copy(update={{"simulation": sim}})
        res = phalanx.run(s)
        plan = outputs.plan_outputs(s.outputs).only(lambda p: not isinstance(p, outputs.NetCDF))
        done = outputs.write_outputs(res, plan, {str(tmp_path)!r})
        assert "xarray" not in sys.modules and "pandas" not in sys.modules, "imported"
        print(sorted(p.name for p in __import__("pathlib").Path({str(tmp_path)!r}).iterdir()))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    written = out.stdout
    for name in ("trajectory.png", "potential.png", "report.html", "metrics.json"):
        assert name in written
    assert "result.nc" not in written
