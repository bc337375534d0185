"""A run's records as NumPy arrays with their dimensions: the part of an xarray.Dataset
that phalanx's own writers read, without importing xarray.

A :class:`Records` holds what :func:`phalanx.io.results.trajectory_to_dataset` puts into
a Dataset (the layout of :mod:`phalanx.io.results`): variables and coordinates, each a
NumPy array with its dimension names and attributes, and the Dataset's attributes.
:meth:`Records.to_dataset` makes the :class:`xarray.Dataset` (the arrays as they are,
not copied).

It answers the Dataset interface the figures, the animation and the report use:
``ds[name].values`` / ``.dims`` / ``.attrs`` / ``.shape``, ``name in ds``, ``ds.sizes``,
``ds.attrs``, ``ds.data_vars``, ``ds.coords`` and ``ds.isel(dim=slice)``. So a command
that draws a run it has just computed does not import xarray and pandas (about 1 s of
one core), while its helper process writes the result.nc.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np


def xr_variable(dims, data, attrs=None):
    """An :class:`xarray.Variable` of a NumPy array as it is (``fastpath``): the checks
    xarray would make (is it a dask array? a masked array? a pandas object?) import
    dask.array. Objects and dates go through xarray's conversion."""
    import xarray as xr

    data = np.asarray(data)
    if data.dtype.kind in "OMm":
        return xr.Variable(dims, data, attrs)
    return xr.Variable(dims, data, attrs, fastpath=True)


@dataclass(frozen=True)
class RecordVariable:
    """One variable: a NumPy array, its dimension names and its attributes."""

    dims: tuple[str, ...]
    values: np.ndarray
    attrs: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, ...]:
        return self.values.shape

    @property
    def dtype(self):
        return self.values.dtype

    @property
    def ndim(self) -> int:
        return self.values.ndim

    def __len__(self) -> int:
        return len(self.values)


class Records(Mapping):
    """A run's variables and coordinates (name -> :class:`RecordVariable`) and attributes.

    Parameters
    ----------
    data_vars : mapping
        name -> (dims, array[, attrs]): the data variables, in order.
    coords : mapping
        name -> (dims, array[, attrs]): the coordinates (``time``, ``robot``, ...).
    attrs : dict or None
        The Dataset's attributes.
    """

    def __init__(self, data_vars: Mapping, coords: Mapping, attrs: dict | None = None):
        def var(spec) -> RecordVariable:
            if isinstance(spec, RecordVariable):
                return spec
            dims, values, *rest = spec
            return RecordVariable(tuple(dims), np.asarray(values), dict(rest[0]) if rest else {})

        self._data = {str(k): var(v) for k, v in data_vars.items()}
        self._coords = {str(k): var(v) for k, v in coords.items()}
        self.attrs: dict = dict(attrs or {})
        sizes: dict[str, int] = {}
        for name, v in {**self._coords, **self._data}.items():
            if len(v.dims) != v.values.ndim:
                raise ValueError(f"{name}: {len(v.dims)} dimension names for an array of "
                                 f"{v.values.ndim} dimensions")
            for d, n in zip(v.dims, v.values.shape, strict=True):
                if sizes.setdefault(d, n) != n:
                    raise ValueError(f"{name}: dimension {d!r} has length {n}, elsewhere "
                                     f"{sizes[d]}")
        self._sizes = sizes

    # --- the Dataset interface the writers use -------------------------------------------

    def __getitem__(self, name: str) -> RecordVariable:
        if name in self._data:
            return self._data[name]
        return self._coords[name]

    def __iter__(self) -> Iterator[str]:  # as a Dataset: the data variables
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __contains__(self, name) -> bool:
        return name in self._data or name in self._coords

    @property
    def data_vars(self) -> Mapping[str, RecordVariable]:
        """The data variables (name -> variable), in order."""
        return dict(self._data)

    @property
    def coords(self) -> Mapping[str, RecordVariable]:
        """The coordinates (name -> variable)."""
        return dict(self._coords)

    @property
    def variables(self) -> Mapping[str, RecordVariable]:
        """Coordinates and data variables together (name -> variable)."""
        return {**self._coords, **self._data}

    @property
    def sizes(self) -> Mapping[str, int]:
        """Dimension name -> length."""
        return dict(self._sizes)

    def isel(self, **slices: slice) -> Records:
        """The records cut along dimensions (``isel(time=slice(0, k))``); slices only."""
        for d, s in slices.items():
            if not isinstance(s, slice):
                raise TypeError(f"isel({d}=...): only slices are supported here, got {s!r}")

        def cut(v: RecordVariable) -> RecordVariable:
            index = tuple(slices.get(d, slice(None)) for d in v.dims)
            return RecordVariable(v.dims, v.values[index], v.attrs)

        return Records({k: cut(v) for k, v in self._data.items()},
                       {k: cut(v) for k, v in self._coords.items()}, self.attrs)

    def copy(self) -> Records:
        """A copy of the attributes over the same arrays (as ``Dataset.copy()``)."""
        return Records(self._data, self._coords, self.attrs)

    def to_dataset(self):
        """The :class:`xarray.Dataset` of these records (the arrays are not copied)."""
        import xarray as xr

        ds = xr.Dataset({k: xr_variable(v.dims, v.values, v.attrs) for k, v in self._data.items()},
                        coords={k: xr_variable(v.dims, v.values, v.attrs)
                                for k, v in self._coords.items()})
        ds.attrs.update(self.attrs)
        return ds

    def __repr__(self) -> str:
        dims = ", ".join(f"{d}: {n}" for d, n in self._sizes.items())
        return f"<Records ({dims}): {', '.join(self._data)}>"
