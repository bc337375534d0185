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
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from phalanx.errors import ScenarioError, pydantic_one_line

PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True)


def _per_robot(value, n: int, name: str) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        return np.full(n, float(a))
    if a.shape != (n,):
        raise ScenarioError(f"{name} has {a.size} entries for {n} robots: give one value or {n}")
    return a


class RandomStart(_Strict):
    """Seeded uniform draw of initial positions (robot centres) and headings."""

    x: tuple[FiniteFloat, FiniteFloat] = (-1.0, 1.0)
    y: tuple[FiniteFloat, FiniteFloat] = (-1.0, 1.0)
    heading: tuple[FiniteFloat, FiniteFloat] = (-math.pi, math.pi)
    seed: int = 0

    @model_validator(mode="after")
    def _ordered(self):
        for name in ("x", "y", "heading"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"random.{name} = [{lo}, {hi}]: the lower bound must be below the upper")
        return self


class Robots(_Strict):
    """The swarm. m [kg], J [kg m^2], L [m]: one value for all or one per robot."""

    count: Annotated[int, Field(ge=1, le=1_000_000)]
    preset: str | None = None
    m: PositiveFloat | list[PositiveFloat] | None = None
    J: PositiveFloat | list[PositiveFloat] | None = None
    L: PositiveFloat | list[PositiveFloat] | None = None
    poses: list[tuple[FiniteFloat, FiniteFloat, FiniteFloat]] | None = None
    random: RandomStart | None = None

    @field_validator("preset")
    @classmethod
    def _preset(cls, v):
        from phalanx.model.robots import PRESETS

        if v is not None and v not in PRESETS:
            raise ValueError(f"unknown robot preset: use one of {', '.join(PRESETS)}")
        return v

    @model_validator(mode="after")
    def _start(self):
        if self.poses is None and self.random is None:
            raise ValueError("give robots.poses = [[x, y, theta], ...] or a [robots.random] table")
        if self.poses is not None and self.random is not None:
            raise ValueError("give robots.poses or [robots.random], not both")
        if self.poses is not None and len(self.poses) != self.count:
            raise ValueError(f"{len(self.poses)} poses for count = {self.count}: give one pose per robot")
        for name in ("m", "J", "L"):
            v = getattr(self, name)
            if isinstance(v, list) and len(v) != self.count:
                raise ValueError(f"{name} has {len(v)} entries for count = {self.count}: give one value or {self.count}")
        return self

    def parameters(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        from phalanx.model.robots import PRESETS

        p = PRESETS[self.preset or "paper"]
        n = self.count
        m = _per_robot(self.m if self.m is not None else p.m, n, "robots.m")
        J = _per_robot(self.J if self.J is not None else p.J, n, "robots.J")
        L = _per_robot(self.L if self.L is not None else p.L, n, "robots.L")
        return m, J, L

    def initial_poses(self) -> np.ndarray:
        if self.poses is not None:
            return np.asarray(self.poses, dtype=float)
        r = self.random
        rng = np.random.default_rng(r.seed)
        n = self.count
        return np.stack(
            [rng.uniform(*r.x, n), rng.uniform(*r.y, n), rng.uniform(*r.heading, n)], axis=1
        )


SHAPES = ("hexagon", "polygon", "line", "points", "distances")


class Formation(_Strict):
    """Target shape and potential (3)/(4)/(51).

    shape: ``hexagon`` (the paper's, 6 robots), ``polygon`` (regular, any count), ``line``,
    ``points`` (give ``points``), ``distances`` (give a symmetric ``distances`` table).
    distance_mode: ``squared`` (default: squared targets, exact shape) or ``literal``
    ((51) as printed, hexagon only: Table 1's distances compared with squared distances).
    graph: ``complete`` (all pairs, the paper's) or ``knn`` (each robot tied to its
    ``neighbors`` nearest targets).
    global_weight, global_targets: the optional global term Q_i = kappa (|z_i|^2 - c_i)^2.
    """

    shape: Literal["hexagon", "polygon", "line", "points", "distances"] = "hexagon"
    radius: PositiveFloat = 1.0
    spacing: PositiveFloat = 1.0
    points: list[tuple[FiniteFloat, FiniteFloat]] | None = None
    distances: list[list[NonNegFloat]] | None = None
    distance_mode: Literal["squared", "literal"] = "squared"
    graph: Literal["complete", "knn"] = "complete"
    neighbors: Annotated[int, Field(ge=1)] = 4
    global_weight: NonNegFloat = 0.0
    global_targets: NonNegFloat | list[NonNegFloat] = 0.0

    @model_validator(mode="after")
    def _consistent(self):
        if self.shape == "points" and self.points is None:
            raise ValueError("shape = 'points' needs formation.points = [[x, y], ...]")
        if self.shape == "distances":
            if self.distances is None:
                raise ValueError("shape = 'distances' needs a formation.distances table")
            d = np.asarray(self.distances, dtype=float)
            if d.ndim != 2 or d.shape[0] != d.shape[1]:
                raise ValueError("formation.distances must be a square N x N table")
            if not np.allclose(d, d.T):
                i, j = np.argwhere(~np.isclose(d, d.T))[0]
                raise ValueError(
                    f"formation.distances is not symmetric: d[{i + 1}][{j + 1}] = {d[i, j]} but "
                    f"d[{j + 1}][{i + 1}] = {d[j, i]}; make the table symmetric"
                )
            if np.any(np.diag(d) != 0):
                raise ValueError("formation.distances must have zeros on its diagonal")
        if self.distance_mode == "literal" and self.shape != "hexagon":
            raise ValueError("distance_mode = 'literal' reproduces Table 1 and needs shape = 'hexagon'")
        return self

    def target_points(self, n: int) -> np.ndarray | None:
        from phalanx.model.formations import regular_polygon

        if self.shape == "hexagon":
            if n != 6:
                raise ScenarioError(
                    f"formation.shape = 'hexagon' needs robots.count = 6, got {n}: use shape = 'polygon' for {n} robots"
                )
            return regular_polygon(6, self.radius)
        if self.shape == "polygon":
            if n < 3:
                raise ScenarioError(f"formation.shape = 'polygon' needs at least 3 robots, got {n}")
            return regular_polygon(n, self.radius)
        if self.shape == "line":
            x = self.spacing * (np.arange(n) - (n - 1) / 2)
            return np.stack([x, np.zeros(n)], axis=1)
        if self.shape == "points":
            p = np.asarray(self.points, dtype=float)
            if p.shape[0] != n:
                raise ScenarioError(f"formation.points has {p.shape[0]} points for {n} robots: give one per robot")
            return p
        return None

    def build(self, n: int, dtype):
        from phalanx.model.formations import distance_table, knn_graph, polynomial_formation, table1_hexagon

        pts = self.target_points(n)
        if pts is not None:
            dist = distance_table(pts)
        else:
            dist = np.asarray(self.distances, dtype=float)
            if dist.shape[0] != n:
                raise ScenarioError(f"formation.distances is {dist.shape[0]} x {dist.shape[0]} for {n} robots")
        weights = None
        if self.graph == "knn":
            if pts is None:
                raise ScenarioError("formation.graph = 'knn' needs target points (not a distances table)")
            weights = knn_graph(pts, self.neighbors)
        c = _per_robot(self.global_targets, n, "formation.global_targets")
        return polynomial_formation(
            dist, distance_mode=self.distance_mode, weights=weights, kappa=self.global_weight, c=c,
            literal_table=table1_hexagon() * self.radius if self.distance_mode == "literal" else None,
            dtype=dtype,
        ), pts


class Simulation(_Strict):
    """loop: ``continuous`` (controller in every RK4 stage) or ``sampled`` (zero-order hold at
    the control period dt, with ``substeps`` RK4 plant sub-steps). dt [s], duration [s]."""

    loop: Literal["continuous", "sampled"] = "continuous"
    dt: PositiveFloat = 0.01
    duration: PositiveFloat = 30.0
    substeps: Annotated[int, Field(ge=1, le=1000)] = 1
    record_every: Annotated[int, Field(ge=1)] = 1
    seed: Annotated[int, Field(ge=0)] = 0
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

    snr_db: Annotated[float, Field(gt=-20, le=200, allow_inf_nan=False)] | None = None


class FailureEvent(_Strict):
    """Robot ``robot`` (1-based) is held stationary with zero velocity from ``time`` [s]."""

    robot: Annotated[int, Field(ge=1)]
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
    robots: list[Annotated[int, Field(ge=1)]] | None = None

    @model_validator(mode="after")
    def _std(self):
        if self.kind == "random" and (self.force < 0 or self.torque < 0):
            raise ValueError("a random disturbance's force and torque are standard deviations: use values >= 0")
        return self


class Actuators(_Strict):
    """Input nonlinearity: saturation (limits) and dead-zone on F [N] and tau [N m];
    ``wheels = true`` maps to wheel torques of the robot preset and saturates there, inside the
    motors' speed-torque envelope (stall torque, no-load wheel speed) of the preset."""

    force_limit: PositiveFloat | None = None
    torque_limit: PositiveFloat | None = None
    force_deadzone: NonNegFloat = 0.0
    torque_deadzone: NonNegFloat = 0.0
    wheels: bool = False


class Outputs(_Strict):
    """What ``phalanx run`` writes besides result.nc and metrics.json."""

    plots: bool = True
    report: bool = True
    animation: bool = False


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
    outputs: Outputs = Outputs()

    @model_validator(mode="after")
    def _cross(self):
        n = self.robots.count
        for f in self.failures:
            if f.robot > n:
                raise ValueError(f"failures: robot = {f.robot} but there are {n} robots: use 1 ... {n}")
        for d in self.disturbances:
            for r in d.robots or []:
                if r > n:
                    raise ValueError(f"disturbances: robot {r} but there are {n} robots: use 1 ... {n}")
        if self.actuators.wheels:
            from phalanx.model.robots import PRESETS

            p = PRESETS[self.robots.preset or "paper"]
            if p.wheel_radius is None:
                raise ValueError(
                    f"actuators.wheels = true needs a robot preset with wheel geometry, not '{p.name}'"
                )
        return self

    def controller_config(self):
        from phalanx.config.controllers import parse_controller

        return parse_controller(self.controller)


# --- Loading ----------------------------------------------------------------


def load_scenario_dict(path: str | Path) -> dict:
    p = Path(path)
    if not p.exists():
        raise ScenarioError(f"{p}: no such file: check the path")
    if p.is_dir():
        raise ScenarioError(f"{p}: is a folder, not a scenario file: give a .toml file")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(f"{p}: cannot read it ({e.__class__.__name__}): give a readable TOML text file")
    if not text.strip():
        raise ScenarioError(f"{p}: the file is empty: a scenario needs at least a [robots] table")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{p}: not valid TOML ({e}): fix the syntax")


def scenario_from_dict(data: dict, source: str = "scenario") -> Scenario:
    try:
        s = Scenario.model_validate(data)
    except ValidationError as e:
        raise ScenarioError(pydantic_one_line(e, source)) from None
    # checks that need building
    try:
        s.formation.target_points(s.robots.count)
        s.robots.parameters()
        s.controller_config()
    except ScenarioError as e:
        raise ScenarioError(f"{source}: {e}") from None
    return s


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file; raises ScenarioError with one line."""
    return scenario_from_dict(load_scenario_dict(path), str(path))


# --- Building a run -----------------------------------------------------------


class BuiltRun:
    """What a scenario builds: the system pytree, the initial plant state, the PRNG key, the config."""

    def __init__(self, scenario: Scenario, system, plant0, key, cfg, target_points):
        self.scenario = scenario
        self.system = system
        self.plant0 = plant0
        self.key = key
        self.cfg = cfg
        self.target_points = target_points


def build(s: Scenario) -> BuiltRun:
    """Scenario -> (System, initial state, key, SimConfig). Needs x64 enabled for float64."""
    import jax
    import jax.numpy as jnp

    from phalanx.model.actuators import Actuators as ActuatorModel
    from phalanx.arrays import const, full, prng_key
    from phalanx.model.events import Disturbance, Failures
    from phalanx.model.robots import PRESETS, RobotParams
    from phalanx.model.sensing import sensing_from_snr
    from phalanx.sim.types import SimConfig, System

    dtype = jnp.float64 if s.simulation.dtype == "float64" else jnp.float32
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    n = s.robots.count
    m, J, L = s.robots.parameters()
    robots = RobotParams(const(m, dtype), const(J, dtype), const(L, dtype))
    formation, pts = s.formation.build(n, dtype)
    controller = s.controller_config().build(m_true=m, J_true=J, L=L, n=n, dtype=dtype)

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
    p = PRESETS[s.robots.preset or "paper"]
    inf = np.full(n, np.inf)
    act = ActuatorModel(
        force_limit=const(inf if a.force_limit is None else np.full(n, a.force_limit), dtype),
        torque_limit=const(inf if a.torque_limit is None else np.full(n, a.torque_limit), dtype),
        force_deadzone=full((n,), a.force_deadzone, dtype),
        torque_deadzone=full((n,), a.torque_deadzone, dtype),
        wheel_radius=full((n,), p.wheel_radius if a.wheels else 0.0, dtype),
        track=full((n,), p.track if a.wheels else 0.0, dtype),
        wheel_torque_limit=full(
            (n,), p.max_wheel_torque if (a.wheels and p.max_wheel_torque) else np.inf, dtype
        ),
        max_wheel_speed=(
            full((n,), p.max_wheel_speed, dtype) if (a.wheels and p.max_wheel_speed) else None
        ),
    )
    system = System(
        robots=robots,
        formation=formation,
        controller=controller,
        sensing=sensing_from_snr(s.sensing.snr_db, dtype),
        disturbance=Disturbance(**{k: const(v, dtype) for k, v in dist.items()}),
        failures=Failures(const(fail, dtype)),
        actuators=act,
    )
    poses = s.robots.initial_poses()
    plant0 = const(np.concatenate([poses, np.zeros((n, 2))], axis=1), dtype)
    sim = s.simulation
    cfg = SimConfig(
        dt=sim.dt, n_records=sim.n_steps // sim.record_every, record_every=sim.record_every,
        substeps=sim.substeps, loop=sim.loop, bound=sim.divergence_bound,
    )
    key = prng_key(sim.seed)
    return BuiltRun(s, system, plant0, key, cfg, pts)
