"""Adaptive fuzzy sliding-mode formation controller in the spirit of the paper's reference [34].

Reference [34] (Ranjbarsahraei, Nemati, Farshchi, Meghdari, ASME 2010) combines artificial
potentials with adaptive fuzzy sliding-mode control of fully actuated robots with unknown
dynamics; the paper (Sect. 4.2) counts that its approximator, with two membership
functions for each of the variables z_x, z_y, z'_x, z'_y of each robot, needs 8N adaptation
rules. [34] is not reproduced here from its text: this module is OUR RECONSTRUCTION of a
controller with that structure, applied to the look-ahead point dynamics
``z'' = -H + G u + G d`` (22)-(23) of every robot. Per robot i (index i dropped):

    s      = z' + lam f                                       sliding variable [m/s]
    X      = (z_1x, z_1y, z'_1x, z'_1y, ..., z_Nx, z_Ny, z'_Nx, z'_Ny)   the swarm's 4N states
    xi     = (mu_N(X_k), mu_P(X_k))_{k=1..4N} / (4N)           8N normalised rule strengths
    w_hat  = Theta^T xi,          Theta (8N, 2)                 fuzzy estimate of lam f' - H
    v      = -w_hat - k_s s - eta s / max(|s|, phi)             reaching law, boundary layer phi
    u      = M_hat(theta) v,      M_hat = Gamma^-1(theta; m_hat, J_hat, L)   (15)
    Theta' = gamma (xi s^T - sigma Theta)                       adaptation, sigma-modification

Rules: "IF X_k is N THEN w is Theta_{k,N}" and "IF X_k is P THEN w is Theta_{k,P}", one
single-antecedent rule per (variable, set), with singleton fuzzifier, product inference
and centre-average defuzzification over all 8N rules; the two sets of each variable are
complementary sigmoids, mu_N(x) = 1 / (1 + exp(a x)), mu_P = 1 - mu_N, with slope a =
``position_slope`` for positions and ``velocity_slope`` for velocities. So every robot
adapts 8N rules (16N scalars: each consequent is a 2-vector), and evaluating them costs
O(N) per robot and O(N^2) per swarm step: the growth of Sect. 4.2 and Fig. 2, which the
proposed controller (24 rules on the robot's own state) avoids.

Why the inputs are the swarm's states: the unknown part of the sliding dynamics is
``s' = (lam f' - H) + G M_hat v + G d``, and f'_i depends on every neighbour's position and
velocity; [34] approximates it as a function of them. With the true model (G M_hat = I),
V = 1/2 |s|^2 + 1/(2 gamma) |Theta - Theta*|^2 gives V' <= -k_s |s|^2 - (eta - |eps|)|s|
outside the boundary layer (eps the approximation error, sigma = 0), the standard
adaptive fuzzy SMC argument (Wang 1997, ch. 26); with a wrong positive m_hat, J_hat,
G M_hat = R diag(m_hat/m, J_hat/J) R^T is positive definite and the reaching law keeps its
sign. The additive rule base cannot represent the interactions in f', so eta and k_s do
much of the work; s -> 0 gives z' = -lam f, the gradient flow (7).

``gradient_limit`` f_max [m^3] (off by default) replaces f by the bounded f_b of
:mod:`phalanx.controllers.limits` in s: on the sliding surface z' = -lam f_b, at most
lam f_max. The law has no formation-error integral (24); its adaptation has the leakage
sigma, which bounds Theta also while the input saturates.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax import Array

from phalanx.controllers.base import Signals
from phalanx.controllers.limits import bounded_gradient
from phalanx.model.lookahead import input_matrix_inverse
from phalanx.model.sensing import Measurement


def swarm_inputs(meas: Measurement) -> Array:
    """The fuzzy approximator's inputs X.

    Parameters
    ----------
    meas : Measurement
        z, zdot (N, 2) [m, m/s].

    Returns
    -------
    Array, shape (4N,)
        Every robot's (z_x, z_y, z'_x, z'_y), robot after robot.
    """
    return jnp.concatenate([meas.z, meas.zdot], axis=1).reshape(-1)


def rule_strengths(X: Array, slopes: Array) -> Array:
    """Normalised strengths xi of the 8N single-antecedent rules.

    Parameters
    ----------
    X : Array, shape (4N,)
        Inputs (:func:`swarm_inputs`).
    slopes : Array, shape (4N,)
        Sigmoid slope of each input [1/m or s/m].

    Returns
    -------
    Array, shape (8N,)
        Entry 2k is "X_k is N", 2k + 1 is "X_k is P". The two sets of one input sum to 1,
        so xi sums to 1 (centre-average defuzzification).
    """
    mu_p = jax.nn.sigmoid(slopes * X)
    mu = jnp.stack([1.0 - mu_p, mu_p], axis=1).reshape(-1)
    return mu / X.shape[0]


@dataclasses.dataclass(frozen=True)
class FuzzySMC:
    """Adaptive fuzzy SMC with a swarm-state fuzzy approximator (8N rules per robot).

    lam [1/s per m^2 of f]: weight of f in s; k_s [1/s]: linear reaching gain; eta [m/s^2]:
    switching gain; phi [m/s]: boundary layer; gamma: adaptation rate; sigma [1/s]: leakage
    (sigma-modification); position_slope [1/m], velocity_slope [s/m]: sigmoid slopes;
    m_model [kg], J_model [kg m^2], L [m]: (N,) the controller's nominal model;
    gradient_limit [m^3] (N,) or None (off).
    """

    lam: Array
    k_s: Array
    eta: Array
    phi: Array
    gamma: Array
    sigma: Array
    position_slope: Array
    velocity_slope: Array
    m_model: Array
    J_model: Array
    L: Array
    gradient_limit: Array | None = None

    @staticmethod
    def rules_per_robot(n: int) -> int:
        """Adaptation rules per robot: 2 sets x 4 variables x n robots = 8n (Sect. 4.2)."""
        return 8 * n

    def slopes(self, n: int) -> Array:
        """(4N,) sigmoid slopes of the inputs of :func:`swarm_inputs`."""
        one = jnp.stack([self.position_slope, self.position_slope,
                         self.velocity_slope, self.velocity_slope])
        return jnp.tile(one, n)

    def init(self, meas: Measurement, signals: Signals) -> Array:
        """State Theta: (N, 8N, 2) rule consequents, starting at zero."""
        n = meas.z.shape[0]
        return jnp.zeros((n, self.rules_per_robot(n), 2), meas.z.dtype)

    def step(self, t, state: Array, meas: Measurement, signals: Signals):
        """u = M_hat v and Theta'; aux: s, w_hat (N, 2). See ``Controller.step``."""
        n = meas.z.shape[0]
        s = meas.zdot + self.lam * bounded_gradient(signals, self.gradient_limit).f  # (N, 2)
        xi = rule_strengths(swarm_inputs(meas), self.slopes(n))  # (8N,), the same for all
        w_hat = jnp.einsum("irc,r->ic", state, xi)  # (N, 2)
        s_norm = jnp.sqrt(jnp.sum(s**2, axis=1, keepdims=True))
        v = -w_hat - self.k_s * s - self.eta * s / jnp.maximum(s_norm, self.phi)

        def one(theta, vi, m, J, L):
            return input_matrix_inverse(theta, m, J, L) @ vi

        u = jax.vmap(one)(meas.theta, v, self.m_model, self.J_model, self.L)
        dtheta = self.gamma * (xi[None, :, None] * s[:, None, :] - self.sigma * state)
        return u, dtheta, {"s": s, "w_hat": w_hat}


jax.tree_util.register_dataclass(
    FuzzySMC,
    data_fields=["lam", "k_s", "eta", "phi", "gamma", "sigma", "position_slope",
                 "velocity_slope", "m_model", "J_model", "L", "gradient_limit"],
    meta_fields=[],
)
