"""Results: a run as an :class:`xarray.Dataset`, its metrics, NetCDF in and out.

A :class:`Result` of a run just computed holds its records as NumPy arrays
(:class:`~phalanx.io.records.Records`, the same layout); the Dataset, and the import of
xarray, come when ``result.dataset`` is first asked for (writing result.nc does).

Layout of ``result.nc`` (dimensions ``time``, ``robot`` numbered from 1, ``axis`` = x, y,
``input`` = F, tau):

- ``x``, ``y``, ``theta``, ``v``, ``omega`` (time, robot): plant states [m, rad, m/s, rad/s];
- ``z``, ``zdot`` (time, robot, axis): look-ahead points and their velocities;
- ``u_cmd``, ``u``, ``d`` (time, robot, input): commands, inputs after the actuators, disturbances;
- ``potential``, ``shape_error`` (time): F(z) and the RMS shape error [m];
- ``ctrl_*``: the controller's recorded diagnostics;
- ``target_points`` (robot, axis), ``target_distance`` (robot, robot_j; up to 2000 robots),
  ``fail_time`` (robot), ``L`` (robot);
- attributes: ``scenario`` (JSON), ``phalanx_version``, ``format_version``, ``metrics`` (JSON),
  ``status``, ``scene`` (JSON of :meth:`phalanx.model.scene.Scene.to_json`: body radii,
  obstacles, arena [m]; absent from files of earlier versions), and the simulation settings.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from phalanx._version import __version__
from phalanx.io.numbers import format_number  # noqa: F401 - where it was first
from phalanx.io.records import Records, xr_variable
from phalanx.io.resultfile import FORMAT_VERSION, read_result_file

if TYPE_CHECKING:
    import xarray as xr


def _clean(obj):
    """Metrics as strict JSON: NaN and inf become None."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, (np.floating,)):
        return _clean(float(obj))
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


class Result:
    """One run: its dataset and its metrics.

    Parameters
    ----------
    dataset : xarray.Dataset or phalanx.io.records.Records
        The trajectory (layout in the module docstring). Given as :class:`Records` (as
        :func:`phalanx.runner.run` makes it), the Dataset is made when first asked for.
    metrics : dict
        Metric name -> value (see :mod:`phalanx.analysis.metrics`).
    """

    __slots__ = ("_records", "_dataset", "metrics")

    def __init__(self, dataset, metrics: dict):
        self._records = dataset if isinstance(dataset, Records) else None
        self._dataset = None if isinstance(dataset, Records) else dataset
        self.metrics = metrics

    @property
    def dataset(self) -> xr.Dataset:
        """The trajectory as an :class:`xarray.Dataset` (made once, then kept)."""
        if self._dataset is None:
            self._dataset = self._records.to_dataset()
        return self._dataset

    @dataset.setter
    def dataset(self, ds) -> None:
        self._records, self._dataset = (ds, None) if isinstance(ds, Records) else (None, ds)

    @property
    def records(self):
        """The trajectory as phalanx's writers read it: the Dataset once it exists (it may
        have been changed), else the :class:`~phalanx.io.records.Records` it is made from
        (no xarray needed)."""
        return self._dataset if self._dataset is not None else self._records

    def __getstate__(self):
        return (self._records, self._dataset, self.metrics)

    def __setstate__(self, state) -> None:
        self._records, self._dataset, self.metrics = state

    def __repr__(self) -> str:
        return f"Result(dataset={self.records!r}, metrics=<{len(self.metrics)} metrics>)"

    @property
    def diverged(self) -> bool:
        """Whether the run diverged (the metric ``diverged``)."""
        return bool(self.metrics.get("diverged"))

    def save(self, path: str | Path) -> Path:
        """Write the dataset, metrics in its attributes, to NetCDF (h5netcdf).

        Parameters
        ----------
        path : str or Path
            The file to write (``result.nc``).

        Returns
        -------
        Path
        """
        path = Path(path)
        ds = self.dataset.copy()
        ds.attrs["metrics"] = json.dumps(_clean(self.metrics))
        _write_netcdf(ds, path)
        return path

    def write_metrics(self, path: str | Path) -> Path:
        """Write the metrics as strict JSON (NaN and inf as null), indented.

        Parameters
        ----------
        path : str or Path
            The file to write (``metrics.json``).

        Returns
        -------
        Path
        """
        path = Path(path)
        path.write_text(json.dumps(_clean(self.metrics), indent=2) + "\n")
        return path

    @property
    def scene(self):
        """The run's :class:`~phalanx.model.scene.Scene` (the attribute ``scene``), or None
        for a result file written without one."""
        return scene_of(self.records)

    @property
    def scenario(self) -> dict:
        """The scenario of the run, every default filled in (the attribute ``scenario``)."""
        return json.loads(self.records.attrs.get("scenario", "{}"))

    def _repr_html_(self) -> str:
        """How a notebook shows a Result: its metrics (rounded, :func:`format_number`) and
        the trajectory figure as an inline PNG. Needs no display (figures are drawn with
        Agg); a figure that cannot be drawn is replaced by one line saying why."""
        from phalanx.io.report import esc, metrics_table

        title = esc(self.records.attrs.get("title", "run"))
        status = " (diverged)" if self.diverged else ""
        parts = [f"<h4>phalanx result: {title}{status}</h4>", metrics_table(self)]
        try:
            from phalanx.io.plotting import plot_trajectory
            from phalanx.io.report import _image, _png_bytes

            png = _png_bytes(plot_trajectory(self.records))
            parts.append(
                "<div>" + _image(png, "image/png", f"trajectory of {title}", "fig") + "</div>"
            )
        except Exception as e:  # noqa: BLE001 - a notebook's view never fails on a figure
            parts.append(f"<p>(no trajectory figure: {esc(type(e).__name__)}: {esc(e)})</p>")
        return "<div class='phalanx-result'>" + "".join(parts) + "</div>"


def _import_netcdf_writer() -> None:
    """Import what writing a result.nc needs, e.g. in a thread while a run compiles:
    h5netcdf and h5py, and dask.array, which xarray's encoding of the string attributes
    imports to check whether an array is a dask array."""
    import h5netcdf  # noqa: F401
    from xarray.backends import H5NetCDFStore  # noqa: F401

    try:
        from xarray.namedarray.pycompat import array_type

        array_type("dask")  # imports dask.array once, remembered by xarray
    except Exception:  # noqa: BLE001 - xarray's private helper moved: import it directly
        import importlib.util

        if importlib.util.find_spec("dask") is not None:
            import dask.array  # noqa: F401


def _write_netcdf(ds: xr.Dataset, path: Path) -> None:
    """``ds.to_netcdf(path, engine="h5netcdf")``, the same file, without importing
    dask.distributed (an optional dependency), which ``to_netcdf`` does to find out which
    lock a dask scheduler needs: the data here are NumPy arrays, written under xarray's
    HDF5 lock. Falls back to ``to_netcdf`` if xarray's store API changes."""
    try:
        from xarray.backends import H5NetCDFStore
        from xarray.backends.locks import HDF5_LOCK

        store = H5NetCDFStore.open(str(path), mode="w", lock=HDF5_LOCK)
    except Exception:  # noqa: BLE001 - any problem: the documented way
        ds.to_netcdf(path, engine="h5netcdf")
        return
    try:
        ds.dump_to_store(store)
    except Exception:  # noqa: BLE001 - the documented way, which raises what is wrong
        store.close()
        path.unlink(missing_ok=True)
        ds.to_netcdf(path, engine="h5netcdf")
        return
    store.close()


#: a Variable of a NumPy array as it is (:func:`phalanx.io.records.xr_variable`)
_variable = xr_variable


def scene_of(ds: xr.Dataset):
    """The :class:`~phalanx.model.scene.Scene` stored in a run's dataset (the attribute
    ``scene``), or None when it has none (a file of an earlier version)."""
    from phalanx.model.scene import scene_from_attrs

    return scene_from_attrs(ds.attrs)


def load_result(path: str | Path) -> Result:
    """Read a result.nc written by :meth:`Result.save`.

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    Result

    Raises
    ------
    ResultFileError
        One line, when the file is missing, unreadable, not a phalanx result or of
        another format version (:func:`phalanx.io.resultfile.read_result_file`).
    """
    ds, metrics = read_result_file(path)
    return Result(ds, metrics)


#: swarms up to this size carry the (N, N) ``target_distance`` table in their dataset
TARGET_TABLE_MAX_N = 2000


def trajectory_to_dataset(
    traj, built, metrics: dict, extra_attrs: dict | None = None
) -> xr.Dataset:
    """The valid records of a trajectory as a Dataset (records after a divergence are dropped):
    :func:`trajectory_records` as an :class:`xarray.Dataset`. Same parameters."""
    return trajectory_records(traj, built, metrics, extra_attrs).to_dataset()


def trajectory_records(
    traj, built, metrics: dict, extra_attrs: dict | None = None
) -> Records:
    """The valid records of a trajectory (records after a divergence are dropped), without
    xarray: what :func:`trajectory_to_dataset` makes a Dataset of.

    Parameters
    ----------
    traj : phalanx.sim.core.Trajectory
        The recorded trajectory, R records of N robots.
    built : phalanx.config.scenario.BuiltRun
        The run as built from its scenario.
    metrics : dict
        Its metrics, stored as the attribute ``metrics`` (JSON).
    extra_attrs : dict or None
        Further attributes.

    Returns
    -------
    phalanx.io.records.Records
        The layout of the module docstring.
    """
    from phalanx.analysis.metrics import lookahead_points, shape_error_series

    s = built.scenario
    nv = int(traj.n_valid)
    t = np.asarray(traj.t)[:nv]
    plant = np.asarray(traj.plant)[:nv]
    n = plant.shape[1]
    L = np.asarray(built.system.robots.L)
    z = lookahead_points(plant, L)
    th, v, om = plant[..., 2], plant[..., 3], plant[..., 4]
    zdot = np.stack(
        [v * np.cos(th) - L * om * np.sin(th), v * np.sin(th) + L * om * np.cos(th)], -1
    )
    pairs = built.system.formation.shape_pairs()
    tp = built.target_points
    if tp is None:
        from phalanx.model.geometry import points_from_distances

        tp = points_from_distances(np.asarray(built.system.formation.target_distance))
    coords = {"time": t, "robot": np.arange(1, n + 1), "axis": ["x", "y"], "input": ["F", "tau"]}
    data = {
        "x": (("time", "robot"), plant[..., 0], {"units": "m", "long_name": "robot centre x"}),
        "y": (("time", "robot"), plant[..., 1], {"units": "m", "long_name": "robot centre y"}),
        "theta": (("time", "robot"), plant[..., 2], {"units": "rad", "long_name": "heading"}),
        "v": (("time", "robot"), plant[..., 3], {"units": "m/s", "long_name": "forward speed"}),
        "omega": (("time", "robot"), plant[..., 4], {"units": "rad/s", "long_name": "turn rate"}),
        "z": (("time", "robot", "axis"), z, {"units": "m", "long_name": "look-ahead point"}),
        "zdot": (
            ("time", "robot", "axis"),
            zdot,
            {"units": "m/s", "long_name": "look-ahead velocity"},
        ),
        "u_cmd": (
            ("time", "robot", "input"),
            np.asarray(traj.u_cmd)[:nv],
            {"long_name": "commanded (F [N], tau [N m])"},
        ),
        "u": (
            ("time", "robot", "input"),
            np.asarray(traj.u)[:nv],
            {"long_name": "applied (F [N], tau [N m])"},
        ),
        "d": (
            ("time", "robot", "input"),
            np.asarray(traj.d)[:nv],
            {"long_name": "disturbance (F [N], tau [N m])"},
        ),
        "potential": (
            ("time",),
            np.asarray(traj.potential)[:nv],
            {"long_name": "formation potential F"},
        ),
        "shape_error": (
            ("time",),
            shape_error_series(z, pairs),
            {"units": "m", "long_name": "RMS shape error"},
        ),
        "target_points": (("robot", "axis"), np.asarray(tp), {"units": "m"}),
        "fail_time": (("robot",), np.asarray(built.system.failures.fail_time), {"units": "s"}),
        "L": (("robot",), L, {"units": "m"}),
    }
    if n <= TARGET_TABLE_MAX_N:  # the N x N table of target distances, for small swarms
        data["target_distance"] = (("robot", "robot_j"),
                                   np.asarray(built.system.formation.target_distance),
                                   {"units": "m"})
    for k, a in traj.aux.items():
        a = np.asarray(a)[:nv]
        dims = ("time", "robot") + tuple(f"ctrl_{k}_{i}" for i in range(a.ndim - 2))
        if a.ndim >= 3 and a.shape[2] == 2 and a.ndim == 3:
            dims = ("time", "robot", "axis")
        data[f"ctrl_{k}"] = (dims, a)
    ds = Records(data, {k: ((k,), v) for k, v in coords.items()})
    cfg = built.cfg
    ds.attrs.update(
        {
            "title": s.name,
            "scenario": s.model_dump_json(),
            "phalanx_version": __version__,
            "format_version": FORMAT_VERSION,
            "loop": cfg.loop,
            "dt": cfg.dt,
            "substeps": cfg.substeps,
            "record_every": cfg.record_every,
            "status": int(traj.status),
            "metrics": json.dumps(_clean(metrics)),
        }
    )
    scene = getattr(built, "scene", None)
    if scene is None and hasattr(s, "scene"):
        scene = s.scene()
    if scene is not None:
        ds.attrs["scene"] = scene.to_json()
    if extra_attrs:
        ds.attrs.update(extra_attrs)
    return ds


class ResultAppender:
    """A result.nc written a chunk of records at a time (a streamed run).

    The first chunk's Dataset (:func:`trajectory_to_dataset`) makes the file, with
    ``time`` an unlimited dimension; each later chunk's records are appended along it
    (the HDF5 datasets along ``time`` resized in place, the file kept open between
    chunks); :meth:`close` writes the run's metrics and status into the attributes. The
    file is the one :meth:`Result.save` writes of the whole run: the same variables,
    attributes and values.

    Parameters
    ----------
    path : str or Path
        The file to write (it is replaced).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.length = 0
        self._axes: dict[str, int] | None = None
        self._file = None

    def append(self, ds: xr.Dataset) -> None:
        """Append the records of ``ds`` (the layout of :func:`trajectory_to_dataset`; the
        same variables and robots as the first)."""
        n = ds.sizes["time"]
        if self._axes is None:
            self._axes = {k: v.dims.index("time") for k, v in ds.variables.items()
                          if "time" in v.dims}
            # HDF5 chunks of one append each (h5py's own guess for an unlimited dimension,
            # tens of records, makes appends 1.5x and reads 2x slower: bench/README.md)
            c = max(1, n)
            enc = {k: {"chunksizes": tuple(c if d == "time" else ds.sizes[d]
                                           for d in ds[k].dims)} for k in self._axes}
            ds.to_netcdf(self.path, engine="h5netcdf", unlimited_dims=["time"], encoding=enc)
            self.length = n
            return
        if n == 0:
            return
        if self._file is None:
            import h5py

            self._file = h5py.File(self.path, "a")
        end = self.length + n
        for k, axis in self._axes.items():
            d = self._file[k]
            d.resize(end, axis=axis)
            where = [slice(None)] * d.ndim
            where[axis] = slice(self.length, end)
            d[tuple(where)] = np.asarray(ds[k].values)
        self.length = end

    def close(self, metrics: dict | None = None, status: int | None = None) -> Path:
        """Close the file, writing the run's metrics (JSON) and status into its attributes
        when given."""
        if self._file is None and self._axes is not None and metrics is not None:
            import h5py

            self._file = h5py.File(self.path, "a")
        if self._file is not None:
            if metrics is not None:
                self._file.attrs["metrics"] = json.dumps(_clean(metrics))
            if status is not None:
                self._file.attrs["status"] = np.int64(status)
            self._file.close()
            self._file = None
        return self.path
