"""Feedback linearization with a model of the dynamics, eq. (28) (Example I).

    u_i = G_i^{-1}(theta_i) (H_i - f'_i - k1 e'_i - k2 e_i)                       (28)

with the formation error (24)-(25)

    e_i = z_i - z_ref_i + int_0^t f_i dt,    e'_i = z'_i + f_i,

so that ``e'' + k1 e' + k2 e = 0`` (27) when the model is exact. ``z_ref = 0`` is the
paper's start e(0) = z(0) (the formation's centroid is driven to the origin);
``z_ref = z(0)`` gives e(0) = 0 and keeps the centroid where it began.

``G`` is the corrected input matrix (13) built from the controller's *model*
``m_model``, ``J_model``; with the true values this is Example I, with wrong values it is
the "same wrong m and J" baseline.

Options for robots with actuator limits (:mod:`phalanx.controllers.limits`; off by default,
then the law is (28) exactly):

- ``gradient_limit`` f_max [m^3]: f and f' replaced by the bounded f_b, f_b' everywhere in
  (24)-(28) (e' = z' + f_b, I' = f_b): the target velocity z' = -f_b is at most f_max.
- ``saturation`` (the controller's copy of the actuator limits it is designed for) with
  ``anti_windup_rate`` k_aw [1/s]: back-calculation of the integral (24),
  I' = f - (k_aw / k2) G Delta u, Delta u = sat(u) - u of the controller's own actuator
  model at the measured speeds.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from phalanx.controllers.base import Signals
from phalanx.controllers.limits import (
    acceleration_error,
    bounded_gradient,
    integral_rate,
    saturation_error,
)
from phalanx.model.actuators import Actuators
from phalanx.model.lookahead import h_term, input_matrix_inverse
from phalanx.model.sensing import Measurement

ERROR_STARTS = ("paper", "zero")


class ErrorState(NamedTuple):
    """integral: (N, 2) int_0^t f dt; z_ref: (N, 2) subtracted from z in e, eq. (24)."""

    integral: Array
    z_ref: Array


def init_error_state(meas: Measurement, error_start: str) -> ErrorState:
    """The error state at t = 0, eq. (24).

    Parameters
    ----------
    meas : Measurement
        The first measurement; ``meas.z`` is (N, 2) [m].
    error_start : {"paper", "zero"}
        ``"paper"``: z_ref = 0, so e(0) = z(0); ``"zero"``: z_ref = z(0), so e(0) = 0.

    Returns
    -------
    ErrorState
        integral = 0 (N, 2) [m^3 s] and z_ref (N, 2) [m].
    """
    z_ref = jnp.zeros_like(meas.z) if error_start == "paper" else meas.z
    return ErrorState(jnp.zeros_like(meas.z), z_ref)


def formation_error(es: ErrorState, meas: Measurement, signals: Signals) -> tuple[Array, Array]:
    """The formation error and its rate, eqs (24)-(25).

    Parameters
    ----------
    es : ErrorState
        integral (N, 2) of f and z_ref (N, 2).
    meas : Measurement
        z, zdot (N, 2) [m, m/s].
    signals : Signals
        f (N, 2).

    Returns
    -------
    e, edot : Array, shape (N, 2)
        e = z - z_ref + int f dt and e' = z' + f.
    """
    e = meas.z - es.z_ref + es.integral
    edot = meas.zdot + signals.f
    return e, edot


@dataclasses.dataclass(frozen=True)
class FeedbackLinearization:
    """Controller (28).

    k1 [1/s], k2 [1/s^2]: gains of (27); m_model [kg], J_model [kg m^2], L [m]: (N,) the
    controller's model. Static: error_start (``"paper"`` or ``"zero"``, see
    :func:`init_error_state`). Options (None: off, see the module docstring):
    gradient_limit [m^3] (N,); saturation, the actuator limits the controller is designed
    for (:class:`~phalanx.model.actuators.Actuators`, (N,) fields), and anti_windup_rate
    [1/s]: with both, the back-calculation of (24). State: :class:`ErrorState`; aux: e,
    edot, integral (N, 2), and du (N, 2) (Delta u [N, N m]) with the anti-windup.
    """

    k1: Array
    k2: Array
    m_model: Array
    J_model: Array
    L: Array
    error_start: str = "paper"
    gradient_limit: Array | None = None
    saturation: Actuators | None = None
    anti_windup_rate: Array | None = None

    def init(self, meas: Measurement, signals: Signals) -> ErrorState:
        """See :meth:`phalanx.controllers.base.Controller.init`."""
        return init_error_state(meas, self.error_start)

    def step(self, t, state: ErrorState, meas: Measurement, signals: Signals, applied=None):
        """u of (28); see :meth:`phalanx.controllers.base.Controller.step`.

        applied: None, or a function u -> the command that will reach the actuators (the
        safety filter's output); with the anti-windup, Delta u = sat(applied(u)) - u.
        """
        signals = bounded_gradient(signals, self.gradient_limit)
        e, edot = formation_error(state, meas, signals)
        v = -signals.fdot - self.k1 * edot - self.k2 * e

        def one(theta, omega, qdot, vi, m, J, L):
            H = h_term(theta, omega, qdot)
            return input_matrix_inverse(theta, m, J, L) @ (H + vi)

        u = jax.vmap(one)(meas.theta, meas.omega, meas.zdot, v, self.m_model, self.J_model, self.L)
        aux = {"e": e, "edot": edot, "integral": state.integral}
        rate = signals.f
        if self.saturation is not None and self.anti_windup_rate is not None:
            ua = u if applied is None else applied(u)
            du = ua - u + saturation_error(ua, self.saturation, meas)
            da = acceleration_error(du, meas.theta, self.m_model, self.J_model, self.L)
            rate = integral_rate(signals.f, da, self.k2, self.anti_windup_rate, e)
            aux["du"] = du
        dstate = ErrorState(integral=rate, z_ref=jnp.zeros_like(state.z_ref))
        return u, dstate, aux


jax.tree_util.register_dataclass(
    FeedbackLinearization,
    data_fields=["k1", "k2", "m_model", "J_model", "L", "gradient_limit", "saturation",
                 "anti_windup_rate"],
    meta_fields=["error_start"],
)
