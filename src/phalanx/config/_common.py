"""Building blocks shared by every controller's settings: the base class and value types.

:class:`ControllerConfig` is the public base of a ``[controller]`` table's schema, for the
built-in kinds (:mod:`phalanx.config.controllers`, :mod:`phalanx.config.adaptive`) and for
user kinds registered with :func:`phalanx.config.controllers.register_controller`.
:class:`ModelGuess` is the ``[controller.model]`` table: the controller's own guess of the
robots' mass and inertia, the m and J of the dynamics (8)-(9).
"""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

# Numbers and flags are strict: a number written as a string ("15"), or true/false where a
# number is expected, is refused rather than converted; an integer is a valid float.

Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
"""A finite number (an integer is accepted; strings and booleans are not)."""

Whole = Annotated[int, Field(strict=True)]
"""An integer (not a float such as 3.0, a string or a boolean)."""

Flag = Annotated[bool, Field(strict=True)]
"""``true`` or ``false`` (not a string or a number)."""

Gain = Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)]
"""A finite gain > 0."""

NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False, strict=True)]
"""A finite value >= 0."""

PositiveOrInf = Annotated[float, Field(gt=0, strict=True)]
"""A value > 0, ``inf`` allowed (a limit that is off)."""


class ModelGuess(BaseModel):
    """The controller's model of each robot: m [kg], J [kg m^2] given directly, or as relative
    errors of the truth (``m_error = -0.5``: half the true mass). Default: the truth (Example I).
    """

    model_config = ConfigDict(extra="forbid")
    m: Gain | None = None
    J: Gain | None = None
    m_error: Annotated[float, Field(gt=-1, allow_inf_nan=False, strict=True)] = 0.0
    J_error: Annotated[float, Field(gt=-1, allow_inf_nan=False, strict=True)] = 0.0

    def values(self, m_true: np.ndarray, J_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The guessed (m, J) of every robot.

        Parameters
        ----------
        m_true, J_true : ndarray, shape (N,)
            The robots' true mass [kg] and inertia [kg m^2].

        Returns
        -------
        m, J : ndarray, shape (N,)
            ``m`` (or ``m_true (1 + m_error)``) [kg] and ``J`` (or ``J_true (1 + J_error)``)
            [kg m^2].
        """
        n = m_true.shape[0]
        m = np.full(n, self.m) if self.m is not None else np.asarray(m_true) * (1 + self.m_error)
        J = np.full(n, self.J) if self.J is not None else np.asarray(J_true) * (1 + self.J_error)
        return m, J


class ControllerConfig(BaseModel):
    """Base of a ``[controller]`` table's schema: one subclass per controller kind.

    A subclass declares ``kind: Literal["its_name"]``, its settings as pydantic fields
    (unknown keys are rejected: keep ``extra="forbid"``) and :meth:`build`.
    """

    model_config = ConfigDict(extra="forbid")

    def build(self, *, m_true: np.ndarray, J_true: np.ndarray, L: np.ndarray, n: int,
              dtype: Any):
        """The controller of these settings for a swarm of ``n`` robots.

        Parameters
        ----------
        m_true, J_true : ndarray, shape (N,)
            The robots' true mass [kg] and inertia [kg m^2]. Use them only to derive the
            controller's own model (e.g. ``self.model.values(m_true, J_true)`` of a
            :class:`ModelGuess`); a controller must not hold the plant.
        L : ndarray, shape (N,)
            Look-ahead distances [m], eq. (10).
        n : int
            Number of robots N.
        dtype : numpy or JAX dtype
            The run's float type (float64 or float32): make the controller's arrays of it.

        Returns
        -------
        controller
            A pytree with ``init`` and ``step`` (:class:`phalanx.controllers.base.Controller`).
        """
        raise NotImplementedError(f"{type(self).__name__} defines no build method")
