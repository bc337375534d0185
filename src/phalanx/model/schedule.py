"""Shape switching: a formation whose target changes at given times.

A :class:`ScheduledFormation` holds S formations of one structure (the same class, robot
count N, graph and static settings, e.g. S distance formations on the complete graph), the
*segments*, with their leaves stacked on a leading axis S, and their start times

    times = (t_0 = 0, t_1, ..., t_{S-1}) [s], increasing.

From t_k on (until t_{k+1}) the target is segment k:

    k(t) = searchsorted(times, t, side="right") - 1,     F(t, z) = F_{k(t)}(z),

so the potential is piecewise constant in time and, between the switches, each segment's
own: f = dF_k/dz and its rate f' along z' are the segment's closed forms
(:mod:`phalanx.model.formations`). A switch is a jump of F, f and f' (nothing smooths it).
Times within round-off of t count as reached (t is accumulated step by step in the loop:
a relative tolerance of :data:`SWITCH_RTOL` machine epsilons).

Shapes: z, zdot (N, 2) [m], [m/s]; t a scalar [s]; times (S,) [s]; every leaf of
``segments`` (S, ...), one formation's leaf shape after the S axis.

Code that has no time (figures, the shape metrics of a whole run) sees the first segment:
:meth:`ScheduledFormation.potential`, :meth:`~ScheduledFormation.gradient_rate` and
:meth:`~ScheduledFormation.shape_pairs` are segment 0's; :meth:`~ScheduledFormation.segment`
gives any other.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

#: a switch time t_k counts as reached when t >= t_k - SWITCH_RTOL * eps * max(1, |t|)
SWITCH_RTOL = 1024.0


@dataclasses.dataclass(frozen=True)
class ScheduledFormation:
    """S formations of one structure, each the target from its start time on (a pytree).

    segments: a formation whose every leaf carries a leading axis S (segment k's leaves at
    index k); times: (S,) start times [s], times[0] = 0, increasing.
    """

    segments: object
    times: Array

    @property
    def n_segments(self) -> int:
        """S, the number of segments."""
        return int(self.times.shape[0])

    @property
    def n(self) -> int:
        """N, the number of robots."""
        return self.segment(0).n

    def segment(self, k: int):
        """Segment k (static index) as a plain formation."""
        return jax.tree.map(lambda a: a[k], self.segments)

    def index(self, t: Array) -> Array:
        """k(t): the segment in force at time t [s] (an int32 scalar, 0 ... S - 1)."""
        times = jnp.asarray(self.times)
        t = jnp.asarray(t, times.dtype)
        tol = SWITCH_RTOL * jnp.finfo(times.dtype).eps * jnp.maximum(1.0, jnp.abs(t))
        k = jnp.searchsorted(times, t + tol, side="right", method="compare_all") - 1
        return jnp.clip(k, 0, self.n_segments - 1).astype(jnp.int32)

    def at(self, t: Array):
        """The formation in force at time t [s] (segment k(t), picked by a dynamic index)."""
        k = self.index(t)
        return jax.tree.map(lambda a: jax.lax.dynamic_index_in_dim(a, k, 0, keepdims=False),
                            self.segments)

    def potential_at(self, t: Array, z: Array) -> Array:
        """F(t, z) = F_{k(t)}(z). z: (N, 2) [m]. Returns a scalar."""
        return self.at(t).potential(z)

    def gradient_at(self, t: Array, z: Array) -> Array:
        """f = dF_{k(t)}/dz, (N, 2)."""
        return self.at(t).gradient(z)

    def gradient_rate_at(self, t: Array, z: Array, zdot: Array) -> tuple[Array, Array]:
        """(f, f') of segment k(t) at z along zdot, (N, 2) each (the segment's closed form)."""
        return self.at(t).gradient_rate(z, zdot)

    # --- without a time: the first segment ------------------------------------------

    def potential(self, z: Array) -> Array:
        """F of the first segment (the target at t = 0). z: (N, 2) [m]."""
        return self.segment(0).potential(z)

    def gradient(self, z: Array) -> Array:
        """f of the first segment, (N, 2)."""
        return self.segment(0).gradient(z)

    def gradient_rate(self, z: Array, zdot: Array) -> tuple[Array, Array]:
        """(f, f') of the first segment, (N, 2) each."""
        return self.segment(0).gradient_rate(z, zdot)

    def shape_pairs(self):
        """The first segment's ``shape_pairs()`` (i, j, target)."""
        return self.segment(0).shape_pairs()

    @property
    def target_distance(self):
        """(N, N) target distances [m] of the first segment (for figures)."""
        return self.segment(0).target_distance

    def segment_pairs(self) -> list:
        """Every segment's ``shape_pairs()``, in time order (for the metrics of each)."""
        return [self.segment(k).shape_pairs() for k in range(self.n_segments)]

    def start_times(self) -> np.ndarray:
        """(S,) the segments' start times [s] (host values)."""
        return np.asarray(self.times, dtype=float)


jax.tree_util.register_dataclass(
    ScheduledFormation, data_fields=["segments", "times"], meta_fields=[]
)


class ScheduleStructureError(ValueError):
    """Segments that cannot be stacked: another class, robot count, graph or static setting.

    segment: the index of the first segment that differs from segment 0.
    """

    def __init__(self, segment: int, message: str):
        super().__init__(message)
        self.segment = segment


def scheduled_formation(segments: Sequence, times: Sequence[float], dtype=None
                        ) -> ScheduledFormation:
    """Stack formations of one structure into a :class:`ScheduledFormation`.

    Parameters
    ----------
    segments : sequence of formations
        S >= 1 formations (:mod:`phalanx.model.formations` pytrees) with the same tree
        structure (class, static fields) and leaf shapes and dtypes.
    times : sequence of float
        (S,) start times [s]: times[0] = 0 and increasing.
    dtype : dtype or None
        Float type of ``times`` (default: that of the first float leaf, else float64).

    Returns
    -------
    ScheduledFormation
        Raises :class:`ScheduleStructureError` (one line naming the first segment that
        differs and how) or ValueError (times not starting at 0 or not increasing).
    """
    segments = list(segments)
    t = np.asarray(times, dtype=float)
    if len(segments) == 0 or t.shape != (len(segments),):
        raise ValueError(f"{len(segments)} segments and {t.size} times: give one time each")
    if t[0] != 0.0 or np.any(np.diff(t) <= 0):
        raise ValueError(f"times = {t.tolist()}: start at 0 and increase")
    leaves0, tree0 = jax.tree.flatten(segments[0])
    for k, seg in enumerate(segments[1:], start=1):
        leaves, tree = jax.tree.flatten(seg)
        if tree != tree0:
            a, b = type(segments[0]).__name__, type(seg).__name__
            raise ScheduleStructureError(
                k, f"segment {k} is a {b} and segment 0 a {a}" if a != b else
                f"segment {k} has other static settings than segment 0 ({tree} against {tree0})"
            )
        for a, b in zip(leaves0, leaves, strict=True):
            if np.shape(a) != np.shape(b) or jnp.asarray(a).dtype != jnp.asarray(b).dtype:
                raise ScheduleStructureError(
                    k, f"segment {k} has an array of shape {np.shape(b)} where segment 0 has "
                    f"{np.shape(a)} (another robot count or graph)"
                )
    stacked = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *segments)
    if dtype is None:
        floats = [jnp.asarray(x).dtype for x in leaves0
                  if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
        dtype = floats[0] if floats else jnp.float64
    return ScheduledFormation(segments=stacked, times=jnp.asarray(t, dtype))
