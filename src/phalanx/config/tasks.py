"""Scenario tables for formation tasks: ``[formation.motion]`` (a moving formation) and
``[communication]`` (what each robot hears of the others, late and not always).

Lengths in metres, times in seconds, rates in hertz. The models are
:mod:`phalanx.model.motion` and :mod:`phalanx.model.communication`; the cross-checks that
need the rest of the scenario (robot numbers, the time step) are in
:class:`phalanx.config.scenario.Scenario`.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False, strict=True)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False, strict=True)]
Point = tuple[FiniteFloat, FiniteFloat]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True)


class FormationMotion(_Strict):
    """``[formation.motion]``: the reference motion of the shape (:mod:`phalanx.model.motion`).

    kind ``velocity``: ``velocity = [vx, vy]`` [m/s] of the centroid, ``rotation_rate``
    [rad/s] of the shape, ``start`` [m] the centroid at t = 0 (default: the target points'
    centroid). kind ``circle``: ``center`` [m], ``radius`` [m], ``period`` [s] (the centroid
    starts at center + (radius, 0) and goes round counter-clockwise). kind ``waypoints``:
    ``points = [[x, y], ...]`` [m] (two or more) and ``speed`` [m/s]; the centroid starts at
    the first point and stops at the last. gain [1/s]: the tracking gain k of (M2).
    """

    kind: Literal["velocity", "circle", "waypoints"]
    velocity: Point = (0.0, 0.0)
    rotation_rate: FiniteFloat = 0.0
    start: Point | None = None
    center: Point = (0.0, 0.0)
    radius: PositiveFloat = 1.0
    period: PositiveFloat = 20.0
    points: list[Point] | None = None
    speed: PositiveFloat = 0.2
    gain: PositiveFloat = 1.0

    @model_validator(mode="after")
    def _keys(self):
        given = self.model_fields_set
        own = {"velocity": {"velocity", "rotation_rate", "start"},
               "circle": {"center", "radius", "period"},
               "waypoints": {"points", "speed"}}
        for kind, keys in own.items():
            if kind != self.kind:
                for k in sorted(keys & given - own[self.kind]):
                    raise ValueError(
                        f"formation.motion.{k} belongs to kind = '{kind}', not '{self.kind}': "
                        f"remove it or set kind = '{kind}'"
                    )
        if self.kind == "waypoints":
            pts = self.points or []
            if len(pts) < 2:
                raise ValueError(
                    f"formation.motion.points has {len(pts)} point(s): a waypoint path needs "
                    "at least two, e.g. points = [[0, 0], [2, 0]]"
                )
            for k in range(1, len(pts)):
                if math.dist(pts[k], pts[k - 1]) == 0:
                    raise ValueError(
                        f"formation.motion.points[{k}] = {list(pts[k])} repeats the point "
                        "before it: remove it"
                    )
        return self

    def build(self, target_points, dtype):
        """The :class:`~phalanx.model.motion.Motion` (target_points (N, 2) [m] for the
        default start of a ``velocity`` motion)."""
        from phalanx.model.motion import motion

        if self.kind == "velocity":
            start = self.start if self.start is not None else tuple(target_points.mean(axis=0))
            return motion("velocity", origin=start, velocity=self.velocity,
                          rotation_rate=self.rotation_rate, dtype=dtype)
        if self.kind == "circle":
            return motion("circle", origin=self.center, radius=self.radius, period=self.period,
                          dtype=dtype)
        return motion("waypoints", points=self.points, speed=self.speed, dtype=dtype)


class Communication(_Strict):
    """``[communication]``: each robot hears the others only through messages
    (:mod:`phalanx.model.communication`).

    range_m [m]: a robot hears only robots within this distance (default: everyone).
    delay_s [s]: a message arrives this long after it was sent (a whole number of
    ``simulation.dt``). dropout: the probability that a message is lost, in [0, 1).
    model: ``bernoulli`` (each message lost independently) or ``gilbert_elliott`` (losses
    in bursts: a two-state channel per link, lossless when good and losing everything when
    bad, with mean loss ``dropout`` and bursts of ``burst_length`` messages on average).
    rate_hz [Hz]: how often each robot broadcasts (default: every step; 1 / rate_hz must
    be a whole number of steps).
    """

    range_m: PositiveFloat | None = None
    delay_s: Annotated[float, Field(allow_inf_nan=False, strict=True)] = 0.0
    dropout: Annotated[float, Field(allow_inf_nan=False, strict=True)] = 0.0
    model: Literal["bernoulli", "gilbert_elliott"] = "bernoulli"
    burst_length: Annotated[float, Field(ge=1, allow_inf_nan=False, strict=True)] = 4.0
    rate_hz: PositiveFloat | None = None

    @model_validator(mode="after")
    def _ranges(self):
        if self.delay_s < 0:
            raise ValueError(
                f"communication.delay_s = {self.delay_s:g}: a delay cannot be negative; use "
                "0 (messages arrive at once) or more"
            )
        if not 0 <= self.dropout < 1:
            raise ValueError(
                f"communication.dropout = {self.dropout:g}: a probability of loss is in "
                "[0, 1); use e.g. 0.1"
            )
        if self.model == "gilbert_elliott" and self.dropout > 0:
            p = self.dropout / (1.0 - self.dropout) / self.burst_length
            if p > 1:
                raise ValueError(
                    f"communication.burst_length = {self.burst_length:g} is too short for "
                    f"dropout = {self.dropout:g} (the channel would have to turn bad more "
                    f"than once per message): use burst_length >= "
                    f"{self.dropout / (1 - self.dropout):.3g}"
                )
        return self

    def steps(self, dt: float) -> tuple[int, int]:
        """(delay in steps, broadcast period in steps) for the step dt [s]; ValueError
        naming the key when either is not a whole number of steps."""
        def whole(value: float, key: str, what: str) -> int:
            k = round(value / dt)
            if abs(k * dt - value) > 1e-9 * max(1.0, value):
                raise ValueError(
                    f"communication.{key}: {what} {value:g} s is not a whole number of steps "
                    f"of simulation.dt = {dt:g} s: use a multiple of dt, e.g. {max(k, 1) * dt:g}"
                )
            return k

        delay = whole(self.delay_s, "delay_s", "the delay")
        if self.rate_hz is None:
            return delay, 1
        if self.rate_hz * dt > 1 + 1e-9:
            raise ValueError(
                f"communication.rate_hz = {self.rate_hz:g}: robots broadcast at most once per "
                f"step (1 / simulation.dt = {1 / dt:g} Hz): lower rate_hz"
            )
        return delay, whole(1.0 / self.rate_hz, "rate_hz", "the broadcast period 1 / rate_hz =")
