"""Scenario files: a pydantic schema for TOML files, and the builder that turns one into a run.

A scenario says everything about one run: the robots (count, m, J, L, initial poses
or a seeded random draw), the formation, the controller and its gains, sensing,
disturbances, failures, actuators, and the simulation settings. Unknown keys and
out-of-range values are rejected before anything runs, with one line naming the
key, the value and what is allowed (see :class:`phalanx.errors.ScenarioError`).

Robots are numbered from 1 in files and messages, as in the paper.
"""

from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    model_validator,
)

from phalanx.config._common import Flag
from phalanx.config.safety import Arena, Obstacle, Safety, build_scene, check_scene
from phalanx.config.tasks import Communication, FormationMotion
from phalanx.errors import ScenarioError, pydantic_one_line

# Numbers are strict: "0.01" (a string) or true (a boolean) where a number is expected is
# refused, not converted; an integer is a valid float.
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False, strict=True)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False, strict=True)]
Count = Annotated[int, Field(ge=1, strict=True)]

SEED_LIMIT = 2**64
"""Seeds are whole numbers 0 <= seed < 2**64; the run's PRNG key is the seed's two 32-bit
halves (:func:`phalanx.arrays.prng_key`)."""


def _seed(v: int) -> int:
    if not 0 <= v < SEED_LIMIT:
        raise ValueError(
            "a seed is a whole number from 0 to 2**64 - 1 = 18446744073709551615 (64 bits): "
            "use a smaller seed"
        )
    return v


Seed = Annotated[int, Field(strict=True), AfterValidator(_seed)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True)


def _per_robot(value, n: int, name: str) -> np.ndarray:  # checked by validation
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        return np.full(n, float(a))
    if a.shape != (n,):
        raise ScenarioError(f"{name} has {a.size} entries for {n} robots: give one value or {n}")
    return a


def _shown(v) -> str:
    """A setting as a scenario file writes it: 'text', [1, 2], 0.5."""
    if isinstance(v, str):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_shown(x) for x in v) + "]"
    return "none" if v is None else f"{v:g}" if isinstance(v, float) else str(v)


class RandomStart(_Strict):
    """Seeded uniform draw of initial positions (robot centres) and headings."""

    x: tuple[FiniteFloat, FiniteFloat] = (-1.0, 1.0)
    y: tuple[FiniteFloat, FiniteFloat] = (-1.0, 1.0)
    heading: tuple[FiniteFloat, FiniteFloat] = (-math.pi, math.pi)
    seed: Seed = 0
    #: least gap [m] between two bodies, and between a body and an obstacle or wall, in the
    #: draw (0: bodies may touch). Under a CBF filter, 2 (L_i + L_j) + margin between bodies
    #: starts every pair inside the filter's safe set (its discs of radius rho + L about the
    #: look-ahead points apart), whatever the headings.
    clearance: NonNegFloat = 0.0

    @model_validator(mode="after")
    def _ordered(self):
        for name in ("x", "y", "heading"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(
                    f"robots.random.{name} = [{lo}, {hi}]: the lower bound must be below the "
                    "upper"
                )
        return self


def _preset_name(v: str) -> str:
    from phalanx.model.robots import PRESETS

    if v not in PRESETS:
        raise ValueError(f"unknown robot preset: use one of {', '.join(PRESETS)}")
    return v


PresetName = Annotated[str, Field(strict=True), AfterValidator(_preset_name)]
"""A robot preset's name (:data:`phalanx.model.robots.PRESETS`)."""


class Robots(_Strict):
    """The swarm. preset: one robot preset for all or one per robot (a heterogeneous
    team, e.g. three ``turtlebot3_burger`` and three ``epuck``); m [kg], J [kg m^2], L [m],
    radius [m] (the body, a disc about the wheel-axle centre): one value for all or one per
    robot, by default each robot's preset's."""

    count: Annotated[int, Field(ge=1, le=1_000_000, strict=True)]
    preset: PresetName | list[PresetName] | None = None
    m: PositiveFloat | list[PositiveFloat] | None = None
    J: PositiveFloat | list[PositiveFloat] | None = None
    L: PositiveFloat | list[PositiveFloat] | None = None
    radius: PositiveFloat | list[PositiveFloat] | None = None
    poses: list[tuple[FiniteFloat, FiniteFloat, FiniteFloat]] | None = None
    random: RandomStart | None = None

    @model_validator(mode="after")
    def _start(self):
        if self.poses is None and self.random is None:
            raise ValueError(
                "robots: give robots.poses = [[x, y, theta], ...] or a [robots.random] table"
            )
        if self.poses is not None and self.random is not None:
            raise ValueError("robots: give robots.poses or [robots.random], not both")
        if self.poses is not None and len(self.poses) != self.count:
            raise ValueError(
                f"robots.poses has {len(self.poses)} poses for robots.count = {self.count}: "
                "give one pose per robot"
            )
        if isinstance(self.preset, list) and len(self.preset) != self.count:
            raise ValueError(
                f"robots.preset has {len(self.preset)} names for robots.count = {self.count}: "
                f"give one preset for all or {self.count}, one per robot"
            )
        for name in ("m", "J", "L", "radius"):
            v = getattr(self, name)
            if isinstance(v, list) and len(v) != self.count:
                raise ValueError(
                    f"robots.{name} has {len(v)} entries for robots.count = {self.count}: "
                    f"give one value or {self.count}"
                )
        return self

    def preset_names(self) -> list[str]:
        """(N,) each robot's preset name (``paper`` where none is given)."""
        if isinstance(self.preset, list):
            return list(self.preset)
        return [self.preset or "paper"] * self.count

    def presets(self) -> list:
        """(N,) each robot's :class:`~phalanx.model.robots.RobotPreset`."""
        from phalanx.model.robots import PRESETS

        if not isinstance(self.preset, list):  # one preset: one lookup
            return [PRESETS[self.preset or "paper"]] * self.count
        return [PRESETS[name] for name in self.preset]

    def _from_presets(self, name: str) -> np.ndarray:
        """(N,) robots.<name> as given, else each robot's preset's value."""
        given = getattr(self, name)
        if given is not None:
            return _per_robot(given, self.count, f"robots.{name}")
        if not isinstance(self.preset, list):
            return _per_robot(getattr(self.presets()[0], name), self.count, f"robots.{name}")
        return np.asarray([getattr(p, name) for p in self.presets()], dtype=float)

    def parameters(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(m, J, L), each (N,): mass [kg], inertia [kg m^2], look-ahead distance [m]."""
        return self._from_presets("m"), self._from_presets("J"), self._from_presets("L")

    def radii(self) -> np.ndarray:
        """(N,) body radii [m]."""
        return self._from_presets("radius")

    def initial_poses(self, scene=None) -> np.ndarray:
        """(N, 3) start poses (x, y, theta) [m, m, rad]. A random draw is redrawn where bodies
        overlap, or (with ``scene``, a :class:`~phalanx.model.scene.Scene`) where a body
        overlaps an obstacle or leaves the arena; with ``random.clearance`` > 0, where those
        gaps are below it (ValueError when 100 redraws do not find such a draw)."""
        if self.poses is not None:
            return np.asarray(self.poses, dtype=float)
        r = self.random
        rng = np.random.default_rng(r.seed)
        n = self.count
        poses = np.stack(
            [rng.uniform(*r.x, n), rng.uniform(*r.y, n), rng.uniform(*r.heading, n)], axis=1
        )
        # bodies may not overlap: a robot that overlaps an earlier one (or an obstacle, or
        # leaves the arena) is drawn again from the same stream, so a draw without overlaps is
        # what it always was
        from phalanx.model.scene import obstacle_clearances, overlapping_pairs, wall_clearances

        rho = self.radii()
        gap = float(r.clearance)
        if n > 1 or scene is not None:
            for _ in range(100):
                pairs = overlapping_pairs(poses[:, :2], rho + 0.5 * gap)
                bad = np.zeros(n, bool)
                bad[pairs[:, 1]] = True
                if scene is not None:
                    for c in (obstacle_clearances(poses[:, :2], scene),
                              wall_clearances(poses[:, :2], scene)):
                        if c.size:
                            bad |= np.any(c < gap, axis=1)
                if not bad.any():
                    break
                k = int(bad.sum())
                poses[bad] = np.stack(
                    [rng.uniform(*r.x, k), rng.uniform(*r.y, k), rng.uniform(*r.heading, k)], 1
                )
            else:
                if gap > 0:  # (without a clearance the scene check names the overlap)
                    raise ValueError(
                        f"robots.random.clearance = {gap:g}: {n} bodies could not be drawn "
                        f"{gap:g} m apart (and from the obstacles and walls) in x = "
                        f"[{r.x[0]:g}, {r.x[1]:g}], y = [{r.y[0]:g}, {r.y[1]:g}]: widen "
                        "robots.random.x and .y or lower the clearance")
        return poses


SHAPES = ("hexagon", "polygon", "line", "points", "distances")
ShapeName = Literal["hexagon", "polygon", "line", "points", "distances"]
FamilyName = Literal["distance", "displacement", "bearing"]
GraphName = Literal["complete", "knn", "edges"]
EdgeList = list[list[Annotated[int, Field(strict=True)]]]

#: keys of a schedule entry that must be the base formation's (one structure for all)
_STRUCTURE_KEYS = ("kind", "graph", "edges", "scale_edge")


def _segment_time(v: float) -> float:
    if not v > 0:
        raise ValueError(
            "a schedule entry starts after t = 0 (the base [formation] is the target from "
            "t = 0): give a time > 0"
        )
    return v


class FormationSegment(_Strict):
    """One entry of ``[[formation.schedule]]``: from ``time`` [s] on (0 < time < the
    run's duration, after the entry before), the target is the base ``[formation]`` with
    this entry's keys in place of its own (any key of ``[formation]``; ``kind``, ``graph``,
    ``edges`` and ``scale_edge`` as the base's: every segment has one structure)."""

    time: Annotated[float, Field(allow_inf_nan=False, strict=True), AfterValidator(_segment_time)]
    shape: ShapeName | None = None
    radius: PositiveFloat | None = None
    spacing: PositiveFloat | None = None
    points: list[tuple[FiniteFloat, FiniteFloat]] | None = None
    distances: list[list[NonNegFloat]] | None = None
    distance_mode: Literal["squared", "literal"] | None = None
    graph: GraphName | None = None
    neighbors: Count | None = None
    edges: EdgeList | None = None
    global_weight: NonNegFloat | None = None
    global_targets: NonNegFloat | list[NonNegFloat] | None = None
    kind: FamilyName | None = None
    scale_edge: list[Annotated[int, Field(strict=True)]] | None = None


class Formation(_Strict):
    """Target shape and potential (3)/(4)/(51).

    shape: ``hexagon`` (the paper's, 6 robots), ``polygon`` (regular, any count), ``line``,
    ``points`` (give ``points``), ``distances`` (give a symmetric ``distances`` table).
    distance_mode: ``squared`` (default: squared targets, exact shape) or ``literal``
    ((51) as printed, hexagon only: Table 1's distances compared with squared distances).
    graph: ``complete`` (all pairs, the paper's), ``knn`` (each robot tied to its
    ``neighbors`` nearest targets) or ``edges`` (the pairs listed in ``edges``, robot
    numbers from 1).
    global_weight, global_targets: the optional global term Q_i = kappa (|z_i|^2 - c_i)^2.
    kind: the formation family (:mod:`phalanx.model.formations`): ``distance`` (edge
    lengths, the potential above), ``displacement`` (relative positions p_j - p_i in a
    common frame) or ``bearing`` (unit bearings, the scale held by the target distance of
    ``scale_edge``, default [1, 2], which must be an edge of the graph).

    Before a run the graph is checked to hold the shape at the target points
    (:mod:`phalanx.model.rigidity`): distance rigidity (rank 2N - 3) for ``knn`` and
    ``edges`` graphs of distance targets (the complete graph is accepted as it is: all
    pairwise distances fix any point set, a line included; sparse graphs on collinear
    targets are refused, as none is infinitesimally rigid), bearing rigidity (rank 2N - 3,
    every graph; collinear targets are refused) and connectivity for displacement targets.
    Swarms of more than :data:`phalanx.model.rigidity.MAX_CHECKED_ROBOTS` are not checked.

    schedule: shape switching (:class:`FormationSegment`, ``[[formation.schedule]]``): the
    base formation is the target from t = 0, each entry from its ``time`` on; every segment
    is checked as a formation of its own and built with the base's structure
    (:class:`phalanx.model.schedule.ScheduledFormation`).

    motion: a moving formation (:class:`~phalanx.config.tasks.FormationMotion`,
    ``[formation.motion]``, :mod:`phalanx.model.motion`). leaders: robot numbers (from 1) of
    the robots that know the reference motion; the others follow their graph neighbours.
    Leaders without a motion hold the target points where they are written.

    assign: ``none`` (robot i takes the i-th target point, as written) or ``start`` (the
    robots are taken as interchangeable and each gets the target point that makes the sum
    of squared distances from the look-ahead points at the start to the targets least, over
    the motions the formation is free to make; :mod:`phalanx.model.assignment`). Under a
    safety filter ``start`` keeps robots from having to pass through one another to reach
    their targets. It needs target points and a formation that stands on its own (no
    schedule, motion or leaders).
    """

    shape: ShapeName = "hexagon"
    radius: PositiveFloat = 1.0
    spacing: PositiveFloat = 1.0
    points: list[tuple[FiniteFloat, FiniteFloat]] | None = None
    distances: list[list[NonNegFloat]] | None = None
    distance_mode: Literal["squared", "literal"] = "squared"
    graph: Literal["complete", "knn", "edges"] = "complete"
    neighbors: Count = 4
    edges: list[list[Annotated[int, Field(strict=True)]]] | None = None
    global_weight: NonNegFloat = 0.0
    global_targets: NonNegFloat | list[NonNegFloat] = 0.0
    kind: FamilyName = "distance"
    scale_edge: list[Annotated[int, Field(strict=True)]] | None = None
    schedule: list[FormationSegment] | None = None
    motion: FormationMotion | None = None
    leaders: list[Annotated[int, Field(strict=True)]] | None = None
    sparse: Flag = False
    assign: Literal["none", "start"] = "none"

    @model_validator(mode="after")
    def _consistent(self):
        if self.assign == "start":
            why = None
            if self.shape == "distances":
                why = "a distances table has no target points: give formation.points"
            elif self.distance_mode != "squared":
                why = "distance_mode = 'literal' is Table 1 by robot number: use 'squared'"
            elif self.schedule or self.motion or self.leaders:
                why = ("shape switching, motion and leaders tie targets to times, paths or "
                       "robots: drop them")
            if why is not None:
                raise ValueError(f"formation.assign = 'start': {why}, or set assign = 'none'")
        if self.shape == "points" and self.points is None:
            raise ValueError("formation.shape = 'points' needs formation.points = [[x, y], ...]")
        if self.shape == "points":
            p = np.asarray(self.points, dtype=float).reshape(-1, 2)
            _, first, inverse = np.unique(p, axis=0, return_index=True, return_inverse=True)
            dup = np.nonzero(first[inverse.ravel()] != np.arange(len(p)))[0]
            if dup.size:
                j = int(dup[0])
                i = int(first[inverse.ravel()[j]])
                raise ValueError(
                    f"formation.points[{i}] and formation.points[{j}] are the same point "
                    f"({p[j, 0]:g}, {p[j, 1]:g}): two robots cannot share a target; give "
                    "distinct points"
                )
        if self.shape == "distances":
            if self.distances is None:
                raise ValueError("formation.shape = 'distances' needs a formation.distances table")
            rows = len(self.distances)
            for i, row in enumerate(self.distances):
                if len(row) != rows:
                    raise ValueError(
                        f"formation.distances[{i}] has {len(row)} entries in a table of {rows} "
                        f"rows: give a square N x N table"
                    )
            d = np.asarray(self.distances, dtype=float).reshape(rows, rows)
            if not np.allclose(d, d.T):
                i, j = np.argwhere(~np.isclose(d, d.T))[0]
                raise ValueError(
                    f"formation.distances is not symmetric: formation.distances[{i}][{j}] = "
                    f"{d[i, j]:g} but formation.distances[{j}][{i}] = {d[j, i]:g}; make the "
                    "table symmetric"
                )
            if np.any(np.diag(d) != 0):
                i = int(np.nonzero(np.diag(d))[0][0])
                raise ValueError(
                    f"formation.distances[{i}][{i}] = {d[i, i]:g}: the diagonal must be 0"
                )
            off = d + np.eye(rows)
            if np.any(off == 0):
                i, j = np.argwhere(off == 0)[0]
                raise ValueError(
                    f"formation.distances[{i}][{j}] = 0: two robots cannot share a target; "
                    "give distances > 0 off the diagonal"
                )
        if self.distance_mode == "literal" and self.shape != "hexagon":
            raise ValueError(
                "formation.distance_mode = 'literal' reproduces Table 1 and needs "
                "formation.shape = 'hexagon'"
            )
        if self.graph == "knn" and self.shape == "distances":
            raise ValueError(
                "formation.graph = 'knn' needs target points, not a distances table: use "
                "graph = 'complete' or give formation.points"
            )
        if self.sparse:
            why = None
            if self.graph == "complete":
                why = "graph = 'complete' has every pair: use graph = 'knn' or 'edges'"
            elif self.kind != "distance":
                why = f"kind = '{self.kind}' has no sparse form: use kind = 'distance'"
            elif self.shape == "distances":
                why = "a distances table has no target points: give formation.points"
            elif self.distance_mode != "squared":
                why = "distance_mode = 'literal' is the hexagon's table: use 'squared'"
            elif self.schedule or self.motion or self.leaders:
                why = "shape switching, motion and leaders need the dense form: drop them"
            if why is not None:
                raise ValueError(f"formation.sparse = true: {why}, or set sparse = false")
        self._family_keys()
        self.segments()  # every schedule entry is a formation of its own
        return self

    def segments(self) -> list[tuple[float, Formation]]:
        """(start time [s], formation) of every segment in time order: (0, this formation
        without its schedule), then each schedule entry's, the base's keys with the entry's
        in their place. ValueError (one line naming the entry) where an entry is out of
        order, changes the structure or is no valid formation."""
        base = {k: getattr(self, k) for k in self.model_fields_set
                if k not in ("schedule", "motion", "leaders")}
        out = [(0.0, self if not self.schedule else Formation.model_validate(base))]
        for k, seg in enumerate(self.schedule or []):
            where = f"formation.schedule[{k}]"
            if k and seg.time <= self.schedule[k - 1].time:
                raise ValueError(
                    f"{where}.time = {seg.time:g} is not after formation.schedule[{k - 1}].time "
                    f"= {self.schedule[k - 1].time:g}: list the entries in time order, each "
                    "after the one before"
                )
            keys = {f: getattr(seg, f) for f in seg.model_fields_set if f != "time"}
            for f in _STRUCTURE_KEYS:
                if f in keys and keys[f] != getattr(self, f):
                    raise ValueError(
                        f"{where}.{f} = {_shown(keys[f])} but formation.{f} = "
                        f"{_shown(getattr(self, f))}: every segment has the base formation's "
                        f"kind, graph, edges and scale_edge (one structure): remove {where}.{f}"
                    )
            try:
                merged = Formation.model_validate({**base, **keys})
            except ValidationError as e:
                raise ValueError(
                    f"{where} (from t = {seg.time:g} s, the base [formation] with its keys): "
                    f"{pydantic_one_line(e)}"
                ) from None
            out.append((float(seg.time), merged))
        return out

    def _family_keys(self) -> None:
        """The checks of ``kind``, ``graph``, ``edges`` and ``scale_edge`` that need no robot
        count (ValueError, one line)."""
        kind = self.kind
        if kind != "distance":
            if self.shape == "distances":
                raise ValueError(
                    f"formation.kind = '{kind}' needs target points (a distances table fixes "
                    f"no {kind}s): give formation.shape = 'points' with formation.points, or "
                    "use kind = 'distance'"
                )
            if self.distance_mode == "literal":
                raise ValueError(
                    f"formation.distance_mode = 'literal' is for kind = 'distance', not "
                    f"'{kind}': remove it"
                )
            if self.global_weight > 0:
                raise ValueError(
                    f"formation.global_weight (the global term Q_i) is for kind = 'distance', "
                    f"not '{kind}': remove it or use kind = 'distance'"
                )
        if self.edges is not None and self.graph != "edges":
            raise ValueError(
                f"formation.edges is given but formation.graph = '{self.graph}': set "
                "graph = \"edges\" to use them, or remove formation.edges"
            )
        if self.graph == "edges":
            if self.edges is None:
                raise ValueError(
                    "formation.graph = 'edges' needs formation.edges = [[i, j], ...] (robot "
                    "numbers from 1): give the edges, or use graph = 'complete'"
                )
            if not self.edges:
                raise ValueError(
                    "formation.edges = []: give at least one edge [i, j] (robot numbers from 1)"
                )
            seen = {}
            for k, e in enumerate(self.edges):
                if len(e) != 2:
                    raise ValueError(
                        f"formation.edges[{k}] = {list(e)}: an edge is two robot numbers "
                        "[i, j]: give two"
                    )
                if min(e) < 1:
                    raise ValueError(
                        f"formation.edges[{k}] = {list(e)}: robots are numbered from 1: use "
                        "numbers 1 ... robots.count"
                    )
                if e[0] == e[1]:
                    raise ValueError(
                        f"formation.edges[{k}] = {list(e)} joins robot {e[0]} to itself: "
                        "remove it (an edge joins two robots)"
                    )
                key = (min(e), max(e))
                if key in seen:
                    j = seen[key]
                    raise ValueError(
                        f"formation.edges[{k}] = {list(e)} repeats formation.edges[{j}] = "
                        f"{list(self.edges[j])}: give each edge once (edges have no direction)"
                    )
                seen[key] = k
        if self.scale_edge is not None:
            e = self.scale_edge
            if kind != "bearing":
                raise ValueError(
                    f"formation.scale_edge sets the scale of a bearing formation, not of "
                    f"kind = '{kind}': remove it or use kind = 'bearing'"
                )
            if len(e) == 0:
                raise ValueError(
                    "formation.scale_edge = []: a bearing formation needs a scale reference "
                    "(bearings fix no size): give an edge, e.g. scale_edge = [1, 2]"
                )
            if len(e) != 2:
                raise ValueError(
                    f"formation.scale_edge = {list(e)}: give two robot numbers [i, j], e.g. "
                    "[1, 2]"
                )
            if min(e) < 1 or e[0] == e[1]:
                raise ValueError(
                    f"formation.scale_edge = {list(e)}: give two different robots, numbered "
                    "from 1, e.g. [1, 2]"
                )

    def _edge_list(self, n: int, pts) -> np.ndarray:
        """The graph's edges (E, 2), 0-based, i < j."""
        from phalanx.model.formations import knn_graph, weight_edges

        if self.graph == "edges":
            return np.sort(np.asarray(self.edges, dtype=np.int64) - 1, axis=1)
        if self.graph == "knn":
            return weight_edges(knn_graph(pts, self.neighbors))
        i, j = np.triu_indices(n, k=1)
        return np.stack([i, j], axis=1)

    def _graph_points(self, n: int):
        """Target points for the graph checks (a planar fit of a distances table)."""
        pts = self.target_points(n)
        if pts is None:
            from phalanx.model.geometry import points_from_distances

            pts = points_from_distances(np.asarray(self.distances, dtype=float))
        return pts

    def _check_graph(self, n: int) -> None:
        """Edges and scale edge within 1 ... n, and a graph that holds the shape
        (:mod:`phalanx.model.rigidity`); ValueError (one line) otherwise."""
        from phalanx.model import rigidity

        if self.graph == "edges":
            for k, e in enumerate(self.edges):
                if max(e) > n:
                    raise ValueError(
                        f"formation.edges[{k}] = {list(e)}: there are {n} robots "
                        f"(robots.count = {n}): use robot numbers 1 ... {n}"
                    )
        kind = self.kind
        if kind == "bearing":
            if n < 2:
                raise ValueError(
                    "formation.kind = 'bearing' needs at least 2 robots (its scale is an "
                    f"edge's length), got robots.count = {n}: add robots or use kind = "
                    "'distance'"
                )
            given = self.scale_edge is not None
            a, b = self.scale_edge if given else (1, 2)
            if max(a, b) > n:
                raise ValueError(
                    f"formation.scale_edge = [{a}, {b}]: there are {n} robots: use robot "
                    f"numbers 1 ... {n}"
                )
        if n > rigidity.MAX_CHECKED_ROBOTS and kind != "bearing":
            return  # large swarms are not checked (and their N x N graph is not made)
        pts = self._graph_points(n)
        edges = self._edge_list(n, pts)
        if kind == "bearing":
            have = {(int(i), int(j)) for i, j in edges}
            if (min(a, b) - 1, max(a, b) - 1) not in have:
                some = ", ".join(f"[{i + 1}, {j + 1}]" for i, j in edges[:3])
                where = ("formation.edges" if self.graph == "edges"
                         else f"the {self.graph} graph (neighbors = {self.neighbors})")
                if given:
                    raise ValueError(
                        f"formation.scale_edge = [{a}, {b}] is not an edge of {where}: use "
                        f"one of its edges, e.g. {some}"
                    )
                raise ValueError(
                    f"formation.kind = 'bearing' has no scale reference: the default "
                    f"formation.scale_edge = [1, 2] is not an edge of {where}: set "
                    f"formation.scale_edge to one of its edges, e.g. {some}"
                )
        if n > rigidity.MAX_CHECKED_ROBOTS or n < 2:
            return
        if kind == "bearing" and rigidity.collinear(pts) and n > 2:
            raise ValueError(
                "formation.kind = 'bearing': the target points are collinear, so bearings fix "
                "only the line's direction, not where on it the robots sit (no graph is "
                "bearing rigid): use kind = 'displacement' or 'distance'"
            )
        if self.graph == "complete":
            return  # rigid: the complete graph (distance: all distances fix any points)
        if kind == "distance" and rigidity.collinear(pts) and n > 2:
            raise ValueError(
                f"formation.graph = '{self.graph}': the target points are collinear, and no "
                "sparse graph is infinitesimally rigid on a line (bending it changes no edge "
                "length to first order); all pairwise distances hold it: use graph = "
                "'complete', or kind = 'displacement'"
            )
        r = rigidity.rigidity(kind, pts, edges, limit=6 if self.graph == "edges" else 0)
        if r.rigid:
            return
        what = {
            "distance": f"the rigidity matrix has rank {r.rank}, 2N - 3 = {r.needed} needed",
            "bearing": f"the bearing rigidity matrix has rank {r.rank}, 2N - 3 = {r.needed} "
                       "needed",
            "displacement": f"the graph falls apart into {r.missing + 1} pieces that can move "
                            "apart",
        }[kind]
        more = f"{r.missing} more edge{'s' if r.missing > 1 else ''}"
        if self.graph == "knn":
            from phalanx.model.formations import knn_graph, weight_edges

            k = rigidity.smallest_rigid_knn(
                kind, pts, lambda p, k: weight_edges(knn_graph(p, k)), start=self.neighbors + 1)
            fix = f"use neighbors = {k} (or more)" if k is not None else "use more neighbors"
            raise ValueError(
                f"formation.graph = 'knn' with neighbors = {self.neighbors} does not hold the "
                f"shape as {kind} targets ({what}, at the target points; it lacks {more}): "
                f"{fix}, or graph = 'complete'"
            )
        sug = ", ".join(f"[{i + 1}, {j + 1}]" for i, j in r.suggested)
        tail = " ..." if r.missing > len(r.suggested) else ""
        raise ValueError(
            f"formation.edges: these {len(edges)} edges do not hold the shape as {kind} "
            f"targets ({what}, at the target points): add {more} to formation.edges, e.g. "
            f"{sug}{tail}"
        )

    def check(self, n: int, *, graph: bool = True) -> None:
        """The checks against the number of robots ``n`` (what :meth:`build` needs): raises
        ValueError (one line naming the keys and the fix). ``graph``: also check the
        interaction graph (edges within 1 ... n, the scale edge, rigidity)."""
        if self.shape == "hexagon" and n != 6:
            raise ValueError(
                f"formation.shape = 'hexagon' needs robots.count = 6, got {n}: "
                f"use shape = 'polygon' for {n} robots"
            )
        if self.shape == "polygon" and n < 3:
            raise ValueError(
                f"formation.shape = 'polygon' needs at least 3 robots, got robots.count = {n}: "
                "use shape = 'line' or more robots"
            )
        if self.shape == "points" and len(self.points) != n:
            raise ValueError(
                f"formation.points has {len(self.points)} points for robots.count = {n}: "
                "give one per robot"
            )
        if self.shape == "distances" and len(self.distances) != n:
            k = len(self.distances)
            raise ValueError(
                f"formation.distances is {k} x {k} for robots.count = {n}: give a {n} x {n} "
                "table"
            )
        if self.graph == "knn" and "neighbors" in self.model_fields_set and self.neighbors > n - 1:
            raise ValueError(
                f"formation.neighbors = {self.neighbors} but a robot has only {n - 1} others "
                f"(robots.count = {n}): use neighbors <= {max(n - 1, 1)} or graph = 'complete'"
            )
        if isinstance(self.global_targets, list) and len(self.global_targets) != n:
            raise ValueError(
                f"formation.global_targets has {len(self.global_targets)} entries for "
                f"robots.count = {n}: give one value or {n}"
            )
        if self.leaders is not None:
            if not self.leaders:
                raise ValueError(
                    "formation.leaders = []: give the robot numbers of the leaders, e.g. "
                    "leaders = [1], or remove the key (every robot then knows the reference)"
                )
            for k, r in enumerate(self.leaders):
                if not 1 <= r <= n:
                    raise ValueError(
                        f"formation.leaders[{k}] = {r} but there are {n} robots: use robot "
                        f"numbers 1 ... {n}"
                    )
            if len(set(self.leaders)) != len(self.leaders):
                raise ValueError(
                    f"formation.leaders = {list(self.leaders)} names a robot twice: list each "
                    "leader once"
                )
        if graph:
            self._check_graph(n)
        if self.schedule:
            for k, (t, seg) in enumerate(self.segments()[1:]):
                try:
                    seg.check(n, graph=graph)
                except ValueError as e:
                    raise ValueError(
                        f"formation.schedule[{k}] (from t = {t:g} s, the base [formation] with "
                        f"its keys): {e}"
                    ) from None

    def target_points(self, n: int) -> np.ndarray | None:
        from phalanx.model.formations import regular_polygon

        try:
            self.check(n, graph=False)
        except ValueError as e:
            raise ScenarioError(str(e)) from None
        if self.shape == "hexagon":
            return regular_polygon(6, self.radius)
        if self.shape == "polygon":
            return regular_polygon(n, self.radius)
        if self.shape == "line":
            x = self.spacing * (np.arange(n) - (n - 1) / 2)
            return np.stack([x, np.zeros(n)], axis=1)
        if self.shape == "points":
            return np.asarray(self.points, dtype=float)
        return None

    def build(self, n: int, dtype):
        """(formation, target points (N, 2) [m] or None) for n robots: the base formation's
        pytree, or with a schedule a :class:`~phalanx.model.schedule.ScheduledFormation` of
        every segment (:meth:`build_segments`); the points are the base's."""
        segments, pts = self.build_segments(n, dtype)
        return self.stack_segments(segments, dtype), pts

    def start_times(self) -> list[float]:
        """(S,) the segments' start times [s]: 0, then each schedule entry's time."""
        return [t for t, _ in self.segments()]

    def segment_target_points(self, n: int) -> list[np.ndarray | None]:
        """(S,) each segment's target points (N, 2) [m] (None for a distances table)."""
        return [f.target_points(n) for _, f in self.segments()]

    def build_segments(self, n: int, dtype) -> tuple[list, np.ndarray | None]:
        """(every segment's formation pytree in time order, the base's target points)."""
        if not self.schedule:
            return [self._build_one(n, dtype)[0]], self.target_points(n)
        built = [f._build_one(n, dtype) for _, f in self.segments()]
        return [b[0] for b in built], built[0][1]

    def stack_segments(self, segments: list, dtype):
        """The one formation, or a :class:`~phalanx.model.schedule.ScheduledFormation` of
        the segments (same structure, checked: ScenarioError, one line, otherwise)."""
        if len(segments) == 1:
            return segments[0]
        from phalanx.model.schedule import ScheduleStructureError, scheduled_formation

        try:
            return scheduled_formation(segments, self.start_times(), dtype)
        except ScheduleStructureError as e:
            raise ScenarioError(
                f"formation.schedule[{e.segment - 1}] cannot share the base formation's "
                f"structure ({e}): give every segment the same robot count, kind and graph"
            ) from None

    def adjacency(self, n: int) -> np.ndarray:
        """(N, N) the interaction graph's edge weights (> 0 on an edge)."""
        from phalanx.model.formations import edge_weights, knn_graph

        if self.graph == "knn":
            return knn_graph(self.target_points(n), self.neighbors)
        if self.graph == "edges":
            return edge_weights(n, np.asarray(self.edges, dtype=np.int64) - 1)
        return np.ones((n, n)) - np.eye(n)

    def moving(self, formation, n: int, dtype):
        """The formation with the reference motion and leaders of ``[formation.motion]`` and
        ``leaders`` (:func:`phalanx.model.motion.moving_formation`); as it is without them."""
        if self.motion is None and self.leaders is None:
            return formation
        from phalanx.config.tasks import FormationMotion
        from phalanx.model.formations import points_from_distances
        from phalanx.model.motion import moving_formation

        pts = self.target_points(n)
        if pts is None:
            pts = points_from_distances(np.asarray(self.distances, float))
        mot = self.motion or FormationMotion(kind="velocity")
        leaders = None if self.leaders is None else [r - 1 for r in self.leaders]
        try:
            return moving_formation(formation, mot.build(pts, dtype), pts, gain=mot.gain,
                                    leaders=leaders, adjacency=self.adjacency(n), dtype=dtype)
        except ValueError as e:
            raise ScenarioError(
                f"formation.leaders = {list(self.leaders or [])}: {e}: add an edge to a leader "
                "or make that robot a leader"
            ) from None

    def _build_one(self, n: int, dtype):
        from phalanx.model.formations import (
            bearing_formation,
            displacement_formation,
            distance_table,
            edge_weights,
            knn_graph,
            polynomial_formation,
            table1_hexagon,
        )

        pts = self.target_points(n)
        if self.sparse:  # neighbour lists: O(N k) memory and work
            from phalanx.model.formations import sparse_formation

            edges = (None if self.graph == "knn"
                     else np.asarray(self.edges, dtype=np.int64) - 1)
            c = _per_robot(self.global_targets, n, "formation.global_targets")
            return sparse_formation(pts, graph="knn", k=min(self.neighbors, n - 1),
                                    edges=edges, kappa=self.global_weight, c=c,
                                    dtype=dtype), pts
        if pts is not None:
            dist = distance_table(pts)
        else:
            dist = np.asarray(self.distances, dtype=float)
        weights = None
        if self.graph == "knn":
            weights = knn_graph(pts, self.neighbors)
        elif self.graph == "edges":
            weights = edge_weights(n, np.asarray(self.edges, dtype=np.int64) - 1)
        if self.kind == "displacement":
            return displacement_formation(pts, weights=weights, dtype=dtype), pts
        if self.kind == "bearing":
            a, b = self.scale_edge if self.scale_edge is not None else (1, 2)
            return bearing_formation(
                pts, weights=weights, scale_edge=(a - 1, b - 1), dtype=dtype
            ), pts
        c = _per_robot(self.global_targets, n, "formation.global_targets")
        return polynomial_formation(
            dist, distance_mode=self.distance_mode, weights=weights, kappa=self.global_weight, c=c,
            literal_table=(
                table1_hexagon() * self.radius if self.distance_mode == "literal" else None
            ),
            dtype=dtype,
        ), pts


class Simulation(_Strict):
    """loop: ``continuous`` (controller in every RK4 stage) or ``sampled`` (zero-order hold at
    the control period dt, with ``substeps`` RK4 plant sub-steps). dt [s], duration [s]."""

    loop: Literal["continuous", "sampled"] = "continuous"
    dt: PositiveFloat = 0.01
    duration: PositiveFloat = 30.0
    substeps: Annotated[int, Field(ge=1, le=1000, strict=True)] = 1
    record_every: Count = 1
    seed: Seed = 0
    dtype: Literal["float64", "float32"] = "float64"
    divergence_bound: PositiveFloat = 1e6

    @model_validator(mode="after")
    def _grid(self):
        steps = self.duration / self.dt
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            raise ValueError(
                f"duration = {self.duration} is not a whole number of steps dt = {self.dt}: "
                "make duration a multiple of dt"
            )
        if round(steps) < 1:
            raise ValueError(f"duration = {self.duration} is shorter than one step dt = {self.dt}")
        if round(steps) % self.record_every:
            raise ValueError(
                f"record_every = {self.record_every} does not divide the {round(steps)} steps: "
                "pick a divisor"
            )
        if round(steps) > 50_000_000:
            raise ValueError(f"{round(steps)} steps is too many: raise dt or shorten duration")
        return self

    @property
    def n_steps(self) -> int:
        return round(self.duration / self.dt)


class Sensing(_Strict):
    """snr_db: white Gaussian measurement noise on all measured data at this SNR [dB]
    (omit for noise-free measurements)."""

    snr_db: Annotated[float, Field(gt=-20, le=200, allow_inf_nan=False, strict=True)] | None = None


class FailureEvent(_Strict):
    """Robot ``robot`` (1-based) is held stationary with zero velocity from ``time`` [s]."""

    robot: Count
    time: NonNegFloat = 0.0


class DisturbanceEvent(_Strict):
    """An external disturbance d on (F, tau), eq. (22).

    kind: ``constant`` (value ``force``, ``torque``), ``sinusoid`` (amplitudes ``force``,
    ``torque``, ``frequency`` [Hz], ``phase`` [rad]) or ``random`` (white noise with standard
    deviations ``force``, ``torque``, drawn each step). robots: 1-based list, default all.
    """

    kind: Literal["constant", "sinusoid", "random"]
    force: FiniteFloat = 0.0
    torque: FiniteFloat = 0.0
    frequency: NonNegFloat = 0.0
    phase: FiniteFloat = 0.0
    robots: list[Count] | None = None

    @model_validator(mode="after")
    def _std(self):
        if self.kind == "random" and (self.force < 0 or self.torque < 0):
            raise ValueError(
                "a random disturbance's force and torque are standard deviations: "
                "use values >= 0"
            )
        return self


class Actuators(_Strict):
    """Input nonlinearity: saturation (limits) and dead-zone on F [N] and tau [N m];
    ``wheels = true`` maps to wheel torques of the robot preset and saturates there, inside the
    motors' speed-torque envelope (stall torque, no-load wheel speed) of the preset."""

    force_limit: PositiveFloat | None = None
    torque_limit: PositiveFloat | None = None
    force_deadzone: NonNegFloat = 0.0
    torque_deadzone: NonNegFloat = 0.0
    wheels: Flag = False


class Outputs(_Strict):
    """What ``phalanx run`` writes besides result.nc and metrics.json.

    stream: write result.nc while the run goes, a chunk of records at a time, in memory
    independent of the duration (:func:`phalanx.runner.run_streamed`); the figures, the
    animation and the report are drawn from at most 5000 evenly spaced records."""

    plots: Flag = True
    report: Flag = True
    animation: Flag = False
    stream: Flag = False


class Scenario(_Strict):
    """A whole scenario file."""

    name: str = "scenario"
    description: str = ""
    paper_figure: str | None = None
    robots: Robots
    formation: Formation = Formation()
    controller: dict[str, Any] = Field(default_factory=lambda: {"kind": "feedback_linearization"})
    simulation: Simulation = Simulation()
    sensing: Sensing = Sensing()
    failures: list[FailureEvent] = Field(default_factory=list)
    disturbances: list[DisturbanceEvent] = Field(default_factory=list)
    actuators: Actuators = Actuators()
    safety: Safety = Safety()
    obstacles: list[Obstacle] = Field(default_factory=list)
    arena: Arena | None = None
    communication: Communication | None = None
    outputs: Outputs = Outputs()
    _slots: Any = PrivateAttr(default=None)  # (start points' bytes, assigned_slots())

    @model_validator(mode="after")
    def _cross(self):
        n = self.robots.count
        self.formation.check(n)
        for i, f in enumerate(self.failures):
            if f.robot > n:
                raise ValueError(
                    f"failures[{i}].robot = {f.robot} but there are {n} robots: use 1 ... {n}"
                )
        for i, d in enumerate(self.disturbances):
            for k, r in enumerate(d.robots or []):
                if r > n:
                    raise ValueError(
                        f"disturbances[{i}].robots[{k}] = {r} but there are {n} robots: "
                        f"use 1 ... {n}"
                    )
        duration = self.simulation.duration
        for k, seg in enumerate(self.formation.schedule or []):
            if seg.time >= duration:
                raise ValueError(
                    f"formation.schedule[{k}].time = {seg.time:g} is not before the end of the "
                    f"run (simulation.duration = {duration:g} s): give a time below {duration:g} "
                    "or a longer simulation.duration"
                )
        if self.communication is not None:
            self.communication.steps(self.simulation.dt)
        if self.outputs.stream and (self.formation.schedule or self.formation.motion):
            which = "formation.schedule" if self.formation.schedule else "formation.motion"
            raise ValueError(
                f"outputs.stream = true with {which}: a formation that changes or moves is "
                "not streamed (its metrics need the whole run): set outputs.stream = false"
            )
        if self.actuators.wheels:
            for i, p in enumerate(self.robots.presets()):
                if p.wheel_radius is None:
                    if not isinstance(self.robots.preset, list):
                        raise ValueError(
                            "actuators.wheels = true needs a robot preset with wheel geometry, "
                            f"not '{p.name}'"
                        )
                    raise ValueError(
                        f"actuators.wheels = true needs wheel geometry for every robot: robot "
                        f"{i + 1} (robots.preset[{i}] = '{p.name}') has none: give it a preset "
                        "with wheels or set wheels = false"
                    )
        if self.safety.kind == "cbf" and self.safety.form == "kinematic":
            kind = self.controller.get("kind") if isinstance(self.controller, dict) else None
            if kind != "kinematic":
                raise ValueError(
                    f"safety.form = 'kinematic' filters a velocity command: it needs "
                    f"controller.kind = 'kinematic', not {kind!r}; use safety.form = 'dynamic'"
                )
        if self.safety.kind == "cbf" and self.safety.form == "sampled":
            if self.simulation.loop != "sampled":
                raise ValueError(
                    "safety.form = 'sampled' plans over the control period of the sampled "
                    f"loop, not simulation.loop = {self.simulation.loop!r}: set simulation.loop "
                    "= 'sampled' or use safety.form = 'dynamic'")
            if not self.held_form_applies():
                raise ValueError(
                    "safety.form = 'sampled' needs every robot on wheels with a wheel speed "
                    "limit: set actuators.wheels = true with robot presets that have one "
                    "(e.g. 'turtlebot3_burger'), or use safety.form = 'dynamic'")
        return self

    def held_form_applies(self) -> bool:
        """Whether every robot runs on wheels with a finite wheel speed limit (the sampled
        safety filter's plant)."""
        if not self.actuators.wheels:
            return False
        return all(p.wheel_radius and p.track and p.max_wheel_speed
                   and np.isfinite(p.max_wheel_speed) for p in self.robots.presets())

    def plant_substeps(self) -> int:
        """RK4 sub-steps per step: ``simulation.substeps``, raised where the robots' motor
        envelope needs a shorter plant step (:func:`phalanx.model.actuators.envelope_step`:
        2.4 ms for a TurtleBot3 Burger, whose wheels on the envelope's slope have a mode of
        1041 1/s)."""
        from phalanx.model.actuators import envelope_step

        sim = self.simulation
        if not self.actuators.wheels:
            return sim.substeps
        ps = self.robots.presets()
        m, J, _ = self.robots.parameters()

        def get(f):
            return np.asarray([getattr(p, f) or 0.0 for p in ps], float)

        speed = np.asarray([p.max_wheel_speed or np.inf for p in ps], float)
        torque = np.asarray([p.max_wheel_torque or np.inf for p in ps], float)
        h = envelope_step(m, J, get("wheel_radius"), get("track"), torque, speed)
        need = int(np.ceil(sim.dt / h - 1e-9)) if np.isfinite(h) else 1
        return max(sim.substeps, need)

    def safety_form(self) -> str:
        """The safety filter's form, ``auto`` resolved: ``sampled`` in the sampled loop when
        every robot runs on speed-limited wheels, else ``dynamic``."""
        f = self.safety.form
        if f != "auto":
            return f
        return ("sampled" if self.simulation.loop == "sampled" and self.held_form_applies()
                else "dynamic")

    def assigned_slots(self) -> np.ndarray | None:
        """(N,) the target point each robot takes under ``formation.assign = 'start'``
        (robot i the i-th point as written: ``None``), from the start poses' look-ahead
        points (:func:`phalanx.model.assignment.assign_targets`)."""
        f = self.formation
        if f.assign != "start":
            return None
        from phalanx.model.assignment import assign_targets

        n = self.robots.count
        poses = self.initial_poses()
        L = self.robots.parameters()[2]
        z = poses[:, :2] + L[:, None] * np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], 1)
        key = z.tobytes()
        if self._slots is not None and self._slots[0] == key:
            return self._slots[1]
        try:
            perm = assign_targets(z, f.target_points(n), rotate=f.kind == "distance",
                                  translate=f.global_weight == 0.0)
        except ValueError as e:
            raise ScenarioError(f"formation.assign = 'start': {e}: set assign = 'none'") from None
        self._slots = (key, perm)
        return perm

    def slot_formation(self) -> Formation:
        """The ``[formation]`` with its target points in the robots' order: as written, or
        under ``assign = 'start'`` as points reordered by :meth:`assigned_slots` (per-robot
        global targets follow their points)."""
        perm = self.assigned_slots()
        f = self.formation
        if perm is None:
            return f
        n = self.robots.count
        update = {"shape": "points", "points": [tuple(p) for p in f.target_points(n)[perm]]}
        if isinstance(f.global_targets, list):
            update["global_targets"] = [f.global_targets[int(i)] for i in perm]
        return f.model_copy(update=update)

    def scene(self):
        """The run's :class:`~phalanx.model.scene.Scene`: body radii, obstacles, arena."""
        return build_scene(self.robots.radii(), self.obstacles, self.arena)

    def initial_poses(self) -> np.ndarray:
        """(N, 3) start poses; a random draw keeps the bodies off each other, the obstacles
        and the walls (:meth:`Robots.initial_poses`)."""
        scene = self.scene() if (self.obstacles or self.arena is not None) else None
        return self.robots.initial_poses(scene)

    def scene_check(self) -> None:
        """Refuse overlapping starts, covered starts or targets, starts outside the arena:
        ScenarioError, one line."""
        try:
            targets = self.formation.segment_target_points(self.robots.count)
        except (ScenarioError, ValueError):
            targets = [None]
        try:
            scene, starts = self.scene(), self.initial_poses()[:, :2]
            for k, pts in enumerate(targets):
                try:
                    check_scene(scene, self.obstacles, starts, pts)
                except ValueError as e:
                    if k == 0 or "target point" not in str(e):
                        raise
                    raise ValueError(f"formation.schedule[{k - 1}]: {e}") from None
        except ValueError as e:
            msg = str(e)
            if self.robots.random is not None and "overlap at the start" in msg:
                r = self.robots.random
                msg = (f"robots.random: {self.robots.count} bodies of radius up to "
                       f"{self.robots.radii().max():g} m do not fit without overlapping in "
                       f"x = [{r.x[0]:g}, {r.x[1]:g}], y = [{r.y[0]:g}, {r.y[1]:g}]: widen "
                       "robots.random.x and .y or lower robots.radius")
            raise ScenarioError(msg) from None

    def controller_config(self):
        from phalanx.config.controllers import parse_controller

        return parse_controller(self.controller)


# --- What a run needs -----------------------------------------------------------------

TIME_LIMIT_S = 24 * 3600.0
"""A scenario whose run is estimated to take longer than this (at a fast machine's speed) is
refused."""

_FLOPS = 2e9  # floating-point operations per second of one core, on the fast side
_STEP_S = 1e-6  # the least time of one step, whatever the swarm [s]
_RECORD_FLOATS = 16  # per robot and record: plant (5), u_cmd, u, d (2 each), aux
#: records of a streamed run (``outputs.stream``) kept in memory for its figures, at most
STREAM_KEEP_RECORDS = 5000
#: bytes of records per chunk of a streamed run, at most (about)
STREAM_CHUNK_BYTES = 32 << 20
#: bytes per robot and record of a streamed chunk (the records and their dataset)
STREAM_RECORD_BYTES = 24 * 8


def _pair_count(s: Scenario, n: int) -> int:
    """Pairs the shape metrics compare (the formation's weighted pairs): N (N - 1) / 2 for
    the complete graph, at most N k for ``knn`` and the edges for ``edges``. (A scenario's
    formation arrays are N x N whatever the graph, its weights masking the pairs, unless
    ``formation.sparse``.)"""
    f = s.formation
    if f.graph == "knn":
        return n * min(n - 1, f.neighbors)
    if f.graph == "edges" and f.edges:
        return len(f.edges)
    return n * (n - 1) // 2


def stream_keep_records(n: int) -> int:
    """Records of a streamed run of n robots kept in memory for its figures: at most
    :data:`STREAM_KEEP_RECORDS`, and at most :data:`STREAM_CHUNK_BYTES` of them (2 at
    least)."""
    return int(max(2, min(STREAM_KEEP_RECORDS, STREAM_CHUNK_BYTES // (STREAM_RECORD_BYTES * n))))


def memory_limit() -> int:
    """This machine's physical memory [bytes] (16 GiB where the system does not say)."""
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return 16 * 2**30


def _controller_size(controller) -> tuple[int, int]:
    """(state floats per robot, state floats per robot and other robot) of a controller."""
    kind = getattr(controller, "kind", "")
    if kind == "adaptive_fuzzy_hinf":
        n_h = controller.fuzzy_h.n_rules if controller.fuzzy_h is not None else 21
        n_g = controller.fuzzy_g.n_rules if controller.fuzzy_g is not None else 3
        return 2 * n_h + 4 * n_g + 4, 0
    if kind == "fuzzy_smc":
        return 4, 16  # Theta (N, 8N, 2)
    return 4, 0


def estimate(s: Scenario, controller=None, record_every: int | None = None,
             count: int | None = None) -> dict:
    """What a run of ``s`` needs, by arithmetic on its sizes (nothing is built).

    Parameters
    ----------
    s : Scenario
        The scenario.
    controller : ControllerConfig or None
        Its controller settings (default: parsed from ``s``).
    record_every, count : int or None
        Other values of ``simulation.record_every`` and ``robots.count`` (to find a fix).

    Returns
    -------
    dict
        ``memory_bytes`` (the simulation: the formation arrays of every segment, N x N for
        every graph (its weights mask the pairs), and RK4 copies of the state; the
        records on the device and their host copies, for a streamed run only a chunk's and
        the kept ones; the per-pair series of every record that the metrics compute, one
        per pair of the formation's graph), ``seconds`` (a low estimate of the run's
        time), ``records`` and the parts ``simulation_bytes`` and ``records_bytes``
        (records and metrics).
    """
    if controller is None:
        controller = s.controller_config()
    n = s.robots.count if count is None else count
    sim = s.simulation
    steps = sim.n_steps
    every = sim.record_every if record_every is None else record_every
    records = steps // every + 1
    item = 8 if sim.dtype == "float64" else 4
    per_robot, per_pair = _controller_size(controller)
    copies = 8  # RK4: state, four stages, temporaries
    segments = 1 + len(s.formation.schedule or [])  # each with its N x N formation arrays
    pairs = _pair_count(s, n)
    # formation arrays per robot: N, or with formation.sparse the padded neighbour lists
    width = min(n, 2 * max(1, pairs // max(n, 1))) if s.formation.sparse else n
    simulation = item * (copies * (n * (5 + per_robot) + per_pair * n * n)
                         + (6 + 3 * segments) * n * width)
    held = records  # in memory at once: all, or a streamed run's chunk and kept records
    if s.outputs.stream:
        chunk = max(1, STREAM_CHUNK_BYTES // (STREAM_RECORD_BYTES * n))
        held = min(records, chunk + stream_keep_records(n))
    # the records on the device and their host copies; the metrics' per-pair series
    recorded = held * n * _RECORD_FLOATS * (item + 3 * 8) + 48 * held * pairs
    stages = 4 * (s.plant_substeps() if sim.loop == "sampled" else 1)
    flops = steps * stages * (30 * n * width + 40 * per_pair * n * n + 20 * n * (per_robot + 10))
    seconds = flops / _FLOPS + steps * _STEP_S + 10 * records * pairs / _FLOPS
    return {
        "memory_bytes": simulation + recorded, "seconds": seconds, "records": records,
        "simulation_bytes": simulation, "records_bytes": recorded,
    }


def _size(b: float) -> str:
    for unit, k in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if b >= k:
            return f"{b / k:.3g} {unit}"
    return f"{b / 1e3:.3g} kB"


def _duration(sec: float) -> str:
    return f"{sec / 86400:.3g} days" if sec >= 86400 else f"{sec / 3600:.3g} h"


def check_resources(s: Scenario, controller=None, *, limit_bytes: int | None = None,
                    limit_s: float = TIME_LIMIT_S) -> dict:
    """Refuse a scenario whose run would not fit in memory or would take days.

    Parameters
    ----------
    s : Scenario
    controller : ControllerConfig or None
    limit_bytes : int or None
        The memory a run may take (default: this machine's, :func:`memory_limit`).
    limit_s : float
        The time a run may take [s] (:data:`TIME_LIMIT_S`).

    Returns
    -------
    dict
        :func:`estimate`. Raises ScenarioError (one line naming the key to change and a value
        that fits) when the estimate is over a limit.
    """
    if controller is None:
        controller = s.controller_config()
    limit = memory_limit() if limit_bytes is None else limit_bytes
    need = estimate(s, controller)
    n, sim = s.robots.count, s.simulation
    if need["memory_bytes"] <= limit and need["seconds"] <= limit_s:
        return need

    def fits(e):
        return e["memory_bytes"] <= limit and e["seconds"] <= limit_s

    what = (
        f"about {_size(need['memory_bytes'])} of memory (this machine has {_size(limit)})"
        if need["memory_bytes"] > limit
        else f"at least {_duration(need['seconds'])}"
    )
    head = (
        f"robots.count = {n} for {sim.n_steps} steps recorded every {sim.record_every} "
        f"({need['records']} records) needs {what}"
    )
    steps = sim.n_steps
    divisors = sorted(
        {d for k in range(1, math.isqrt(steps) + 1) if steps % k == 0 for d in (k, steps // k)}
    )
    every = next(
        (d for d in divisors if d > sim.record_every and fits(estimate(s, controller, d))), None
    )
    if every is not None:
        raise ScenarioError(
            f"{head}: set simulation.record_every = {every} (or more), or shorten "
            "simulation.duration"
        )
    lo, hi = 1, n  # the largest count that fits, recording only the start and the end
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if fits(estimate(s, controller, steps, mid)):
            lo = mid
        else:
            hi = mid - 1
    raise ScenarioError(
        f"{head}: lower robots.count (at most about {lo} fit, with simulation.record_every = "
        f"{steps}), shorten simulation.duration or raise simulation.dt; a scenario file's "
        "formation is dense (N x N pairs) unless formation.sparse = true with a knn or edges "
        "graph"
    )


# --- Loading ----------------------------------------------------------------


def load_scenario_dict(path: str | Path) -> dict:
    p = Path(path)
    if not p.exists():
        if p.is_symlink():
            try:
                p.resolve(strict=True)
            except (RuntimeError, OSError) as e:
                if isinstance(e, RuntimeError) or getattr(e, "errno", None) == 40:  # ELOOP
                    raise ScenarioError(
                        f"{p}: a loop of symbolic links: point the link at a scenario file"
                    ) from None
            raise ScenarioError(
                f"{p}: a symbolic link to {os.readlink(p)}, which does not exist: fix the link"
            )
        raise ScenarioError(f"{p}: no such file: check the path")
    if p.is_dir():
        raise ScenarioError(f"{p}: is a folder, not a scenario file: give a .toml file")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(
            f"{p}: cannot read it ({e.__class__.__name__}): give a readable TOML text file"
        ) from None
    if not text.strip():
        raise ScenarioError(f"{p}: the file is empty: a scenario needs at least a [robots] table")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{p}: not valid TOML ({e}): fix the syntax") from None


def scenario_from_dict(data: dict, source: str = "scenario") -> Scenario:
    try:
        s = Scenario.model_validate(data)
    except ValidationError as e:
        raise ScenarioError(pydantic_one_line(e, source)) from None
    # the controller's table (its kind picks the schema) and what the run would need
    try:
        controller = s.controller_config()
        check_resources(s, controller)
        s.scene_check()
    except ScenarioError as e:
        raise ScenarioError(f"{source}: {e}") from None
    return s


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file; raises ScenarioError with one line."""
    return scenario_from_dict(load_scenario_dict(path), str(path))


# --- Building a run -----------------------------------------------------------


class BuiltRun:
    """What a scenario builds: the system pytree, the initial plant state, the PRNG key, the
    config."""

    def __init__(self, scenario: Scenario, system, plant0, key, cfg, target_points):
        self.scenario = scenario
        self.scene = scenario.scene()
        self.system = system
        self.plant0 = plant0
        self.key = key
        self.cfg = cfg
        self.target_points = target_points


def _safe(s: Scenario, controller, actuators, m, J, L, dtype):
    """The controller followed by the scenario's ``[safety]`` filter."""
    import jax.numpy as jnp

    from phalanx.controllers.safe import SafeController, feed_correction
    from phalanx.model.safety import cbf_filter

    scene = s.scene()
    f = s.safety
    filt = cbf_filter(
        radius=scene.radius, L=L, m=m, J=J, circles=scene.circles, polygons=scene.polygons,
        arena=scene.arena, gamma=f.gamma, margin=f.margin, range_m=f.range_m,
        neighbors=f.max_neighbors, form=s.safety_form(), actuators=actuators, swerve=f.swerve,
        dtype=dtype,
    )
    return SafeController(feed_correction(controller), filt, jnp.asarray(s.simulation.dt, dtype))


def _communicating(s: Scenario, controller, formation, dtype):
    """The controller fed from messages only (``[communication]``)."""
    from phalanx.controllers.communicating import Communicating
    from phalanx.model.communication import channel

    c = s.communication
    delay, period = c.steps(s.simulation.dt)
    return Communicating(controller, formation, channel(
        delay=delay, period=period, model=c.model, range_m=c.range_m, dropout=c.dropout,
        burst_length=c.burst_length, dtype=dtype))


def _with_obstacles(s: Scenario, formation, L, dtype):
    """The formation plus the repulsive terms of the obstacles with a weight."""
    import jax.numpy as jnp

    from phalanx.model.obstacles import WithObstacles
    from phalanx.model.safety import pad_polygons

    scene = s.scene()
    order = ([o for o in s.obstacles if o.kind == "circle"]
             + [o for o in s.obstacles if o.kind == "polygon"])
    return WithObstacles(
        base=formation, reach=jnp.asarray(scene.radius + L, dtype),
        circles=jnp.asarray(scene.circles, dtype), polygons=pad_polygons(scene.polygons, dtype),
        weights=jnp.asarray([o.weight for o in order], dtype),
        influence=jnp.asarray([o.influence_m for o in order], dtype),
    )


def run_controller(s: Scenario, controller, actuators, formation, dtype):
    """A controller built from the scenario's ``[controller]`` as its run uses it: for a
    ``sampled`` loop its state's Euler step per period made the exact update where it has
    one (``for_period``), then the ``[safety]`` filter after it and the ``[communication]``
    channel before it. actuators: the run's :class:`~phalanx.model.actuators.Actuators`;
    formation: the run's formation."""
    if s.simulation.loop == "sampled" and hasattr(controller, "for_period"):
        controller = controller.for_period(s.simulation.dt)
    if s.safety.kind == "cbf":
        m, J, L = s.robots.parameters()
        controller = _safe(s, controller, actuators, m, J, L, dtype)
    if s.communication is not None:
        controller = _communicating(s, controller, formation, dtype)
    return controller


def build(s: Scenario, *, formation=None) -> BuiltRun:
    """Scenario -> (System, initial state, key, SimConfig). Needs x64 enabled for float64.

    formation: a formation object used instead of the scenario's ``[formation]`` table,
    e.g. ``phalanx.config.plugins.potential_formation(F, target_points)`` for a user
    potential F(z).
    """
    import jax
    import jax.numpy as jnp

    from phalanx.arrays import const, full, prng_key
    from phalanx.model.actuators import Actuators as ActuatorModel
    from phalanx.model.events import Disturbance, Failures
    from phalanx.model.robots import RobotParams
    from phalanx.model.sensing import sensing_from_snr
    from phalanx.sim.types import SimConfig, System

    s.scene_check()  # (also for a Scenario made in Python, not read from a file)
    dtype = jnp.float64 if s.simulation.dtype == "float64" else jnp.float32
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    n = s.robots.count
    m, J, L = s.robots.parameters()
    robots = RobotParams(const(m, dtype), const(J, dtype), const(L, dtype))
    obstacle_terms = any(o.weight > 0 for o in s.obstacles)
    if formation is None:
        # every segment of a schedule gets the obstacle terms before the segments are stacked
        slots = s.slot_formation()  # the target points in the robots' order
        segments, pts = slots.build_segments(n, dtype)
        if obstacle_terms:
            segments = [_with_obstacles(s, f, L, dtype) for f in segments]
        formation = slots.stack_segments(segments, dtype)
        formation = slots.moving(formation, n, dtype)
    else:
        from phalanx.config.plugins import check_formation

        formation, pts = check_formation(formation, n, dtype), None
        if obstacle_terms:
            formation = _with_obstacles(s, formation, L, dtype)
    try:
        controller = s.controller_config().build(m_true=m, J_true=J, L=L, n=n, dtype=dtype)
    except ScenarioError:
        raise
    except ValueError as e:  # a setting the schema cannot check without building
        raise ScenarioError(f"{s.name}: controller: {' '.join(str(e).split())}") from None

    fail = np.full(n, np.inf)
    for f in s.failures:
        fail[f.robot - 1] = min(fail[f.robot - 1], f.time)
    dist = {k: np.zeros((n, 2)) for k in ("constant", "amplitude", "frequency", "phase", "std")}
    for d in s.disturbances:
        idx = np.arange(n) if d.robots is None else np.asarray(d.robots) - 1
        vec = np.array([d.force, d.torque])
        if d.kind == "constant":
            dist["constant"][idx] += vec
        elif d.kind == "sinusoid":
            dist["amplitude"][idx] = vec
            dist["frequency"][idx] = d.frequency
            dist["phase"][idx] = d.phase
        else:
            dist["std"][idx] = vec
    a = s.actuators
    presets = s.robots.presets()  # each robot's: wheel geometry and limits per robot
    inf = np.full(n, np.inf)

    def wheel(field, off):
        """(N,) each robot's preset value of field with wheels, else ``off``."""
        return np.asarray([getattr(p, field) if (a.wheels and getattr(p, field)) else off
                           for p in presets], dtype=float)

    speed = wheel("max_wheel_speed", np.inf)
    act = ActuatorModel(
        force_limit=const(inf if a.force_limit is None else np.full(n, a.force_limit), dtype),
        torque_limit=const(inf if a.torque_limit is None else np.full(n, a.torque_limit), dtype),
        force_deadzone=full((n,), a.force_deadzone, dtype),
        torque_deadzone=full((n,), a.torque_deadzone, dtype),
        wheel_radius=const(wheel("wheel_radius", 0.0), dtype),
        track=const(wheel("track", 0.0), dtype),
        wheel_torque_limit=const(wheel("max_wheel_torque", np.inf), dtype),
        max_wheel_speed=const(speed, dtype) if np.any(np.isfinite(speed)) else None,
    )
    controller = run_controller(s, controller, act, formation, dtype)
    system = System(
        robots=robots,
        formation=formation,
        controller=controller,
        sensing=sensing_from_snr(s.sensing.snr_db, dtype),
        disturbance=Disturbance(**{k: const(v, dtype) for k, v in dist.items()}),
        failures=Failures(const(fail, dtype)),
        actuators=act,
    )
    poses = s.initial_poses()
    plant0 = const(np.concatenate([poses, np.zeros((n, 2))], axis=1), dtype)
    sim = s.simulation
    cfg = SimConfig(
        dt=sim.dt, n_records=sim.n_steps // sim.record_every, record_every=sim.record_every,
        substeps=s.plant_substeps(), loop=sim.loop, bound=sim.divergence_bound,
    )
    key = prng_key(sim.seed)
    return BuiltRun(s, system, plant0, key, cfg, pts)
