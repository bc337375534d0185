"""A controller that hears the others only through messages (:mod:`phalanx.model.communication`).

:class:`Communicating` wraps any controller. It ignores the formation signals the loop
computes from everyone's measurements and computes robot i's own from robot i's picture
of the swarm: its own measurement and the last messages it received,

    f_i, f'_i = the i-th rows of (f, f')(t, Z_i, Z'_i),    Z_i = (z^i_1, ..., z_i, ..., z^i_N),

(the formation's ``gradient_rate_at`` at time t, or ``gradient_rate``). The formations of
phalanx are sums over pairs (and per-robot terms), so row i depends only on z_i and on the
beliefs of robot i's graph neighbours: robot i's command is a function of its own
measurement and of what it received, and nothing else (the wrapped controller computes
each robot's command from that robot's measurement and signals).

State: :class:`CommState` ``(inner, messages)``; the messages change once per step, in
:meth:`Communicating.sample`, which the loop calls at the start of each step with that
step's measurement, the robots' true positions (for the radio range) and a PRNG key
(:func:`phalanx.sim.field.advance`). Their rate in the loop's integration is zero.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from phalanx.controllers.base import Signals
from phalanx.model.communication import Channel, Messages, views
from phalanx.model.sensing import Measurement


class CommState(NamedTuple):
    """The inner controller's state and the communication state."""

    inner: Any
    messages: Messages


def local_signals(formation, t, msg: Messages, meas: Measurement) -> Signals:
    """Every robot's (f_i, f'_i) from its own picture of the swarm, (N, 2) each."""
    zv, zdv = views(msg, meas)

    def one(z, zdot):
        if t is not None and hasattr(formation, "gradient_rate_at"):
            return formation.gradient_rate_at(t, z, zdot)
        return formation.gradient_rate(z, zdot)

    f, fdot = jax.vmap(one)(zv, zdv)  # (N, N, 2): row i is robot i's picture
    idx = jnp.arange(f.shape[0])
    return Signals(f[idx, idx], fdot[idx, idx])


@dataclasses.dataclass(frozen=True)
class Communicating:
    """``inner`` fed with signals from messages; ``formation`` the target (the System's),
    ``channel`` the links."""

    inner: Any
    formation: Any
    channel: Channel

    def init(self, meas: Measurement, signals: Signals) -> CommState:
        msg = self.channel.init(meas)
        own = local_signals(self.formation, jnp.zeros((), meas.z.dtype), msg, meas)
        return CommState(self.inner.init(meas, own), msg)

    def step(self, t, state: CommState, meas: Measurement, signals: Signals):
        """See :meth:`phalanx.controllers.base.Controller.step`; ``signals`` is not read."""
        own = local_signals(self.formation, t, state.messages, meas)
        u, ds, aux = self.inner.step(t, state.inner, meas, own)
        still = jax.tree.map(jnp.zeros_like, state.messages)
        return u, CommState(ds, still), aux

    def sample(self, t, step, state: CommState, meas: Measurement, xy, key) -> CommState:
        """The state after the messages of step ``step`` (see the module docstring)."""
        return state._replace(messages=self.channel.sample(step, state.messages, meas, xy, key))


jax.tree_util.register_dataclass(Communicating, data_fields=["inner", "formation", "channel"],
                                 meta_fields=[])
