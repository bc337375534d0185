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

import jax.numpy as jnp
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..errors import ScenarioError, pydantic_one_line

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
        from .feedback_linearization import FeedbackLinearization

        m, J = self.model.values(m_true, J_true)
        return FeedbackLinearization(
            k1=jnp.asarray(self.k1, dtype), k2=jnp.asarray(self.k2, dtype),
            m_model=jnp.asarray(m, dtype), J_model=jnp.asarray(J, dtype),
            L=jnp.asarray(L, dtype), error_start=self.error_start,
        )


CONFIGS: dict[str, type[ControllerConfig]] = {
    "feedback_linearization": FeedbackLinearizationConfig,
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
