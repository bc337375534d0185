"""Controller settings in scenario files: one pydantic model per controller kind, and the registry.

``[controller] kind = "..."`` picks the model; the rest of the table is validated
against it (unknown keys rejected, errors in one line naming the key). Each model's
``build`` receives the true robot parameters only to derive the controller's *model
guess* (``model`` table); the controller it returns holds the guess, never the plant.

Built-in kinds: ``feedback_linearization`` (alias ``fl``, eq. (28), Example I),
``adaptive_fuzzy_hinf`` (alias ``adaptive``, (31) with (42)-(44), Examples II-III,
:mod:`phalanx.config.adaptive`) and the baselines ``kinematic``, ``pd_gradient`` and
``fuzzy_smc``.

Other kinds plug in without editing phalanx, in two ways:

- from Python, :func:`register_controller` with a subclass of :class:`ControllerConfig`
  that declares ``kind: Literal["my_kind"]`` and ``build``;
- from an installed package, an entry point of the group ``phalanx.controllers``
  (:data:`ENTRY_POINT_GROUP`) named after the kind, whose object is such a class.
  Entry points are read only when a scenario names a kind that is neither built in nor
  registered, so runs of the built-in kinds never scan the installed packages.

See ``docs/custom_controller.md`` for a worked example.
"""

from __future__ import annotations

import typing
from collections.abc import Mapping
from types import MappingProxyType
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, ValidationError, field_validator, model_validator

from phalanx.arrays import const
from phalanx.config._common import (
    ControllerConfig,
    Flag,
    Gain,
    ModelGuess,
    NonNeg,
    PositiveOrInf,
)
from phalanx.config.adaptive import (
    AdaptiveFuzzyConfig,
    check_gradient_limit,
    check_limits,
    check_saturation_settings,
    design_limits,
    resolve_gradient_limit,
)
from phalanx.errors import ScenarioError, pydantic_one_line

GradientLimit = PositiveOrInf | Literal["auto"] | None
"""A gradient limit f_max [m^3] (inf: off), ``"auto"`` (from the ``limits`` preset) or None."""

__all__ = [
    "ALIASES",
    "BUILTIN_CONFIGS",
    "CONFIGS",
    "ENTRY_POINT_GROUP",
    "AdaptiveFuzzyConfig",
    "ControllerConfig",
    "FeedbackLinearizationConfig",
    "FuzzySMCConfig",
    "Gain",
    "KinematicConfig",
    "ModelGuess",
    "NonNeg",
    "PDGradientConfig",
    "PositiveOrInf",
    "config_class",
    "controller_kinds",
    "parse_controller",
    "register_controller",
    "unregister_controller",
]


class FeedbackLinearizationConfig(ControllerConfig):
    """Feedback linearization (28). k1, k2: gains of (27); error_start: ``paper`` (e(0) = z(0),
    the centroid is driven to the origin) or ``zero`` (e(0) = 0, the centroid stays).

    For robots with actuator limits (off by default): limits, the robot preset whose wheel
    and speed limits the controller is designed for; gradient_limit [m^3], the bounded
    formation gradient f_b (:mod:`phalanx.controllers.limits`; ``auto``: f_max = the
    preset's max_speed, the bound of the target velocity z' = -f_b); anti_windup with
    anti_windup_rate [1/s], back-calculation of the integral (24) (needs ``limits``)."""

    kind: Literal["feedback_linearization"]
    k1: Gain = 15.0
    k2: Gain = 4.0
    error_start: Literal["paper", "zero"] = "paper"
    model: ModelGuess = ModelGuess()
    gradient_limit: GradientLimit = None
    limits: str = "none"
    anti_windup: Flag = False
    anti_windup_rate: Gain = 5.0

    @field_validator("limits")
    @classmethod
    def _limits(cls, v):
        return check_limits(v)

    @model_validator(mode="after")
    def _needs_limits(self):
        check_saturation_settings(self.limits, {"anti_windup": self.anti_windup})
        check_gradient_limit(self.gradient_limit, self.limits)
        return self

    def build(self, *, m_true, J_true, L, n, dtype):
        from phalanx.controllers.feedback_linearization import FeedbackLinearization

        m, J = self.model.values(m_true, J_true)
        return FeedbackLinearization(
            k1=const(self.k1, dtype), k2=const(self.k2, dtype),
            m_model=const(m, dtype), J_model=const(J, dtype),
            L=const(L, dtype), error_start=self.error_start,
            gradient_limit=_gradient_limit(self.gradient_limit, self.limits, 1.0, n, dtype),
            saturation=design_limits(self.limits, n, dtype) if self.anti_windup else None,
            anti_windup_rate=const(self.anti_windup_rate, dtype) if self.anti_windup else None,
        )


class KinematicConfig(ControllerConfig):
    """Kinematic look-ahead baseline (:mod:`phalanx.controllers.kinematic`): z'_ref = -k_f f,
    (v_ref, w_ref) from (18), one-factor scaling into the velocity limits, PI velocity loop
    F = m_hat (k_v (b v_ref - v) + k_i I_v), tau = J_hat (k_w (b w_ref - w) + k_i I_w),
    I' = (v_ref - v, w_ref - w); b = 0.5 cancels the PI zero (no overshoot).

    limits: a robot preset whose max_speed, max_turn_rate, wheel geometry and
    max_wheel_speed bound the commands (``none``: unlimited); max_speed [m/s],
    max_turn_rate [rad/s], max_wheel_speed [rad/s] override single limits."""

    kind: Literal["kinematic"]
    k_f: Gain = 1.0
    k_v: Gain = 10.0
    k_w: Gain = 10.0
    k_i: NonNeg = 25.0
    b: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False, strict=True)] = 0.5
    integral_limit: PositiveOrInf = 1.0
    limits: str = "none"
    max_speed: PositiveOrInf | None = None
    max_turn_rate: PositiveOrInf | None = None
    max_wheel_speed: PositiveOrInf | None = None
    model: ModelGuess = ModelGuess()

    @field_validator("limits")
    @classmethod
    def _limits(cls, v):
        from phalanx.model.robots import PRESETS

        if v != "none" and v not in PRESETS:
            raise ValueError(f"unknown robot preset: use 'none' or one of {', '.join(PRESETS)}")
        return v

    def build(self, *, m_true, J_true, L, n, dtype):
        from phalanx.controllers.kinematic import KinematicLookahead
        from phalanx.model.robots import PRESETS

        p = PRESETS.get(self.limits)

        def pick(own, preset_value):
            v = own if own is not None else preset_value
            return np.inf if v is None else float(v)

        vmax = pick(self.max_speed, p.max_speed if p else None)
        wmax = pick(self.max_turn_rate, p.max_turn_rate if p else None)
        wheel_max = pick(self.max_wheel_speed, p.max_wheel_speed if p else None)
        R = p.wheel_radius if p and p.wheel_radius else 0.0
        W = p.track if p and p.track else 0.0
        m, J = self.model.values(m_true, J_true)

        def a(x):
            return const(np.broadcast_to(np.asarray(x, float), (n,)), dtype)

        return KinematicLookahead(
            k_f=const(self.k_f, dtype), k_v=const(self.k_v, dtype),
            k_w=const(self.k_w, dtype), k_i=const(self.k_i, dtype),
            b=const(self.b, dtype),
            integral_limit=const(self.integral_limit, dtype),
            m_model=a(m), J_model=a(J), L=a(L), max_speed=a(vmax), max_turn_rate=a(wmax),
            max_wheel_speed=a(wheel_max), wheel_radius=a(R), track=a(W),
        )


class PDGradientConfig(ControllerConfig):
    """PD-plus-gradient baseline (:mod:`phalanx.controllers.pd_gradient`):
    u = D T(theta)^T (-k_p f - k_d z'), D = diag(m_hat, J_hat / L^2) (``scaling = "model"``,
    then D T^T = M_hat of (15)) or the identity (``"none"``). Passive for any positive model.
    gradient_limit [m^3]: the bounded formation gradient f_b (off by default; ``auto``:
    f_max = (kd / kp) max_speed of the ``limits`` preset, so that the terminal velocity
    (kp / kd) f_b stays below the speed limit)."""

    kind: Literal["pd_gradient"]
    kp: Gain = 15.0
    kd: Gain = 15.0
    scaling: Literal["model", "none"] = "model"
    model: ModelGuess = ModelGuess()
    gradient_limit: GradientLimit = None
    limits: str = "none"

    @field_validator("limits")
    @classmethod
    def _limits(cls, v):
        return check_limits(v)

    @model_validator(mode="after")
    def _needs_limits(self):
        check_gradient_limit(self.gradient_limit, self.limits)
        return self

    def build(self, *, m_true, J_true, L, n, dtype):
        from phalanx.controllers.pd_gradient import PDGradient

        m, J = self.model.values(m_true, J_true)
        return PDGradient(
            k_p=const(self.kp, dtype), k_d=const(self.kd, dtype),
            m_model=const(m, dtype), J_model=const(J, dtype),
            L=const(L, dtype), scaling=self.scaling,
            gradient_limit=_gradient_limit(self.gradient_limit, self.limits,
                                           self.kp / self.kd, n, dtype),
        )


class FuzzySMCConfig(ControllerConfig):
    """Adaptive fuzzy sliding-mode baseline after reference [34] (our reconstruction,
    :mod:`phalanx.controllers.fuzzy_smc`): s = z' + lam f; u = M_hat(theta) (-Theta^T xi(X)
    - k_s s - eta s / max(|s|, phi)); Theta' = gamma (xi s^T - sigma Theta); xi: 8N rules
    over the swarm's 4N states (two sets per variable). gradient_limit [m^3]: the bounded
    formation gradient f_b in s (off by default; ``auto``: f_max = max_speed / lam of the
    ``limits`` preset: z' = -lam f_b on the sliding surface)."""

    kind: Literal["fuzzy_smc"]
    lam: Gain = 1.0
    k_s: Gain = 15.0
    eta: NonNeg = 0.5
    phi: Gain = 0.05
    gamma: NonNeg = 15.0
    sigma: NonNeg = 0.01
    position_slope: Gain = 3.0
    velocity_slope: Gain = 10.0
    model: ModelGuess = ModelGuess()
    gradient_limit: GradientLimit = None
    limits: str = "none"

    @field_validator("limits")
    @classmethod
    def _limits(cls, v):
        return check_limits(v)

    @model_validator(mode="after")
    def _needs_limits(self):
        check_gradient_limit(self.gradient_limit, self.limits)
        return self

    def build(self, *, m_true, J_true, L, n, dtype):
        from phalanx.controllers.fuzzy_smc import FuzzySMC

        m, J = self.model.values(m_true, J_true)

        def a(x):
            return const(x, dtype)

        return FuzzySMC(
            lam=a(self.lam), k_s=a(self.k_s), eta=a(self.eta), phi=a(self.phi),
            gamma=a(self.gamma), sigma=a(self.sigma), position_slope=a(self.position_slope),
            velocity_slope=a(self.velocity_slope), m_model=a(m), J_model=a(J), L=a(L),
            gradient_limit=_gradient_limit(self.gradient_limit, self.limits, self.lam, n,
                                           dtype),
        )


def _gradient_limit(value, limits: str, speed_per_gradient: float, n: int, dtype):
    """(N,) gradient limits [m^3] of a setting, or None where it is off (None or inf); see
    :func:`phalanx.config.adaptive.resolve_gradient_limit`."""
    v = resolve_gradient_limit(value, limits, speed_per_gradient)
    return None if v is None else const(np.full(n, v), dtype)


# --- The registry ---------------------------------------------------------------------

ENTRY_POINT_GROUP = "phalanx.controllers"

BUILTIN_CONFIGS: Mapping[str, type[ControllerConfig]] = MappingProxyType({
    "feedback_linearization": FeedbackLinearizationConfig,
    "adaptive_fuzzy_hinf": AdaptiveFuzzyConfig,
    "kinematic": KinematicConfig,
    "pd_gradient": PDGradientConfig,
    "fuzzy_smc": FuzzySMCConfig,
})

CONFIGS: dict[str, type[ControllerConfig]] = dict(BUILTIN_CONFIGS)
"""Every kind a scenario can name now: built in, registered, or loaded from an entry point."""

ALIASES: Mapping[str, str] = MappingProxyType(
    {"fl": "feedback_linearization", "adaptive": "adaptive_fuzzy_hinf"}
)

_SOURCES: dict[str, str] = {}  # kind -> where a kind that is not built in came from
DEFAULT_KIND = "feedback_linearization"


def config_kind(cls) -> str:
    """The kind a config class declares: the one value of its ``kind: Literal[...]`` field.

    Parameters
    ----------
    cls : type
        A subclass of :class:`ControllerConfig`.

    Returns
    -------
    str
        The kind. Raises TypeError (one line) when ``cls`` is no such class, has no
        ``kind`` field of one string literal, allows unknown keys or has no ``build``.
    """
    name = getattr(cls, "__name__", repr(cls))
    if not (isinstance(cls, type) and issubclass(cls, ControllerConfig)):
        raise TypeError(
            f"{name} is not a controller config: subclass "
            "phalanx.config.controllers.ControllerConfig"
        )
    field = cls.model_fields.get("kind")
    args = typing.get_args(field.annotation) if field is not None else ()
    if (field is None or typing.get_origin(field.annotation) is not Literal or len(args) != 1
            or not isinstance(args[0], str) or not args[0]):
        raise TypeError(f"{name} needs one kind: declare the field kind: Literal['my_kind']")
    if cls.model_config.get("extra") != "forbid":
        raise TypeError(
            f"{name} allows unknown keys (extra={cls.model_config.get('extra')!r}): keep "
            "extra='forbid' so that misspelt settings are rejected"
        )
    if cls.build is ControllerConfig.build:
        raise TypeError(
            f"{name} has no build method: add build(self, *, m_true, J_true, L, n, dtype)"
        )
    return args[0]


def register_controller(cls: type[ControllerConfig], *, replace: bool = False):
    """Make ``[controller] kind = "<its kind>"`` run the controller of ``cls``.

    Usable as a class decorator. The kind's table is then validated like a built-in one
    (unknown keys rejected, one-line errors naming the key).

    Parameters
    ----------
    cls : type
        A subclass of :class:`ControllerConfig` with ``kind: Literal["my_kind"]`` and
        ``build(self, *, m_true, J_true, L, n, dtype)``.
    replace : bool
        Allow replacing a kind that exists (built in or registered); without it that is an
        error.

    Returns
    -------
    type
        ``cls`` itself. Raises TypeError for a class that is no controller config (see
        :func:`config_kind`) and ValueError for a kind that exists (or is an alias) unless
        ``replace``.
    """
    kind = config_kind(cls)
    if kind in ALIASES:
        raise ValueError(
            f"kind {kind!r} is an alias of {ALIASES[kind]!r}: give the controller another kind"
        )
    if kind in CONFIGS and CONFIGS[kind] is not cls and not replace:
        where = "built in" if kind in BUILTIN_CONFIGS and kind not in _SOURCES else _SOURCES[kind]
        raise ValueError(
            f"controller kind {kind!r} exists ({where}, {CONFIGS[kind].__name__}): pick another "
            "kind or pass replace=True"
        )
    CONFIGS[kind] = cls
    _SOURCES[kind] = f"registered, {cls.__module__}.{cls.__qualname__}"
    return cls


def unregister_controller(kind: str) -> None:
    """Undo :func:`register_controller` (or an entry point's load) of ``kind``.

    A built-in kind that was replaced gets its built-in class back. Raises ValueError for a
    kind that is built in and not replaced, or unknown.
    """
    if kind not in _SOURCES:
        what = "built in" if kind in BUILTIN_CONFIGS else "not registered"
        raise ValueError(
            f"controller kind {kind!r} is {what}: only registered kinds can be removed"
        )
    del _SOURCES[kind]
    if kind in BUILTIN_CONFIGS:
        CONFIGS[kind] = BUILTIN_CONFIGS[kind]
    else:
        del CONFIGS[kind]


def controller_kinds() -> dict[str, str]:
    """Every kind a scenario can name now, and where it comes from.

    Returns
    -------
    dict
        kind -> ``"built in"``, ``"registered, <module.Class>"`` or ``"entry point ..."``.
        Kinds of entry points not yet loaded are not listed (that would scan the installed
        packages).
    """
    return {k: _SOURCES.get(k, "built in") for k in CONFIGS}


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    line = text[0] if text else ""
    line = line if len(line) <= 120 else line[:117] + "..."
    return f"{type(e).__name__}: {line}" if line else type(e).__name__


def _installed(kind: str) -> tuple[type[ControllerConfig] | None, list[str]]:
    """The config class of ``kind`` from the entry points of ENTRY_POINT_GROUP (loaded and
    registered), or None with the names of the kinds installed."""
    import importlib.metadata

    try:
        eps = list(importlib.metadata.entry_points(group=ENTRY_POINT_GROUP))
    except Exception as e:  # unreadable metadata of some installed package
        raise ScenarioError(
            f"controller.kind = {kind!r}: the installed packages' entry points of group "
            f"{ENTRY_POINT_GROUP!r} cannot be read ({_first_line(e)}): repair the environment"
        ) from None
    matches = [ep for ep in eps if ep.name == kind]
    if not matches:
        return None, sorted({ep.name for ep in eps})

    def package(ep) -> str:
        dist = getattr(ep, "dist", None)
        return getattr(dist, "name", None) or "an unknown package"

    if len({(package(ep), ep.value) for ep in matches}) > 1:
        owners = ", ".join(sorted(f"'{package(ep)}' ({ep.value})" for ep in matches))
        raise ScenarioError(
            f"controller.kind = {kind!r}: installed by several packages ({owners}): "
            "uninstall all but one"
        )
    ep = matches[0]
    where = f"entry point '{ep.name} = {ep.value}' of package '{package(ep)}'"
    try:
        cls = ep.load()
    except Exception as e:  # anything a third-party import can raise
        raise ScenarioError(
            f"controller.kind = {kind!r}: {where} cannot be loaded ({_first_line(e)}): "
            "fix or reinstall that package"
        ) from None
    try:
        declared = config_kind(cls)
    except TypeError as e:
        raise ScenarioError(f"controller.kind = {kind!r}: {where}: {e}") from None
    if declared != kind:
        raise ScenarioError(
            f"controller.kind = {kind!r}: {where} loads a config of kind {declared!r}: "
            "name the entry point after the kind its class declares"
        )
    CONFIGS[kind] = cls
    _SOURCES[kind] = f"{where}"
    return cls, []


def config_class(kind: str) -> type[ControllerConfig]:
    """The config class of a kind (or alias): built in, registered, or from an entry point.

    Parameters
    ----------
    kind : str
        A ``[controller] kind``.

    Returns
    -------
    type
        Its :class:`ControllerConfig` subclass. Raises ScenarioError (one line) for an
        unknown kind, listing the kinds there are, and for a broken entry point, naming it
        and its package.
    """
    if not isinstance(kind, str):
        raise ScenarioError(f"controller.kind = {kind!r}: must be a string, e.g. {DEFAULT_KIND!r}")
    kind = ALIASES.get(kind, kind)
    if kind in CONFIGS:
        return CONFIGS[kind]
    cls, installed = _installed(kind)
    if cls is not None:
        return cls
    groups = [", ".join(sorted(BUILTIN_CONFIGS)) + " (built in)"]
    registered = sorted(k for k in CONFIGS if k in _SOURCES and k not in BUILTIN_CONFIGS)
    if registered:
        groups.append(", ".join(registered) + " (registered)")
    if installed:
        groups.append(", ".join(installed) + " (installed)")
    raise ScenarioError(
        f"controller.kind = {kind!r}: unknown controller: use one of {'; '.join(groups)}, or "
        "register it (phalanx.config.controllers.register_controller)"
    )


def parse_controller(data: dict) -> ControllerConfig:
    """Validate a ``[controller]`` table.

    Parameters
    ----------
    data : dict
        The table; ``kind`` defaults to ``"feedback_linearization"``, aliases are resolved.

    Returns
    -------
    ControllerConfig
        The validated settings of its kind. Raises ScenarioError with one line.
    """
    if not isinstance(data, dict):
        raise ScenarioError(f"controller = {data!r}: must be a table with a 'kind' key")
    data = dict(data)
    cls = config_class(data.get("kind", DEFAULT_KIND))
    data["kind"] = config_kind(cls)
    try:
        return cls.model_validate(data)
    except ValidationError as e:
        raise ScenarioError(pydantic_one_line(e, loc_prefix="controller")) from None
