"""PD-plus-gradient baseline: a force on the look-ahead point from the potential and damping.

The classical controller for fully actuated swarms (gradient of the potential plus velocity
damping), applied at the look-ahead point and mapped to (F, tau) through the transpose of
the Jacobian of (11). Per robot i (index dropped):

    a   = -k_p f - k_d z'                                   desired acceleration of z [m/s^2]
    u   = D T(theta)^T a,   T = [[cos, -L sin], [sin, L cos]]  (11),   u = (F, tau)
    D   = diag(m_hat, J_hat / L^2)   (scaling = "model")  or  diag(1 kg, 1 kg)  (scaling = "none")

With ``scaling = "model"``, D T^T = M_hat(theta) = Gamma_hat^-1 (15): u = M_hat a, which
is (28) without the cancellation of H, without the feed-forward f' and without the
integral of (24). It needs no f', no H and no integral state.

Why it is a fair baseline: it is passive for ANY positive model. With the plant (8)-(9),

    V = 1/2 (m / m_hat) v^2 + 1/2 (J L^2 / J_hat) omega^2 + k_p F(z)
    V' = (v, omega) . T^T a + k_p f . z' = z' . a + k_p f . z' = -k_d |z'|^2 <= 0

so the swarm comes to rest at a critical point of F (LaSalle) whatever m_hat, J_hat are;
model errors change the transient, not stability. It does not reject a constant
disturbance d: at rest k_p f = (D T^T)^-1 d, a formation offset of order |d| / k_p.

``gradient_limit`` f_max [m^3] (off by default) replaces f by the bounded f_b of
:mod:`phalanx.controllers.limits`: the terminal velocity of z is then at most
(k_p / k_d) f_max. f_b is not in general the gradient of a potential, so the argument
above does not carry over as it stands: the bound is a practical option, not a proof.
The law has no integral and no adaptation: nothing winds up under saturation.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax import Array

from phalanx.controllers.base import Signals
from phalanx.controllers.limits import bounded_gradient
from phalanx.model.sensing import Measurement

SCALINGS = ("model", "none")


def jacobian_transpose_input(a: Array, theta: Array, m: Array, J: Array, L: Array) -> Array:
    """The (F, tau) of an acceleration of the look-ahead point: u = diag(m, J / L^2) T^T a.

    Parameters
    ----------
    a : Array, shape (2,)
        Acceleration of z [m/s^2].
    theta : Array, shape ()
        Heading [rad].
    m, J, L : Array, shape ()
        Model mass [kg], inertia [kg m^2], look-ahead distance [m].

    Returns
    -------
    Array, shape (2,)
        (F [N], tau [N m]); with the true m, J it is M(theta) a of (15).
    """
    c, s = jnp.cos(theta), jnp.sin(theta)
    F = m * (c * a[0] + s * a[1])
    tau = (J / L**2) * L * (-s * a[0] + c * a[1])
    return jnp.stack([F, tau])


@dataclasses.dataclass(frozen=True)
class PDGradient:
    """u = D T^T (-k_p f - k_d z'). See the module docstring.

    k_p [1/s^2 per m^2 of f]: gradient gain; k_d [1/s]: damping; m_model [kg], J_model
    [kg m^2], L [m]: (N,) the controller's model (only ``scaling = "model"`` uses m and J);
    gradient_limit [m^3] (N,) or None (off). Static: scaling (``"model"`` or ``"none"``).
    """

    k_p: Array
    k_d: Array
    m_model: Array
    J_model: Array
    L: Array
    scaling: str = "model"
    gradient_limit: Array | None = None

    def init(self, meas: Measurement, signals: Signals) -> tuple:
        """No state (an empty pytree)."""
        return ()

    def step(self, t, state, meas: Measurement, signals: Signals):
        """u = D T^T a; aux: a_ref (N, 2). See :meth:`phalanx.controllers.base.Controller.step`."""
        f = bounded_gradient(signals, self.gradient_limit).f
        a = -self.k_p * f - self.k_d * meas.zdot
        if self.scaling == "model":
            m, J = self.m_model, self.J_model
        else:
            m, J = jnp.ones_like(self.m_model), self.L**2 * jnp.ones_like(self.J_model)
        u = jax.vmap(jacobian_transpose_input)(a, meas.theta, m, J, self.L)
        return u, (), {"a_ref": a}


jax.tree_util.register_dataclass(
    PDGradient, data_fields=["k_p", "k_d", "m_model", "J_model", "L", "gradient_limit"],
    meta_fields=["scaling"],
)
