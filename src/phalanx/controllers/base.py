"""The controller interface shared by every controller in phalanx, and its inputs.

A controller is an immutable pytree with two methods:

- ``init(meas, signals) -> state``: its internal state (a pytree) at t = 0,
- ``step(t, state, meas, signals) -> (u, dstate, aux)``: the command ``u`` (N, 2)
  = (F [N], tau [N m]) per robot, the time derivative of its state (same pytree as
  ``state``) and a dict of per-robot diagnostics (arrays with leading axis N) that
  the simulator records.

``meas`` is a :class:`phalanx.model.sensing.Measurement` (possibly noisy) and ``signals``
a :class:`Signals` computed from it: the formation gradient f and its rate f'. A
controller is built from its own model parameters (e.g. a guess of m and J); it is
never handed the plant, so it cannot read the true mass or inertia.

In the ``continuous`` loop the state is integrated with the plant (RK4); in the
``sampled`` loop it advances once per control period by forward Euler. A controller may
also have ``for_period(dt) -> controller``: the scenario build calls it for ``sampled``
runs, so that a part of the state with a known exact update over a held period can give
the rate whose Euler step is that update (the adaptive controller's auxiliary system,
:meth:`phalanx.controllers.adaptive_fuzzy.AdaptiveFuzzy.for_period`).
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

from jax import Array

from phalanx.model.sensing import Measurement


class Signals(NamedTuple):
    """Formation signals from measured positions: f (N, 2) [m^3] eq. (5), fdot (N, 2), eq. (26)."""

    f: Array
    fdot: Array


class Controller(Protocol):
    """init + step; see the module docstring."""

    def init(self, meas: Measurement, signals: Signals) -> Any:
        """The controller's state at t = 0 (a pytree; ``()`` for none).

        Parameters
        ----------
        meas : Measurement
            The first measurement (arrays with leading axis N).
        signals : Signals
            f and f' of that measurement, (N, 2) each.

        Returns
        -------
        state
            Any pytree of arrays.
        """
        ...

    def step(
        self, t: Array, state: Any, meas: Measurement, signals: Signals
    ) -> tuple[Array, Any, dict[str, Array]]:
        """The command and the state's rate at time t.

        Parameters
        ----------
        t : Array, shape ()
            Time [s].
        state : pytree
            The controller's state (as made by ``init``).
        meas : Measurement
            What the robots measure now (possibly noisy).
        signals : Signals
            f (5) and f' (26) from ``meas``, (N, 2) each.

        Returns
        -------
        u : Array, shape (N, 2)
            (F [N], tau [N m]) of every robot, before the actuators.
        dstate : pytree
            d state / dt, the same structure as ``state``.
        aux : dict of Array
            Diagnostics with leading axis N, recorded by the simulator.
        """
        ...


def innermost(controller: Any) -> Any:
    """The controller inside any wrappers (e.g. a safety filter's ``inner``), for reading its
    gains and settings."""
    while hasattr(controller, "inner"):
        controller = controller.inner
    return controller
