"""Imperfect communication: what each robot knows of the others, from messages only.

Every ``period`` steps each robot j broadcasts its own measurement (z_j, z'_j) (2,) each
[m, m/s]. Robot i receives the message of step k at step k + ``delay`` if, when it was sent,

- the two robots were within ``range_m`` of each other (their true positions: radio range
  is physical), and
- the channel of the link j -> i did not lose it: with probability ``dropout``, each
  message independently (``bernoulli``), or in bursts (``gilbert_elliott``): each link is a
  two-state Markov chain, stepped once per message, that loses nothing while good and
  everything while bad, going good -> bad with probability p and bad -> good with r, so
  that the mean loss is p / (p + r) = dropout and a burst lasts 1 / r messages on average
  (Gilbert, Bell Syst. Tech. J. 1960; Elliott 1963). Every link starts good.

Robot i keeps the last message it received from each j: its *beliefs* z^i_j, z'^i_j. At
t = 0 every robot knows where every other robot starts (the deployment), so a robot never
heard from keeps that start. Robot i's own entries are its own measurement, always.

A message counts as *sent* on a link j -> i when the two robots are in range when it is
broadcast, and as *lost* when the channel drops it: ``messages_sent`` and ``messages_lost``
are those counts over every link.

Shapes (N robots, delay D steps), robots first (the loop reads a leading robot axis):
beliefs (N, N, 2) indexed [receiver, sender]; the messages in flight (N, D + 1, 2)
[sender, slot] and their delivery masks (N, D + 1, N) [receiver, slot, sender];
channel states (N, N) (1 while bad); counters (N,) per receiver. All float arrays, so they
live in a controller state that the loop integrates: their rate is zero and they change
only in :meth:`Channel.sample`, once at the start of every step.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from phalanx.model.sensing import Measurement

CHANNEL_MODELS = ("bernoulli", "gilbert_elliott")


class Messages(NamedTuple):
    """The communication state: beliefs, messages in flight, channels, counters."""

    z: Array  # (N, N, 2) [receiver, sender]: the last received z of the sender [m]
    zdot: Array  # (N, N, 2) its z' [m/s]
    flight_z: Array  # (N, D + 1, 2) [sender, step mod D + 1]: the last D + 1 messages [m]
    flight_zdot: Array  # (N, D + 1, 2) [m/s]
    flight_mask: Array  # (N, D + 1, N) [receiver, slot, sender]: 1 where it will arrive
    bad: Array  # (N, N) 1 while the link's channel is bad (gilbert_elliott)
    sent: Array  # (N,) messages sent to each receiver (links in range)
    lost: Array  # (N,) of those, lost by the channel


@dataclasses.dataclass(frozen=True)
class Channel:
    """The links between the robots (a pytree).

    Static: delay D [steps], period [steps] between broadcasts, model
    (:data:`CHANNEL_MODELS`). Leaves: range_m () [m] (inf: everyone hears everyone),
    dropout () the loss probability, p_bad () and p_good () the gilbert_elliott
    transition probabilities good -> bad and bad -> good per message.
    """

    delay: int
    period: int
    model: str
    range_m: Array
    dropout: Array
    p_bad: Array
    p_good: Array

    def init(self, meas: Measurement) -> Messages:
        """The state at t = 0: every robot knows every start; nothing in flight."""
        n = meas.z.shape[0]
        dt = meas.z.dtype
        d1 = self.delay + 1
        return Messages(
            z=jnp.broadcast_to(meas.z[None], (n, n, 2)),
            zdot=jnp.broadcast_to(meas.zdot[None], (n, n, 2)),
            flight_z=jnp.zeros((n, d1, 2), dt), flight_zdot=jnp.zeros((n, d1, 2), dt),
            flight_mask=jnp.zeros((n, d1, n), dt), bad=jnp.zeros((n, n), dt),
            sent=jnp.zeros((n,), dt), lost=jnp.zeros((n,), dt),
        )

    def sample(self, step: Array, msg: Messages, meas: Measurement, xy: Array,
               key: Array) -> Messages:
        """The state after the broadcasts and deliveries at the start of step ``step``.

        meas: every robot's own measurement (what it broadcasts); xy: (N, 2) the robots'
        true positions [m] (the range test); key: this step's PRNG key for the channels.
        """
        n = meas.z.shape[0]
        dt = meas.z.dtype
        d1 = self.delay + 1
        sending = (jnp.mod(step, self.period) == 0).astype(dt)
        dist = jnp.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
        link = ((dist <= self.range_m) & ~jnp.eye(n, dtype=bool)).astype(dt) * sending
        u = jax.random.uniform(key, (n, n), dt)
        if self.model == "gilbert_elliott":
            turn = jnp.where(msg.bad > 0, u < self.p_good, u < self.p_bad)
            bad = jnp.where((link > 0) & turn, 1.0 - msg.bad, msg.bad)
            lost = link * bad
        else:
            bad = msg.bad
            lost = link * (u < self.dropout).astype(dt)
        slot = jnp.mod(step, d1)
        flight_z = jax.lax.dynamic_update_index_in_dim(msg.flight_z, meas.z, slot, 1)
        flight_zdot = jax.lax.dynamic_update_index_in_dim(msg.flight_zdot, meas.zdot, slot, 1)
        flight_mask = jax.lax.dynamic_update_index_in_dim(msg.flight_mask, link - lost, slot, 1)
        out = jnp.mod(step - self.delay, d1)
        arrive = jax.lax.dynamic_index_in_dim(flight_mask, out, 1, keepdims=False) > 0
        arrive = arrive & (step >= self.delay)
        z_out = jax.lax.dynamic_index_in_dim(flight_z, out, 1, keepdims=False)
        zd_out = jax.lax.dynamic_index_in_dim(flight_zdot, out, 1, keepdims=False)
        return Messages(
            z=jnp.where(arrive[..., None], z_out[None], msg.z),
            zdot=jnp.where(arrive[..., None], zd_out[None], msg.zdot),
            flight_z=flight_z, flight_zdot=flight_zdot, flight_mask=flight_mask, bad=bad,
            sent=msg.sent + link.sum(axis=1), lost=msg.lost + lost.sum(axis=1),
        )


jax.tree_util.register_dataclass(
    Channel, data_fields=["range_m", "dropout", "p_bad", "p_good"],
    meta_fields=["delay", "period", "model"],
)


def views(msg: Messages, meas: Measurement) -> tuple[Array, Array]:
    """Each robot's picture of the swarm: (Z, Z') (N, N, 2) each, row i robot i's beliefs
    with its own entry replaced by its own measurement."""
    n = meas.z.shape[0]
    own = jnp.eye(n, dtype=bool)[..., None]
    return (jnp.where(own, meas.z[:, None, :], msg.z),
            jnp.where(own, meas.zdot[:, None, :], msg.zdot))


def channel(*, delay: int = 0, period: int = 1, model: str = "bernoulli",
            range_m: float | None = None, dropout: float = 0.0, burst_length: float = 4.0,
            dtype=jnp.float64) -> Channel:
    """A :class:`Channel` from host values (delay and period in steps, range [m]; the
    gilbert_elliott transitions from the mean loss ``dropout`` and the mean burst length
    [messages]: r = 1 / burst_length, p = dropout r / (1 - dropout))."""
    if model not in CHANNEL_MODELS:
        raise ValueError(f"channel model {model!r}: use one of {CHANNEL_MODELS}")
    if delay < 0 or period < 1:
        raise ValueError(f"delay = {delay}, period = {period}: use delay >= 0, period >= 1 steps")
    if not 0 <= dropout < 1:
        raise ValueError(f"dropout = {dropout}: use a probability in [0, 1)")
    r = 1.0 / burst_length
    p = dropout * r / (1.0 - dropout)

    def a(x):
        return jnp.asarray(np.asarray(x, float), dtype)

    return Channel(int(delay), int(period), model, a(np.inf if range_m is None else range_m),
                   a(dropout), a(p), a(r))
