"""Scenario tables for safety: ``[safety]`` (the filter after the controller), ``[[obstacles]]``
and ``[arena]``, and the checks of a scene before a run.

Lengths in metres, gains in 1/s. The filter's mathematics is in :mod:`phalanx.model.safety`,
the scene's geometry in :mod:`phalanx.model.scene`.
"""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from phalanx.model.scene import Scene, counter_clockwise, polygon_distance, polygon_is_convex

PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False, strict=True)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False, strict=True)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True)


class Safety(_Strict):
    """The safety filter after the controller.

    kind: ``none`` (default) or ``cbf`` (control barrier functions: every pair of robots
    within ``range_m``, every obstacle and the arena walls). form: ``dynamic`` (a
    second-order (exponential) CBF on the look-ahead point's acceleration, any controller),
    ``sampled`` (a discrete-time CBF on the look-ahead velocity at the end of each control
    period, with the wheels' speed limits and motor envelopes, any controller; the
    ``sampled`` loop, every robot on speed-limited wheels), ``kinematic`` (the
    single-integrator CBF on the look-ahead velocity command, as the Robotarium's barrier
    certificates; the ``kinematic`` controller only) or ``auto`` (the default: ``sampled``
    where it applies, else ``dynamic``). gamma [1/s]: class-K gain (the dynamic form puts
    both roots of its characteristic polynomial at -gamma). margin [m]: extra clearance
    kept. range_m [m]: pairs farther apart are not constrained. max_neighbors: the nearest
    robots constrained per robot (a static size for the compiled loop). swerve: the deadlock
    gain (0, the default: off; about 1: a robot blocked by a neighbour sidesteps to its right
    as fast as it was blocked; :mod:`phalanx.model.safety`).
    """

    kind: Literal["none", "cbf"] = "none"
    form: Literal["auto", "dynamic", "sampled", "kinematic"] = "auto"
    gamma: PositiveFloat = 3.0
    margin: NonNegFloat = 0.02
    range_m: PositiveFloat = 1.5
    max_neighbors: Annotated[int, Field(ge=1, le=64, strict=True)] = 6
    swerve: Annotated[float, Field(ge=0, le=10, allow_inf_nan=False, strict=True)] = 0.0


class Obstacle(_Strict):
    """An obstacle: ``kind = "circle"`` (``center`` [m], ``radius`` [m]) or ``"polygon"``
    (convex, ``vertices`` [[x, y], ...] [m]). weight: strength of its repulsive potential term
    added to the formation's (0: none; the term is ``weight * max(0, influence_m - c)^2`` of each
    look-ahead point's clearance c, [m^4 / m^2] like the formation potential); influence_m [m]:
    the clearance where the repulsion starts."""

    kind: Literal["circle", "polygon"]
    center: tuple[FiniteFloat, FiniteFloat] | None = None
    radius: PositiveFloat | None = None
    vertices: list[tuple[FiniteFloat, FiniteFloat]] | None = None
    weight: NonNegFloat = 0.0
    influence_m: PositiveFloat = 0.5

    @model_validator(mode="after")
    def _shape(self):
        if self.kind == "circle":
            if self.center is None or self.radius is None:
                raise ValueError("a circle obstacle needs center = [x, y] and radius > 0 [m]")
            if self.vertices is not None:
                raise ValueError("a circle obstacle takes center and radius, not vertices")
        else:
            if self.vertices is None or len(self.vertices) < 3:
                raise ValueError(
                    "a polygon obstacle needs vertices = [[x, y], ...] with at least 3 points"
                )
            if self.center is not None or self.radius is not None:
                raise ValueError("a polygon obstacle takes vertices, not center or radius")
            if not polygon_is_convex(np.asarray(self.vertices, float)):
                raise ValueError(
                    "the polygon's vertices do not make a convex polygon: list the corners of "
                    "a convex shape in order (split a non-convex obstacle into convex ones)"
                )
        return self


class Arena(_Strict):
    """The box every body stays in: x = [xmin, xmax], y = [ymin, ymax] [m]."""

    x: tuple[FiniteFloat, FiniteFloat]
    y: tuple[FiniteFloat, FiniteFloat]

    @model_validator(mode="after")
    def _ordered(self):
        for name in ("x", "y"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"arena.{name} = [{lo}, {hi}]: the lower bound must be below the "
                                 "upper")
        return self


def build_scene(radius: np.ndarray, obstacles: list[Obstacle], arena: Arena | None) -> Scene:
    """The :class:`~phalanx.model.scene.Scene` of radii (N,) [m], obstacles and an arena."""
    circles = np.array([[*o.center, o.radius] for o in obstacles if o.kind == "circle"],
                       float).reshape(-1, 3)
    polygons = tuple(counter_clockwise(np.asarray(o.vertices, float))
                     for o in obstacles if o.kind == "polygon")
    box = None if arena is None else np.array([*arena.x, *arena.y], float)
    return Scene(np.asarray(radius, float), circles, polygons, box)


def _index_of(obstacles: list[Obstacle], kind: str, k: int) -> int:
    return [i for i, o in enumerate(obstacles) if o.kind == kind][k]


def check_scene(scene: Scene, obstacles: list[Obstacle], starts: np.ndarray,
                targets: np.ndarray | None) -> None:
    """Refuse a scene a run cannot start in: ValueError, one line naming the item and the fix.

    starts: (N, 2) start positions of the robots' centres [m]; targets: (N, 2) the formation's
    target points as written (its own frame) or None.
    """
    from phalanx.model.scene import obstacle_clearances, overlapping_pairs, wall_clearances

    rho = scene.radius
    hit = overlapping_pairs(starts, rho)
    if len(hit):
        i, j = (int(k) for k in hit[np.lexsort((hit[:, 1], hit[:, 0]))][0])
        raise ValueError(
            f"robots {i + 1} and {j + 1} overlap at the start (centres "
            f"{np.linalg.norm(starts[i] - starts[j]):.3g} m apart, radii {rho[i]:g} + "
            f"{rho[j]:g} m): move them apart or lower robots.radius"
        )
    oc = obstacle_clearances(starts, scene)
    nc = len(scene.circles)
    if oc.size and np.any(oc < 0):
        r, k = np.unravel_index(int(np.argmin(oc)), oc.shape)
        kind, kk = ("circle", k) if k < nc else ("polygon", k - nc)
        raise ValueError(
            f"obstacles[{_index_of(obstacles, kind, kk)}] covers robot {r + 1}'s start: move "
            "the obstacle or the robot's start"
        )
    if targets is not None:
        pts = np.asarray(targets, float)
        for k, (cx, cy, rad) in enumerate(scene.circles):
            inside = np.linalg.norm(pts - np.array([cx, cy]), axis=1) < rad
            if np.any(inside):
                raise ValueError(
                    f"obstacles[{_index_of(obstacles, 'circle', k)}] covers the formation's "
                    f"target point {int(np.argmax(inside)) + 1}: move the obstacle or the shape"
                )
        for k, poly in enumerate(scene.polygons):
            inside = polygon_distance(pts, poly) < 0
            if np.any(inside):
                raise ValueError(
                    f"obstacles[{_index_of(obstacles, 'polygon', k)}] covers the formation's "
                    f"target point {int(np.argmax(inside)) + 1}: move the obstacle or the shape"
                )
    wc = wall_clearances(starts, scene)
    if wc.size and np.any(wc < 0):
        r = int(np.argmin(wc.min(axis=1)))
        raise ValueError(
            f"robot {r + 1}'s body at ({starts[r, 0]:g}, {starts[r, 1]:g}) is not inside the "
            "arena: move the start or widen arena.x / arena.y"
        )
