"""Reading a result.nc: checked (a phalanx result, of this format version), one line for
each way it can be wrong. Below :mod:`phalanx.io.results`, so that the figures
(:mod:`phalanx.io.plotting`) read files without importing what a Result shows."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from phalanx._version import __version__
from phalanx.errors import ResultFileError

if TYPE_CHECKING:
    import xarray as xr

FORMAT_VERSION = 1


def read_result_file(path: str | Path) -> tuple[xr.Dataset, dict]:
    """Read a result.nc written by :meth:`phalanx.io.results.Result.save`: its dataset
    and its metrics (what :func:`phalanx.io.results.load_result` makes a Result of).

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    tuple
        ``(xarray.Dataset, dict of metrics)``.

    Raises
    ------
    ResultFileError
        One line, when the file is missing, unreadable, not a phalanx result or of
        another format version.
    """
    import xarray as xr

    path = Path(path)
    if not path.exists():
        raise ResultFileError(f"{path}: no such file: give the result.nc of a run")
    try:
        ds = xr.open_dataset(path, engine="h5netcdf").load()
    except Exception as e:  # noqa: BLE001 - any reader failure is the file's fault here
        raise ResultFileError(
            f"{path}: not a readable NetCDF result ({e.__class__.__name__}): "
            "give the result.nc of a run"
        ) from e
    ver = ds.attrs.get("format_version")
    if ver is None or "phalanx_version" not in ds.attrs:
        raise ResultFileError(
            f"{path}: not a phalanx result (no phalanx_version attribute): "
            "give the result.nc of a run"
        )
    if int(ver) != FORMAT_VERSION:
        raise ResultFileError(
            f"{path}: result format {ver} (phalanx {ds.attrs['phalanx_version']}) is not "
            f"readable by phalanx {__version__} (format {FORMAT_VERSION}): rerun the scenario "
            "with this version"
        )
    metrics = json.loads(ds.attrs.get("metrics", "{}"))
    return ds, metrics
