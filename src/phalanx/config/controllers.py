"""Controller settings in scenario files: one pydantic model per controller kind.

``[controller] kind = "..."`` picks the model; the rest of the table is validated
against it (unknown keys rejected). Each model's ``build`` receives the true robot
parameters only to derive the controller's *model guess* (``model`` table); the
controller it returns holds the guess, never the plant.

To add a controller: write a config class with ``kind: Literal["name"]`` and a
``build`` method, and add it to :data:`CONFIGS`.
"""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from phalanx.arrays import const
from phalanx.errors import ScenarioError, pydantic_one_line

Gain = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class ModelGuess(BaseModel):
    """The controller's model of each robot: m [kg], J [kg m^2] given directly, or as relative
    errors of the truth (``m_error = -0.5``: half the true mass). Default: the truth (Example I)."""

    model_config = ConfigDict(extra="forbid")
    m: Gain | None = None
    J: Gain | None = None
    m_error: Annotated[float, Field(gt=-1, allow_inf_nan=False)] = 0.0
    J_error: Annotated[float, Field(gt=-1, allow_inf_nan=False)] = 0.0

    def values(self, m_true: np.ndarray, J_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = m_true.shape[0]
        m = np.full(n, self.m) if self.m is not None else np.asarray(m_true) * (1 + self.m_error)
        J = np.full(n, self.J) if self.J is not None else np.asarray(J_true) * (1 + self.J_error)
        return m, J


class ControllerConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")


class FeedbackLinearizationConfig(ControllerConfig):
    """Feedback linearization (28). k1, k2: gains of (27); error_start: ``paper`` (e(0) = z(0),
    the centroid is driven to the origin) or ``zero`` (e(0) = 0, the centroid stays)."""

    kind: Literal["feedback_linearization"]
    k1: Gain = 15.0
    k2: Gain = 4.0
    error_start: Literal["paper", "zero"] = "paper"
    model: ModelGuess = ModelGuess()

    def build(self, *, m_true, J_true, L, n, dtype):
        from phalanx.controllers.feedback_linearization import FeedbackLinearization

        m, J = self.model.values(m_true, J_true)
        return FeedbackLinearization(
            k1=const(self.k1, dtype), k2=const(self.k2, dtype),
            m_model=const(m, dtype), J_model=const(J, dtype),
            L=const(L, dtype), error_start=self.error_start,
        )


PositiveOrInf = Annotated[float, Field(gt=0)]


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
    k_i: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 25.0
    b: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = 0.5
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
        from phalanx.model.robots import PRESETS
        from phalanx.controllers.kinematic import KinematicLookahead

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
    then D T^T = M_hat of (15)) or the identity (``"none"``). Passive for any positive model."""

    kind: Literal["pd_gradient"]
    kp: Gain = 15.0
    kd: Gain = 15.0
    scaling: Literal["model", "none"] = "model"
    model: ModelGuess = ModelGuess()

    def build(self, *, m_true, J_true, L, n, dtype):
        from phalanx.controllers.pd_gradient import PDGradient

        m, J = self.model.values(m_true, J_true)
        return PDGradient(
            k_p=const(self.kp, dtype), k_d=const(self.kd, dtype),
            m_model=const(m, dtype), J_model=const(J, dtype),
            L=const(L, dtype), scaling=self.scaling,
        )


class FuzzySMCConfig(ControllerConfig):
    """Adaptive fuzzy sliding-mode baseline after reference [34] (our reconstruction,
    :mod:`phalanx.controllers.fuzzy_smc`): s = z' + lam f; u = M_hat(theta) (-Theta^T xi(X)
    - k_s s - eta s / max(|s|, phi)); Theta' = gamma (xi s^T - sigma Theta); xi: 8N rules
    over the swarm's 4N states (two sets per variable)."""

    kind: Literal["fuzzy_smc"]
    lam: Gain = 1.0
    k_s: Gain = 15.0
    eta: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.5
    phi: Gain = 0.05
    gamma: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 15.0
    sigma: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.01
    position_slope: Gain = 3.0
    velocity_slope: Gain = 10.0
    model: ModelGuess = ModelGuess()

    def build(self, *, m_true, J_true, L, n, dtype):
        from phalanx.controllers.fuzzy_smc import FuzzySMC

        m, J = self.model.values(m_true, J_true)

        def a(x):
            return const(x, dtype)

        return FuzzySMC(
            lam=a(self.lam), k_s=a(self.k_s), eta=a(self.eta), phi=a(self.phi),
            gamma=a(self.gamma), sigma=a(self.sigma), position_slope=a(self.position_slope),
            velocity_slope=a(self.velocity_slope), m_model=a(m), J_model=a(J), L=a(L),
        )


CONFIGS: dict[str, type[ControllerConfig]] = {
    "feedback_linearization": FeedbackLinearizationConfig,
    "kinematic": KinematicConfig,
    "pd_gradient": PDGradientConfig,
    "fuzzy_smc": FuzzySMCConfig,
}
ALIASES = {"fl": "feedback_linearization"}


def parse_controller(data: dict) -> ControllerConfig:
    """Validate a ``[controller]`` table; raises ScenarioError with one line."""
    if not isinstance(data, dict):
        raise ScenarioError(f"controller = {data!r}: must be a table with a 'kind' key")
    data = dict(data)
    kind = ALIASES.get(data.get("kind", "feedback_linearization"), data.get("kind", "feedback_linearization"))
    data["kind"] = kind
    if kind not in CONFIGS:
        raise ScenarioError(
            f"controller.kind = {kind!r}: unknown controller: use one of {', '.join(sorted(CONFIGS))}"
        )
    try:
        return CONFIGS[kind].model_validate(data)
    except ValidationError as e:
        raise ScenarioError(pydantic_one_line(e, loc_prefix="controller")) from None


from phalanx.config.adaptive import AdaptiveFuzzyConfig  # after CONFIGS: it imports from here

CONFIGS["adaptive_fuzzy_hinf"] = AdaptiveFuzzyConfig
ALIASES["adaptive"] = "adaptive_fuzzy_hinf"
