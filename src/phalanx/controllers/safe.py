"""A controller followed by the safety filter of :mod:`phalanx.model.safety`.

:class:`SafeController` wraps any controller. Dynamic form: the inner controller's command
(F, tau) goes through :meth:`~phalanx.model.safety.CBFFilter.filter_input`. Sampled form:
the same, through :meth:`~phalanx.model.safety.CBFFilter.filter_held` with the control
period dt. Kinematic form (the :class:`~phalanx.controllers.kinematic.KinematicLookahead`
baseline only): its look-ahead velocity command z'_ref = -k_f f is filtered by
:meth:`~phalanx.model.safety.CBFFilter.filter_velocity` and handed to it as the gradient f =
-z'_safe / k_f (the baseline reads nothing else of f).

State: :class:`SafeState` ``(inner, infeasible)``, ``infeasible`` (N,) counting the steps in
which each robot's filter had no feasible input: its rate is ``1 / dt`` while infeasible, so
the sampled loop's forward Euler adds exactly one per step, and the continuous loop
integrates the infeasible time in units of dt. Diagnostics (aux): ``safety_correction``
(N,), the size of the change (|u - u_nom| [N, N m mixed], or |z' - z'_nom| [m/s]), and
``safety_feasible`` (N,) 1 or 0.
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from phalanx.controllers.base import Signals
from phalanx.model.safety import CBFFilter
from phalanx.model.sensing import Measurement


class SafeState(NamedTuple):
    """The inner controller's state and the per-robot infeasible-step counters (N,)."""

    inner: Any
    infeasible: jax.Array


@dataclasses.dataclass(frozen=True)
class SafeController:
    """``inner`` followed by ``safety``; dt [s] is the step of the loop (for the counter)."""

    inner: Any
    safety: CBFFilter
    dt: jax.Array

    def lanes_for(self, n_robots: int) -> bool:
        """Whether batches of swarms of ``n_robots`` run faster on lanes than with vmap
        (:func:`phalanx.sim.batch.prefers_lanes`): not where the filter searches for each
        robot's nearest neighbours (more robots than ``max_neighbors`` + 1): with its
        per-member indices and every member's (N, N) distances on the minor axis such
        batches measured slower on lanes (bench/README.md, "The safety filter"); with every
        pair constrained the two layouts tie, and small swarms run faster on lanes."""
        return n_robots - 1 <= self.safety.neighbors

    def init(self, meas: Measurement, signals: Signals) -> SafeState:
        return SafeState(self.inner.init(meas, signals), jnp.zeros_like(meas.theta))

    def step(self, t, state: SafeState, meas: Measurement, signals: Signals):
        """The filtered command; see :meth:`phalanx.controllers.base.Controller.step`."""
        if self.safety.form == "kinematic":
            k_f = self.inner.k_f
            zdot_nom = -k_f * signals.f
            zdot, ok = self.safety.filter_velocity(meas.z, zdot_nom)
            u, ds, aux = self.inner.step(t, state.inner, meas, Signals(-zdot / k_f, signals.fdot))
            change = jnp.linalg.norm(zdot - zdot_nom, axis=-1)
        else:
            out = {}

            def applied(u_c):
                """The filter's output for the inner controller's command u_c."""
                if self.safety.form == "sampled":
                    out["u"], out["ok"] = self.safety.filter_held(
                        meas.z, meas.zdot, meas.theta, meas.v, meas.omega, u_c, self.dt)
                else:
                    out["u"], out["ok"] = self.safety.filter_input(
                        meas.z, meas.zdot, meas.theta, meas.v, meas.omega, u_c)
                out["of"] = u_c
                return out["u"]

            if takes_applied(self.inner):
                u_nom, ds, aux = self.inner.step(t, state.inner, meas, signals, applied=applied)
            else:
                u_nom, ds, aux = self.inner.step(t, state.inner, meas, signals)
            if out.get("of") is not u_nom:  # not asked, or asked of another command
                applied(u_nom)
            u, ok = out["u"], out["ok"]
            change = jnp.linalg.norm(u - u_nom, axis=-1)
        bad = (~ok).astype(meas.theta.dtype)
        aux = dict(aux, safety_correction=change, safety_feasible=1.0 - bad)
        return u, SafeState(ds, bad / self.dt), aux


def takes_applied(controller) -> bool:
    """Whether ``controller.step`` takes ``applied`` (a function u -> the command that reaches
    the actuators), so that its saturation handling sees the filter's correction."""
    return "applied" in inspect.signature(type(controller).step).parameters


def feed_correction(controller):
    """The controller to wrap, with the adaptive controller's auxiliary system on: its
    adaptation must not learn the filter's correction as a model error (without it Example
    II with the filter diverges); other controllers unchanged."""
    from phalanx.controllers.adaptive_fuzzy import AdaptiveFuzzy

    if isinstance(controller, AdaptiveFuzzy) and not controller.saturation_aware:
        return dataclasses.replace(controller, saturation_aware=True)
    return controller


jax.tree_util.register_dataclass(SafeController, data_fields=["inner", "safety", "dt"],
                                 meta_fields=[])
