"""A phalanx controller as the policy of an environment: baselines and experts for imitation.

::

    policy = phalanx.env.controller_policy(env)       # the scenario's own controller
    pstate = policy.init(state, params)
    actions, pstate = policy.act(state, pstate, params)
    obs, state, rewards, dones, info = env.step(key, state, actions, params)

The policy reads what the loop's controller reads: the state's measurement (the noisy one,
:attr:`phalanx.env.core.EnvState.meas`) and the formation signals f, f' from it. Its
actions are in the environment's space:

- ``force``: the controller's command (F, tau); its own state (integrals, adaptive
  parameters) advances once per period by forward Euler, frozen for failed robots, as in
  the ``sampled`` loop. Any controller (``init``, ``step``) works, safety filter included;
  one that hears the others through messages (``sample``) gets them as the loop gives them
  (the messages' key from the state's reset key).
- ``velocity`` / ``wheels``: a velocity-command controller (one with ``commands(meas,
  signals) -> (v_ref, w_ref)``, the kinematic baseline), through the scenario's kinematic
  safety filter when it has one; the environment's low-level loop then does what the
  controller's own loop does. Wheel speeds are w_R,L = (v_ref +- omega_ref W / 2) / R.

Stepping a ``sampled`` scenario's environment with its controller as the policy and one key
for ``reset`` and every ``step`` gives ``phalanx.run``'s trajectory to round-off.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from phalanx.controllers.base import Signals, innermost
from phalanx.env.core import EnvParams, EnvState, FormationEnv
from phalanx.env.options import EnvError
from phalanx.model.events import failed_mask
from phalanx.sim.field import initial_cstate, mask_failed
from phalanx.sim.rk4 import tree_axpy


class ControllerPolicy:
    """See the module docstring. controller: any phalanx controller, or None for the
    scenario's (``params.system.controller``, so that it follows the params)."""

    def __init__(self, env: FormationEnv, controller=None):
        self.env = env
        self.controller = controller
        ctrl = controller if controller is not None else env.built.system.controller
        if env.action != "force" and not hasattr(innermost(ctrl), "commands"):
            raise EnvError(
                f"controller {type(innermost(ctrl)).__name__} commands (F, tau), not velocities:"
                f" make the environment with action = 'force' to use it as the policy of "
                f"action = {env.action!r}")

    def _controller(self, params: EnvParams):
        return self.controller if self.controller is not None else params.system.controller

    def init(self, state: EnvState, params: EnvParams | None = None):
        """The controller's state at the environment's state (``()`` for velocity actions)."""
        p = self.env.default_params if params is None else params
        if self.env.action != "force":
            return ()
        system = p.system._replace(controller=self._controller(p))
        return initial_cstate(system, state.carry.plant)

    def act(self, state: EnvState, pstate, params: EnvParams | None = None
            ) -> tuple[Array, object]:
        """(actions (N, 2), the controller's state one period later)."""
        env = self.env
        p = env.default_params if params is None else params
        ctrl = self._controller(p)
        c, meas, sig = state.carry, state.meas, state.signals
        if env.action == "force":
            if hasattr(ctrl, "sample"):  # a controller that hears the others, as the loop runs it
                from phalanx.sim import field

                pstate = ctrl.sample(c.t, c.step, pstate, meas, c.plant[:, :2],
                                     field.message_key(c.key, c.step))
            u, dcs, _ = ctrl.step(c.t, pstate, meas, sig)
            if env.cfg.features.failures:
                dcs = mask_failed(dcs, ~failed_mask(p.system.failures, c.t))
            return u, tree_axpy(env.cfg.dt, dcs, pstate)
        inner = innermost(ctrl)
        safety = getattr(ctrl, "safety", None)
        if safety is not None and safety.form == "kinematic":
            zdot, _ = safety.filter_velocity(meas.z, -inner.k_f * sig.f)
            sig = Signals(-zdot / inner.k_f, sig.fdot)
        v, w = inner.commands(meas, sig)
        if env.action == "velocity":
            return jnp.stack([v, w], axis=1), pstate
        R, W = p.wheel_radius, p.track
        return jnp.stack([(v + 0.5 * w * W) / R, (v - 0.5 * w * W) / R], axis=1), pstate


def controller_policy(env: FormationEnv, controller=None) -> ControllerPolicy:
    """A phalanx controller (default: the scenario's) as a policy of ``env``."""
    return ControllerPolicy(env, controller)
