"""The metrics of a run whose records come in chunks, without holding them all.

A streamed run (:func:`phalanx.runner.run_streamed`) has its records in consecutive
chunks that share one record: chunk k ends with the record that starts chunk k + 1. The
metrics of :func:`phalanx.analysis.metrics.compute_metrics` of each chunk fold into the
metrics of the whole run exactly, because every metric is one of

- a value at the end (``final_potential``, ``shape_error``, ``duration_s``, the
  divergence and the controller state's counts): the last chunk's;
- an extremum (``peak_*``, ``min_distance``, ``min_clearance``): over the chunks;
- a sum over consecutive pairs of records (``control_effort``, a trapezoid rule, and
  ``collisions``, contacts that start between two records): over the chunks, each pair
  of records lying in exactly one chunk;
- ``settling_time_s``, the time after which the shape error stays below its threshold:
  the last chunk's, unless no record of that chunk is above the threshold, in which case
  it is the earlier chunks' (see :meth:`MetricsFold.add`);
- ``centroid_drift``, from the first and last records' centroids, which the caller gives.

:class:`MetricsFold` keeps one dict whatever the number of chunks. The metrics of a
formation whose target changes in time (``segments``) and of a moving formation
(``tracking_error``) are not folded: such runs are not streamed.
"""

from __future__ import annotations

import numpy as np

#: keys folded by their largest (None: no value) and smallest value
_MAX = ("peak_force", "peak_torque", "peak_wheel_speed_ratio", "peak_wheel_torque_ratio")
_MIN = ("min_distance", "min_clearance")
_SUM = ("control_effort", "collisions")


def _fold(a, b, pick):
    if a is None:
        return b
    if b is None:
        return a
    return pick(a, b)


class MetricsFold:
    """The metrics of a run, folded from the metrics of its consecutive chunks.

    >>> fold = MetricsFold(centroid0)                      # doctest: +SKIP
    >>> for chunk in chunks:
    ...     fold.add(compute_metrics(...chunk...), t0=chunk.t[0])
    >>> metrics = fold.result(centroid1)

    Parameters
    ----------
    centroid0 : ndarray
        (2,) centroid [m] of the look-ahead points at the first record.
    """

    def __init__(self, centroid0: np.ndarray):
        self.centroid0 = np.asarray(centroid0, float)
        self.m: dict | None = None

    def add(self, m: dict, t0: float) -> None:
        """Fold in the metrics ``m`` of the next chunk, whose first record is at ``t0`` [s]
        (the previous chunk's last record).

        Settling: a chunk whose settling time is its first record's time has no record
        above the threshold, so the run settled where the earlier chunks say; a later
        time, or None (above the threshold at its end), is the run's."""
        m = dict(m)
        if "segments" in m or "tracking_error" in m:
            raise ValueError("the metrics of a changing or moving formation do not fold: "
                             "run it in one piece")
        if self.m is None:
            self.m = m
            return
        acc = self.m
        for k in _MAX:
            if k in m:
                m[k] = _fold(acc.get(k), m[k], max)
        for k in _MIN:
            if k in m:
                m[k] = _fold(acc.get(k), m[k], min)
        for k in _SUM:
            if k in m:
                m[k] = _fold(acc.get(k), m[k], lambda a, b: a + b)
        if m["settling_time_s"] is not None and m["settling_time_s"] == float(t0):
            m["settling_time_s"] = acc["settling_time_s"]
        self.m = m

    def result(self, centroid1: np.ndarray) -> dict:
        """The run's metrics; centroid1: (2,) the centroid at the last valid record."""
        if self.m is None:
            raise ValueError("no chunk was added")
        out = dict(self.m)
        out["centroid_drift"] = float(np.linalg.norm(np.asarray(centroid1, float)
                                                     - self.centroid0))
        return out
