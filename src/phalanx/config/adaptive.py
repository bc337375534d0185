"""Scenario settings of the adaptive fuzzy H-infinity controller (``kind = "adaptive_fuzzy_hinf"``).

The schema of its ``[controller]`` table: the gains of the error dynamics (27), the
adaptation rates of (43)-(44), the attenuation r and rho of (42), (45)-(46), the weight Q
of (45), the parameter bounds of the projection and the fuzzy rule bases of (29)-(30);
:meth:`AdaptiveFuzzyConfig.build` makes the controller
(:func:`phalanx.controllers.adaptive_fuzzy.adaptive_fuzzy`).

Example (the defaults, i.e. Example II)::

    [controller]
    kind = "adaptive_fuzzy_hinf"
    k1 = 15.0          # (27)
    k2 = 4.0
    gamma1 = 15.0      # (43)
    gamma2 = 15.0      # (44)
    r = 0.05           # (42), (45)
    rho = 0.2          # (45), (46); needs 2 rho^2 >= r
    Q = [1, 1, 1, 1]   # diagonal of Q in (45), or a full 4 x 4 table
    law = "robust"     # or "literal": the paper as printed (zero start; it cannot move)
    g_margin = 2.0     # phi_G(0) fits Gamma of (m/2, J/2) of the guess: a cautious start
    leak_H = 1.0       # leakage [1/s] of phi_H to 0 and of phi_G to its start (default 1)
    [controller.model] # the controller's rough guess of the robots (never the truth)
    m_error = 0.5      # guess = 1.5 x the true mass
    J_error = -0.5     # guess = 0.5 x the true inertia

For robots with actuator limits (all off by default)::

    limits = "turtlebot3_burger" # the actuator limits the controller is designed for
    gradient_limit = "auto"     # bounded gradient f_b, f_max = max_speed (or a number [m^3])
    anti_windup = true          # back-calculation of the integral (24) ...
    anti_windup_rate = 5.0      # ... at this rate [1/s]
    saturation_aware = true     # the auxiliary system of Chen, Ge, Ren (2011)

Other membership functions and rule grids: ``[controller.fuzzy_h]`` / ``[controller.fuzzy_g]``
with ``sets = [{name, variable, kind, params}, ...]`` and ``groups = [{variables, sets}]``
(see :mod:`phalanx.model.fuzzy`); the H basis has the inputs (z_x, z_y, zdot_x, zdot_y, theta),
the G basis the input theta.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, field_validator, model_validator

from phalanx.config._common import (
    ControllerConfig,
    Flag,
    Gain,
    ModelGuess,
    NonNeg,
    Number,
    PositiveOrInf,
)

__all__ = ["AdaptiveFuzzyConfig", "FuzzyBasisSpec", "FuzzySetSpec", "RuleGridSpec",
           "check_gradient_limit", "check_limits", "check_saturation_settings",
           "design_limits", "finite_or_none", "resolve_gradient_limit"]


def check_limits(name: str) -> str:
    """A ``limits`` setting: ``none`` or a robot preset; ValueError (one line) otherwise."""
    from phalanx.model.robots import PRESETS

    if name != "none" and name not in PRESETS:
        raise ValueError(f"unknown robot preset: use 'none' or one of {', '.join(PRESETS)}")
    return name


def check_saturation_settings(limits: str, flags: dict[str, bool]) -> None:
    """Options that need the actuator limits (``flags``: name -> on) with ``limits`` none,
    or a preset without wheel limits: ValueError (one line) naming the fix."""
    from phalanx.model.robots import PRESETS

    on = [k for k, v in flags.items() if v]
    if not on:
        return
    p = PRESETS.get(limits)
    if p is None or not (p.wheel_radius and p.track and p.max_wheel_torque):
        what = "limits = 'none'" if p is None else f"preset {limits!r} has no wheel limits"
        raise ValueError(
            f"{' and '.join(k + ' = true' for k in on)} needs the actuator limits the "
            f"controller is designed for ({what}): set limits to a robot preset with wheels, "
            "e.g. limits = 'turtlebot3_burger'"
        )


def finite_or_none(x: float | None) -> float | None:
    """x, or None where it is None or inf (an option that is off)."""
    return None if x is None or not np.isfinite(x) else float(x)


def check_gradient_limit(value, limits: str) -> None:
    """``gradient_limit = "auto"`` needs ``limits``, a preset with a speed limit; ValueError
    (one line) otherwise."""
    from phalanx.model.robots import PRESETS

    p = PRESETS.get(limits)
    if value == "auto" and (p is None or not p.max_speed):
        what = "limits = 'none'" if p is None else f"preset {limits!r} has no speed limit"
        raise ValueError(
            f"gradient_limit = 'auto' takes the robot's speed from limits ({what}): set "
            "limits to a robot preset, e.g. limits = 'turtlebot3_burger', or give a number [m^3]"
        )


def resolve_gradient_limit(value, limits: str, speed_per_gradient: float = 1.0):
    """The gradient limit f_max [m^3] of a setting, or None (off: None or inf).

    ``"auto"``: the f_max at which the controller's target velocity of the look-ahead point,
    ``speed_per_gradient * f_b`` (1 for (28) and (31): z' = -f_b), reaches the speed limit
    of the ``limits`` preset: f_max = max_speed / speed_per_gradient.
    """
    from phalanx.model.robots import PRESETS

    if value == "auto":
        return float(PRESETS[limits].max_speed) / float(speed_per_gradient)
    return finite_or_none(value)


def design_limits(name: str, n: int, dtype):
    """The :class:`~phalanx.model.actuators.Actuators` of preset ``name`` for n robots (the
    controller's own copy of its limits), or None for ``none``."""
    from phalanx.model.actuators import preset_actuators
    from phalanx.model.robots import PRESETS

    return None if name == "none" else preset_actuators(PRESETS[name], n, dtype)


class FuzzySetSpec(BaseModel):
    """One membership function: ``name``, the input ``variable`` it reads, its ``kind`` and
    ``params`` (see :func:`phalanx.model.fuzzy.fuzzy_set`; positions in m, velocities in
    m/s, angles in rad)."""

    model_config = ConfigDict(extra="forbid")
    name: str
    variable: str
    kind: Literal["sigmoid", "gaussian", "gaussian_k", "bell", "triangle", "trapezoid"]
    params: list[Number]


class RuleGridSpec(BaseModel):
    """A grid of rules: every combination of one set per variable of ``variables``."""

    model_config = ConfigDict(extra="forbid")
    variables: list[str]
    sets: list[list[str]]


class FuzzyBasisSpec(BaseModel):
    """A rule base: its membership functions and rule grids (product inference)."""

    model_config = ConfigDict(extra="forbid")
    sets: list[FuzzySetSpec]
    groups: list[RuleGridSpec]
    normalize: Flag = True

    def check(self, variables: tuple[str, ...], key: str) -> None:
        """Check the names, kinds and parameter counts as :meth:`build` does, without making
        device arrays (validation starts no JAX backend). Raises ValueError (one line,
        naming ``key``, e.g. ``controller.fuzzy_g``)."""
        from phalanx.model.fuzzy import KINDS, FuzzyBasis, FuzzySet, RuleGrid

        sets = []
        for i, s in enumerate(self.sets):
            n_p = KINDS[s.kind]
            if n_p is not None and len(s.params) != n_p:
                raise ValueError(
                    f"{key}.sets[{i}].params has {len(s.params)} entries: kind {s.kind!r} "
                    f"takes {n_p}"
                )
            sets.append(FuzzySet(s.name, s.variable, s.kind, np.asarray(s.params, float)))
        try:
            FuzzyBasis(
                variables=variables, sets=tuple(sets),
                groups=tuple(
                    RuleGrid(tuple(g.variables), tuple(tuple(x) for x in g.sets))
                    for g in self.groups
                ),
                angles=("theta",) if "theta" in variables else (), normalize=self.normalize,
            )
        except ValueError as e:
            raise ValueError(f"{key}: {e}") from None

    @property
    def n_rules(self) -> int:
        """The number of rules (of every rule grid)."""
        return sum(int(np.prod([len(s) for s in g.sets])) for g in self.groups)

    def build(self, variables: tuple[str, ...]):
        """The :class:`phalanx.model.fuzzy.FuzzyBasis` of this spec.

        Parameters
        ----------
        variables : tuple of str
            The basis's input names in order (``H_VARIABLES`` or ``G_VARIABLES``).

        Returns
        -------
        FuzzyBasis
            Raises ValueError (one line) for an unknown set or variable name.
        """
        from phalanx.model.fuzzy import FuzzyBasis, RuleGrid, fuzzy_set

        return FuzzyBasis(
            variables=variables,
            sets=tuple(fuzzy_set(s.name, s.variable, s.kind, *s.params) for s in self.sets),
            groups=tuple(
                RuleGrid(tuple(g.variables), tuple(tuple(x) for x in g.sets)) for g in self.groups
            ),
            angles=("theta",) if "theta" in variables else (),
            normalize=self.normalize,
        )


class AdaptiveFuzzyConfig(ControllerConfig):
    """Controller (31) with (42)-(44); see :mod:`phalanx.controllers.adaptive_fuzzy`.

    k1, k2 [1/s, 1/s^2]: gains of (27); gamma1, gamma2: adaptation rates of (43), (44);
    r, rho: attenuation of (42), (45)-(46) (``2 rho^2 >= r``); Q: (4,) diagonal or (4, 4)
    weight of (45); D_H, D_G: radii of the projection balls of phi_H and of the scaled
    phi_G; eps: the det Ghat floor (default from the guess); pull [1/s]: return rate into
    the balls; law, g_margin, g_start, leak_H, leak_G [1/s], normalize_g_update, projection,
    g_scaling: see :func:`phalanx.controllers.adaptive_fuzzy.adaptive_fuzzy`; error_start:
    ``paper`` or ``zero`` (24); model: the guess of m, J; fuzzy_h, fuzzy_g: other rule bases.
    gradient_limit [m^3]: the bounded formation gradient (none: off; ``auto``: the speed
    limit of ``limits``, z' = -f_b); limits: the robot preset whose wheel and speed limits
    the controller is designed for (``none``); anti_windup,
    anti_windup_rate [1/s]: back-calculation of the integral (24); saturation_aware: the
    auxiliary system of Chen, Ge and Ren (2011). The last two need ``limits``.
    """

    kind: Literal["adaptive_fuzzy_hinf"]
    k1: Gain = 15.0
    k2: Gain = 4.0
    gamma1: NonNeg = 15.0
    gamma2: NonNeg = 15.0
    r: Gain = 0.05
    rho: Gain = 0.2
    Q: list[Number] | list[list[Number]] | None = None
    D_H: Gain = 20.0
    D_G: Gain | None = None
    eps: NonNeg | None = None
    pull: NonNeg = 10.0
    law: Literal["robust", "literal"] = "robust"
    g_margin: Gain = 2.0
    g_start: Literal["nominal", "zero"] | None = None
    leak_H: NonNeg | None = None
    leak_G: NonNeg | None = None
    normalize_g_update: Flag | None = None
    projection: Flag | None = None
    g_scaling: Flag | None = None
    error_start: Literal["paper", "zero"] = "paper"
    model: ModelGuess = ModelGuess(m_error=0.5, J_error=-0.5)
    fuzzy_h: FuzzyBasisSpec | None = None
    fuzzy_g: FuzzyBasisSpec | None = None
    gradient_limit: PositiveOrInf | Literal["auto"] | None = None
    limits: str = "none"
    anti_windup: Flag = False
    anti_windup_rate: Gain = 5.0
    saturation_aware: Flag = False


    @field_validator("limits")
    @classmethod
    def _limits(cls, v):
        return check_limits(v)

    def Q_matrix(self) -> np.ndarray:
        """Q of (45) as a (4, 4) array (the identity by default)."""
        if self.Q is None:
            return np.eye(4)
        q = np.asarray(self.Q, dtype=float)
        return np.diag(q) if q.ndim == 1 else q

    @field_validator("Q")
    @classmethod
    def _q_shape(cls, q):
        if q is None:
            return q
        rows = [len(row) for row in q if isinstance(row, list)]
        if not rows and len(q) != 4:
            raise ValueError(f"has {len(q)} entries: give the 4 diagonal entries or a 4 x 4 table")
        if rows and (len(q) != 4 or any(n != 4 for n in rows)):
            bad = next((i for i, n in enumerate(rows) if n != 4), None)
            where = f"row Q[{bad}] has {rows[bad]} entries" if bad is not None else (
                f"{len(q)} rows")
            raise ValueError(f"{where}: give a 4 x 4 table (4 rows of 4) or the 4 diagonal entries")
        return q

    @model_validator(mode="after")
    def _check(self):
        from phalanx.model.fuzzy import G_VARIABLES, H_VARIABLES
        from phalanx.model.riccati import solve_riccati

        try:
            solve_riccati(self.k1, self.k2, self.Q_matrix(), self.r, self.rho)
        except ValueError as e:  # one line naming the setting
            raise ValueError(f"controller: {e}") from None
        if self.fuzzy_h is not None:
            self.fuzzy_h.check(H_VARIABLES, "controller.fuzzy_h")
        if self.fuzzy_g is not None:
            self.fuzzy_g.check(G_VARIABLES, "controller.fuzzy_g")
        check_saturation_settings(self.limits, {"anti_windup": self.anti_windup,
                                                "saturation_aware": self.saturation_aware})
        check_gradient_limit(self.gradient_limit, self.limits)
        return self

    def build(self, *, m_true, J_true, L, n, dtype):
        from phalanx.controllers.adaptive_fuzzy import adaptive_fuzzy
        from phalanx.model.fuzzy import G_VARIABLES, H_VARIABLES

        m, J = self.model.values(m_true, J_true)
        return adaptive_fuzzy(
            m, J, L, n=n, k1=self.k1, k2=self.k2, gamma1=self.gamma1, gamma2=self.gamma2,
            Q=self.Q_matrix(), r=self.r, rho=self.rho, D_H=self.D_H, D_G=self.D_G, eps=self.eps,
            pull=self.pull, law=self.law, g_margin=self.g_margin, g_start=self.g_start,
            leak_H=self.leak_H, leak_G=self.leak_G, normalize_g_update=self.normalize_g_update,
            projection=self.projection, g_scaling=self.g_scaling, error_start=self.error_start,
            h_basis=self.fuzzy_h.build(H_VARIABLES) if self.fuzzy_h else None,
            g_basis=self.fuzzy_g.build(G_VARIABLES) if self.fuzzy_g else None,
            gradient_limit=resolve_gradient_limit(self.gradient_limit, self.limits),
            saturation=(design_limits(self.limits, n, dtype)
                        if (self.anti_windup or self.saturation_aware) else None),
            anti_windup_rate=self.anti_windup_rate if self.anti_windup else None,
            saturation_aware=self.saturation_aware,
            dtype=dtype,
        )
