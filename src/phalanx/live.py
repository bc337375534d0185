"""The per-tick controller: a scenario's controller driven by a robot's own clock.

:class:`Controller` runs any phalanx controller (with its safety filter) one tick at a
time, as a ROS 2 node or any other loop calls it::

    ctl = phalanx.live.Controller.from_scenario("swarm.toml", output="twist")
    ctl.reset(poses, t0)                  # poses (N, 3): x [m], y [m], theta [rad]
    cmd = ctl(t, poses)                   # every tick: (N, 2) commands
    ctl.stale                             # (N,) robots whose pose was missing or stale

It keeps the controller's state (the formation-error integral, the adaptive weights, the
safety filter's counters) and advances it as the ``sampled`` loop of :mod:`phalanx.sim`
does: at tick k the state is ``s_k = s_{k-1} + (t_k - t_{k-1}) s'_{k-1}`` (forward Euler
over the interval since the last tick, so irregular ticks are fine), then
``u_k, s'_k = step(t_k, s_k, measurement_k)``. At regular ticks with the true velocities,
driving the simulator's plant with :func:`plant_advance`, it reproduces the sampled loop to
round-off (tests/test_live.py).

What a tick needs, per robot i: the pose ``p_i = (x_i, y_i, theta_i)`` (a row of NaN:
missing) and optionally ``(v_i, omega_i)``. The controller's measurement is built from
them by (18): ``z = r + L (cos theta, sin theta)``, ``z' = v (cos, sin) + L omega (-sin, cos)``.

Velocity filter (when velocities are not given). Between two measurements of robot i at
stamps s' < s, over h = s - s':

    v_raw     = [dx cos(theta_m) + dy sin(theta_m)] / (h sinc(dtheta / 2)),
    omega_raw = dtheta / h,          theta_m = theta' + dtheta / 2,  dtheta = wrap(theta - theta'),

the speed and turn rate of the circular arc through the two poses (exact for constant
v, omega: the chord of the arc runs along the mid-heading); this is the mean velocity over
the interval. With ``output="force"`` the model (8)-(9) under the held command gives the
acceleration ``a = (F / m, tau / J)`` (m, J of the scenario's ``[robots]``), else a = 0.
The estimate at s is

    prior = (v, omega)' + h a,        (v, omega) = prior + k [(v, omega)_raw + h a / 2 - prior],
    k = 1 - exp(-h / tau),

a first-order filter of time constant ``tau = velocity_filter_s`` on the innovation of the
model's prediction (``h a / 2`` moves the interval's mean to its end). tau = 0 (the
default) takes the arc's velocity as it is; a larger tau smooths pose noise at the price of
lag where the model is wrong (with the kinematic baseline's velocity loop at 20 Hz a lag of
0.1 s is enough to stall the formation).

Latency. A pose handed to the tick at t was measured at its stamp: ``t - latency`` by
default, or the ``stamps`` given (s, per robot). The robot is predicted from its stamp to
t along the arc of its estimated (v, omega) (exact for constant v, omega):

    theta(t) = theta + omega T,   r(t) = r + v T sinc-form (chord of the arc),   T = t - stamp.

To compensate a delay of the command as well, call the tick with t plus that delay.

Missing or stale. A robot whose pose row has a NaN, or whose stamp is not newer than its
last one, has no new measurement at this tick (:attr:`Controller.missing`): it is
dead-reckoned from its last measurement with its last velocity estimate, as above. Once its
last measurement is older than ``stale_after_s`` it is stale (:attr:`Controller.stale`):
its controller state is frozen and its command held at its last value (its neighbours
still see its dead-reckoned position); after ``hold_s`` of staleness its command is zero
(a stop for ``twist`` and ``wheels``; no force for ``force``).

Commands (``output``): ``"force"``: ``(F [N], tau [N m])`` as the controller computes them
(before any actuator model; the robot's drivers saturate); ``"twist"``: ``(v [m/s],
omega [rad/s])``: the controller's velocity reference where it has one (``v_ref``,
``w_ref`` of the kinematic baseline), else the velocity the controller's force would reach
after one nominal period Ts under the model (8)-(9), ``v + Ts F / m``, ``omega + Ts tau /
J`` (m, J of the scenario's ``[robots]``: the robot's identified values, see
:mod:`phalanx.identify`); ``"wheels"``: ``(w_R, w_L)`` [rad/s], the twist's wheel speeds
``(v +- omega W / 2) / R`` (the preset's wheel radius R and track W).

One tick is one compiled XLA program (compiled at :meth:`Controller.reset`, never again):
the shapes and dtypes of its inputs never change.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

OUTPUTS = ("force", "twist", "wheels")


class LiveState(NamedTuple):
    """What the live controller keeps between ticks (a pytree).

    t: () time of the last tick since reset [s]; cstate: the controller's state; dcstate:
    its rate at the last tick; meas_pose: (N, 3) each robot's last measured pose; meas_t:
    (N,) its stamp since reset [s]; vel: (N, 2) estimated (v [m/s], omega [rad/s]) at that
    stamp; u: (N, 2) last command (F, tau); out: (N, 2) last output command; stale_since:
    (N,) time the robot went stale [s] (inf: fresh).
    """

    t: Any
    cstate: Any
    dcstate: Any
    meas_pose: Any
    meas_t: Any
    vel: Any
    u: Any
    out: Any
    stale_since: Any


def _wrap(a):
    import jax.numpy as jnp

    return jnp.pi - jnp.mod(jnp.pi - a, 2.0 * jnp.pi)


def predict_pose(pose, vel, T):
    """Poses (N, 3) moved along the arcs of constant (v, omega) vel (N, 2) for T (N,) [s].

    theta + omega T; the centre moves by the chord of the arc: ``v T sinc(omega T / 2)``
    along the mid-heading ``theta + omega T / 2`` (``sinc(x) = sin(x) / x``).
    """
    import jax.numpy as jnp

    v, w = vel[:, 0], vel[:, 1]
    half = 0.5 * w * T
    safe = jnp.where(jnp.abs(half) > 1e-9, half, 1.0)
    sinc = jnp.where(jnp.abs(half) > 1e-9, jnp.sin(safe) / safe, 1.0 - half**2 / 6.0)
    chord = v * T * sinc
    mid = pose[:, 2] + half
    return jnp.stack([pose[:, 0] + chord * jnp.cos(mid), pose[:, 1] + chord * jnp.sin(mid),
                      _wrap(pose[:, 2] + w * T)], axis=1)


def arc_velocity(pose_old, pose_new, h):
    """(v, omega) (N, 2) of the arcs from pose_old to pose_new (N, 3) in h (N,) [s] > 0
    (the inverse of :func:`predict_pose`: the chord over the sinc factor)."""
    import jax.numpy as jnp

    dth = _wrap(pose_new[:, 2] - pose_old[:, 2])
    mid = pose_old[:, 2] + 0.5 * dth
    d = pose_new[:, :2] - pose_old[:, :2]
    chord = d[:, 0] * jnp.cos(mid) + d[:, 1] * jnp.sin(mid)
    half = 0.5 * dth
    safe = jnp.where(jnp.abs(half) > 1e-9, half, 1.0)
    sinc = jnp.where(jnp.abs(half) > 1e-9, jnp.sin(safe) / safe, 1.0 - half**2 / 6.0)
    return jnp.stack([chord / (h * sinc), dth / h], axis=1)


class _Static(NamedTuple):
    output: str
    has_ref: bool
    diagnostics: bool = False


def _tick(system, params, static: _Static, st: LiveState, t, poses, vel_in, have_vel, stamps):
    """One tick (pure): (state after it, output (N, 2), flags (2, N): missing, stale; aux)."""
    import jax.numpy as jnp

    from phalanx.controllers.base import Signals
    from phalanx.model.sensing import true_measurement
    from phalanx.sim.field import formation_terms, mask_failed
    from phalanx.sim.rk4 import tree_axpy

    tau_f, stale_after, hold_s, period, m, J, R, W = params
    dt = t - st.t
    finite = jnp.all(jnp.isfinite(poses), axis=1) & jnp.isfinite(stamps)
    new = finite & (stamps > st.meas_t)  # a measurement not seen before
    # the velocity: given, or from the arc between the last two measurements, filtered
    h = jnp.where(new, stamps - st.meas_t, 1.0)
    raw = arc_velocity(st.meas_pose, jnp.where(new[:, None], poses, st.meas_pose), h)
    # the model's acceleration under the held (F, tau), (8)-(9); none known for velocity
    # commands (the robot's own loop turns them into forces)
    acc = (jnp.stack([st.u[:, 0] / m, st.u[:, 1] / J], axis=1) if static.output == "force"
           else jnp.zeros_like(st.u))
    prior = st.vel + h[:, None] * acc
    a = jnp.where(tau_f > 0, 1.0 - jnp.exp(-h / jnp.where(tau_f > 0, tau_f, 1.0)), 1.0)
    est = prior + a[:, None] * (raw + 0.5 * h[:, None] * acc - prior)
    given = have_vel & jnp.all(jnp.isfinite(vel_in), axis=1)
    vel = jnp.where(new[:, None], jnp.where(given[:, None], vel_in, est), st.vel)
    meas_pose = jnp.where(new[:, None], poses, st.meas_pose)
    meas_t = jnp.where(new, stamps, st.meas_t)
    fresh = t - meas_t <= stale_after
    # the robots now: predicted from their stamps (latency), dead-reckoned when stale
    pose_now = predict_pose(meas_pose, vel, t - meas_t)
    plant = jnp.concatenate([pose_now, vel], axis=1)
    meas = true_measurement(plant, system.robots.L)
    f, fdot = formation_terms(system.formation, meas.z, meas.zdot, "single", t)
    # the controller's state over the interval since the last tick (the sampled loop's
    # forward Euler); a stale robot's is frozen
    cstate = tree_axpy(dt, st.dcstate, st.cstate)
    u, dcs, aux = system.controller.step(t, cstate, meas, Signals(f, fdot))
    dcs = mask_failed(dcs, fresh)
    stale_since = jnp.where(fresh, jnp.inf, jnp.minimum(st.stale_since, t))
    u = jnp.where(fresh[:, None], u, st.u)
    if static.output == "force":
        out = u
    else:
        if static.has_ref:
            twist = jnp.stack([aux["v_ref"], aux["w_ref"]], axis=1)
        else:
            twist = vel + period * jnp.stack([u[:, 0] / m, u[:, 1] / J], axis=1)
        if static.output == "twist":
            out = twist
        else:
            Rs = jnp.where(R > 0, R, 1.0)
            out = jnp.stack([(twist[:, 0] + 0.5 * W * twist[:, 1]) / Rs,
                             (twist[:, 0] - 0.5 * W * twist[:, 1]) / Rs], axis=1)
    out = jnp.where(fresh[:, None], out, st.out)
    out = jnp.where((t - stale_since >= hold_s)[:, None], 0.0, out)
    new_state = LiveState(t=t, cstate=cstate, dcstate=dcs, meas_pose=meas_pose, meas_t=meas_t,
                    vel=vel, u=u, out=out, stale_since=stale_since)
    # the diagnostics only when asked for: every output buffer costs a tick time
    aux = dict(aux, u=u, pose=pose_now, velocity=vel) if static.diagnostics else {}
    return new_state, out, jnp.stack([~new, ~fresh]), aux


class Controller:
    """A scenario's controller called once per tick; see the module docstring.

    Parameters
    ----------
    built : phalanx.config.scenario.BuiltRun
        The scenario as built (:func:`phalanx.config.scenario.build`).
    output : str
        ``"force"``, ``"twist"`` or ``"wheels"``: what a tick returns.
    velocity_filter_s : float or None
        Time constant tau [s] of the velocity filter; None or 0: none (the arc's velocity).
    latency : float
        Age [s] of the poses handed to a tick when no stamps are given.
    stale_after_s : float or None
        A robot whose last measurement is older than this [s] is stale; None: latency
        plus three nominal periods.
    hold_s : float or None
        After this long stale [s] a robot's command is zero; None: ten nominal periods.
    diagnostics : bool
        Keep the controller's diagnostics of each tick in :attr:`aux` (its aux dict plus
        ``u`` (F, tau), ``pose`` (the predicted poses) and ``velocity`` (the estimates));
        off by default (they cost tick time).
    """

    def __init__(self, built, *, output: str = "force", velocity_filter_s: float | None = None,
                 latency: float = 0.0, stale_after_s: float | None = None,
                 hold_s: float | None = None, diagnostics: bool = False):
        import jax.numpy as jnp

        from phalanx.controllers.base import innermost

        if output not in OUTPUTS:
            raise ValueError(f"output={output!r}: use one of {', '.join(OUTPUTS)}")
        for name, val in (("latency", latency), ("velocity_filter_s", velocity_filter_s),
                          ("stale_after_s", stale_after_s), ("hold_s", hold_s)):
            if val is not None and not (math.isfinite(val) and val >= 0):
                raise ValueError(f"{name}={val!r}: use a finite number of seconds >= 0")
        self.built = built
        s = built.scenario
        self.n = s.robots.count
        self.period = float(s.simulation.dt)
        self.output = output
        self.latency = float(latency)
        self.dtype = built.plant0.dtype
        m, J, _ = s.robots.parameters()
        presets = s.robots.presets()
        R = np.asarray([p.wheel_radius or 0.0 for p in presets], float)
        W = np.asarray([p.track or 0.0 for p in presets], float)
        if output == "wheels" and not np.all(R > 0):
            bad = int(np.argmin(R > 0)) + 1
            raise ValueError(f"output='wheels': robot {bad} has no wheel geometry in its preset "
                             "(robots.preset): use a preset with wheels or output='twist'")
        tau_f = 0.0 if velocity_filter_s is None else float(velocity_filter_s)
        stale = (self.latency + 3.0 * self.period if stale_after_s is None
                 else float(stale_after_s))
        hold = 10.0 * self.period if hold_s is None else float(hold_s)

        def arr(x):
            return jnp.asarray(x, self.dtype)

        self._params = (arr(tau_f), arr(stale), arr(hold), arr(self.period), arr(m), arr(J),
                        arr(R), arr(W))
        inner = innermost(built.system.controller)
        has_ref = output != "force" and hasattr(inner, "commands")
        self._static = _Static(output, bool(has_ref), bool(diagnostics))
        self._fn = None
        self._state = None
        self.t0 = None
        self.stale = np.zeros(self.n, bool)
        self.missing = np.zeros(self.n, bool)
        self.aux: dict = {}

    @classmethod
    def from_scenario(cls, scenario, **options) -> Controller:
        """The live controller of a scenario (a :class:`~phalanx.config.scenario.Scenario`
        or the path of its TOML file); options as for :class:`Controller`."""
        from phalanx.config.scenario import Scenario, build, load_scenario

        s = scenario if isinstance(scenario, Scenario) else load_scenario(Path(scenario))
        return cls(build(s), **options)

    # --- ticks ------------------------------------------------------------------------

    def _compiled(self):
        if self._fn is None:
            import jax

            system, params, static = self.built.system, self._params, self._static

            def tick(st, t, poses, vel_in, have_vel, stamps):
                return _tick(system, params, static, st, t, poses, vel_in, have_vel, stamps)

            self._fn = jax.jit(tick)
        return self._fn

    def _poses(self, poses, name="poses") -> np.ndarray:
        p = np.asarray(poses, dtype=float)
        if p.shape != (self.n, 3):
            raise ValueError(f"{name} has shape {p.shape}: give ({self.n}, 3) rows of "
                             "(x [m], y [m], theta [rad]), NaN for a missing robot")
        return p

    def reset(self, poses, t0: float = 0.0) -> None:
        """Start (again) from poses (N, 3) at time t0 [s], at rest; compiles the tick.

        The controller's state is its ``init`` at these poses (as :func:`phalanx.sim.init`
        makes it from the start poses), and the velocity estimates are zero.
        """
        import jax
        import jax.numpy as jnp

        from phalanx.controllers.base import Signals
        from phalanx.model.sensing import true_measurement

        p = self._poses(poses)
        if not np.all(np.isfinite(p)):
            bad = int(np.argmin(np.all(np.isfinite(p), axis=1))) + 1
            raise ValueError(f"reset: robot {bad}'s pose is not finite: every robot needs a "
                             "pose to start from")
        if not math.isfinite(t0):
            raise ValueError(f"reset: t0={t0!r}: give a finite time [s]")
        system = self.built.system
        dt = self.dtype
        plant = jnp.asarray(np.concatenate([p, np.zeros((self.n, 2))], axis=1), dt)
        meas = true_measurement(plant, system.robots.L)
        f, fdot = system.formation.gradient_rate(meas.z, meas.zdot)
        cstate = system.controller.init(meas, Signals(f, fdot))
        zeros = jnp.zeros((self.n, 2), dt)
        self._state = LiveState(
            t=jnp.zeros((), dt), cstate=cstate,
            dcstate=jax.tree.map(jnp.zeros_like, cstate), meas_pose=plant[:, :3],
            meas_t=jnp.full((self.n,), -self.latency, dt), vel=zeros, u=zeros, out=zeros,
            stale_since=jnp.full((self.n,), jnp.inf, dt),
        )
        self.t0 = float(t0)
        self._last_t = float(t0)
        self._zeros = np.zeros((self.n, 2))
        # compile now (the result is dropped: the tick is pure), not at the first tick
        jax.block_until_ready(self._compiled()(self._state, *self._args(0.0, p, None, None)))

    def _args(self, t_rel, p, velocities, stamps):
        # NumPy arrays: the compiled tick takes them as they are (jnp.asarray would
        # dispatch a conversion per argument)
        dt = np.dtype(self.dtype)
        if velocities is None:
            vel, have = self._zeros, False
        else:
            vel = np.asarray(velocities, dtype=float)
            if vel.shape != (self.n, 2):
                raise ValueError(f"velocities has shape {vel.shape}: give ({self.n}, 2) rows "
                                 "of (v [m/s], omega [rad/s])")
            have = True
        if stamps is None:
            st = np.full(self.n, t_rel - self.latency)
        else:
            st = np.asarray(stamps, dtype=float).reshape(-1) - self.t0
            if st.shape != (self.n,):
                raise ValueError(f"stamps has {st.size} entries: give one per robot ({self.n})")
            st = np.where(np.isfinite(st), st, -np.inf)
        return (np.asarray(t_rel, dt), p.astype(dt, copy=False), vel.astype(dt, copy=False),
                np.asarray(have), st.astype(dt, copy=False))

    def __call__(self, t: float, poses, velocities=None, stamps=None) -> np.ndarray:
        """The commands (N, 2) at time t [s] (see ``output``).

        Parameters
        ----------
        t : float
            The tick's time [s], on the clock of :meth:`reset`'s t0; not earlier than the
            last tick's.
        poses : array (N, 3)
            Measured (x [m], y [m], theta [rad]); a row with a NaN: missing.
        velocities : array (N, 2) or None
            Measured (v [m/s], omega [rad/s]); None: estimated by the velocity filter.
        stamps : array (N,) or None
            When each pose was measured [s] (same clock); None: ``t - latency``.

        Returns
        -------
        ndarray (N, 2)
            After the call :attr:`missing` (N,) says which robots had no new measurement
            (dead-reckoned) and :attr:`stale` (N,) which robots' commands are held.
        """
        if self._state is None:
            raise RuntimeError("call reset(poses, t0) before the first tick")
        t = float(t)
        if not math.isfinite(t) or t < self._last_t:
            raise ValueError(f"t={t!r} is before the last tick ({self._last_t!r}) or not "
                             "finite: ticks must come in time order")
        p = self._poses(poses)
        args = self._args(t - self.t0, p, velocities, stamps)
        self._state, out, flags, aux = self._compiled()(self._state, *args)
        self._last_t = t
        flags = np.asarray(flags)
        self.missing, self.stale = flags[0], flags[1]
        self.aux = aux
        return np.asarray(out)

    @property
    def state(self) -> LiveState:
        """The state after the last tick (:class:`LiveState`)."""
        return self._state


# --- the simulator's plant, for testing a live loop ------------------------------------


def plant_advance(system, t, plant, u_cmd, h, substeps: int = 1, d=None):
    """The plant (N, 5) after h [s] under the held command u_cmd (N, 2), as the ``sampled``
    loop advances it (:func:`phalanx.sim.field.finish_step`): RK4 sub-steps of the dynamics
    (8)-(9) with the scenario's actuators (the motors' envelope at every stage and the wheel
    speeds held when a wheel speed limit is set, else the actuators' output at t held) and
    disturbance d (N, 2) or None. Pure; jit it with substeps static. h may change per call.
    """
    from phalanx.model.actuators import apply_actuators, hold_wheel_speeds
    from phalanx.sim.field import Mode, _plant_rate, zero_failed_velocity
    from phalanx.sim.loop import system_features
    from phalanx.sim.rk4 import rk4_step

    feats = system_features(system)
    mode = Mode(feats, "single", rewrites=False)
    motors = feats.actuators and system.actuators.max_wheel_speed is not None
    held = u_cmd if (motors or not feats.actuators) else apply_actuators(
        u_cmd, system.actuators, plant)
    hs = h / substeps

    def pfield(tt, p):
        return _plant_rate(system, mode, tt, p, held, d, motors), None

    p = plant
    for i in range(substeps):
        p, _ = rk4_step(pfield, t + i * hs, p, hs)
        if motors:
            p = hold_wheel_speeds(p, system.actuators)
    if feats.failures:
        p = zero_failed_velocity(system, t + h, p)
    u = apply_actuators(u_cmd, system.actuators, plant) if feats.actuators else u_cmd
    return p, u


# --- a run recorded outside the simulator, as a Result ---------------------------------


def trajectory_of_records(built, t, plant, u_cmd, u=None):
    """A :class:`phalanx.sim.Trajectory` of a run recorded outside the simulator (a live loop,
    a robot's bag): records t (R,) [s], plant (R, N, 5), u_cmd (R, N, 2) [N, N m], u (R, N, 2)
    the inputs that reached the plant (None: u_cmd). F(z) is computed for every record with
    the scenario's formation (at the record's time for a target that changes in time);
    no controller diagnostics, status ok."""
    import jax
    import jax.numpy as jnp

    from phalanx.sim.field import true_potential
    from phalanx.sim.types import STATUS_OK, Trajectory

    dt = built.plant0.dtype
    t = jnp.asarray(t, dt)
    plant = jnp.asarray(plant, dt)
    u_cmd = jnp.asarray(u_cmd, dt)
    u = u_cmd if u is None else jnp.asarray(u, dt)
    system = built.system
    pot = jax.jit(jax.vmap(lambda p, tt: true_potential(system, p, tt)))(plant, t)
    R = t.shape[0]
    return Trajectory(
        t=t, plant=plant, u_cmd=u_cmd, u=u, d=jnp.zeros_like(u), potential=pot, aux={},
        cstate=None, status=jnp.asarray(STATUS_OK, jnp.int32),
        t_fail=jnp.asarray(jnp.inf, dt), robot_fail=jnp.asarray(-1, jnp.int32),
        n_valid=jnp.asarray(R, jnp.int32),
    )


def result_of_records(built, t, plant, u_cmd, u=None, *, extra_attrs: dict | None = None,
                      extra_metrics: dict | None = None):
    """The :class:`~phalanx.io.results.Result` of a recorded run, as ``phalanx run`` makes
    one of a simulated run: its metrics (:func:`phalanx.runner.metrics_of`, without the
    controller-specific keys, which need the controller's diagnostics) and its dataset
    (:func:`phalanx.io.results.trajectory_to_dataset`). Arguments as for
    :func:`trajectory_of_records`; extra_attrs go to the dataset's attributes and
    extra_metrics into the metrics."""
    from phalanx.io.results import Result, trajectory_to_dataset
    from phalanx.runner import metrics_of

    traj = trajectory_of_records(built, t, plant, u_cmd, u)
    metrics = metrics_of(built, traj, extra=False)
    if extra_metrics:
        metrics.update(extra_metrics)
    ds = trajectory_to_dataset(traj, built, metrics, extra_attrs)
    return Result(ds, metrics)


def input_of_velocities(t, plant, m, J):
    """The inputs (R, N, 2) that moved the recorded velocities, by (8)-(9) inverted:
    ``F_k = m (v_{k+1} - v_k) / (t_{k+1} - t_k)``, ``tau_k = J (omega_{k+1} - omega_k) / (...)``
    (the mean input over each interval: exact for an input held over it); the last record
    keeps the one before it. m, J: (N,) [kg, kg m^2]."""
    t = np.asarray(t, float)
    plant = np.asarray(plant, float)
    h = np.diff(t)[:, None]
    F = np.asarray(m, float) * np.diff(plant[:, :, 3], axis=0) / h
    tau = np.asarray(J, float) * np.diff(plant[:, :, 4], axis=0) / h
    u = np.stack([F, tau], axis=-1)
    return np.concatenate([u, u[-1:]], axis=0)


def bag_scenario(formation: str, n: int, poses, period: float, duration: float, name: str,
                 *, preset: str = "turtlebot3_burger", radius: float = 1.0):
    """The scenario of a recorded run of n robots: ``formation`` is a scenario TOML file
    (its robots, formation, controller, safety and outputs; its count must be n) or a shape
    name (``[formation] shape``, with ``radius`` [m] and the robot ``preset``). The start
    poses (n, 3) are the recording's, the simulation a sampled loop of ``period`` [s] over
    ``duration`` [s]; events and noise are the recording's own, so none are added."""
    from phalanx.config.scenario import load_scenario_dict, scenario_from_dict
    from phalanx.io.bags import BagError

    path = Path(formation)
    if path.suffix == ".toml" or path.exists():
        data = load_scenario_dict(path)
        robots = dict(data.get("robots") or {})
        count = robots.get("count")
        if count != n:
            raise BagError(f"--formation {formation}: robots.count = {count} but the bag has "
                           f"{n} robots: pick {count} of them with --robots, or give a "
                           f"scenario for {n}")
        robots.pop("random", None)
        source = str(path)
    else:
        from phalanx.config.scenario import Formation

        try:
            Formation.model_validate({"shape": formation, "radius": radius})
        except Exception:  # noqa: BLE001 - not a shape: one line
            raise BagError(f"--formation {formation}: neither a scenario file nor a shape name "
                           "(hexagon, polygon, line, ...): give a .toml file or a shape"
                           ) from None
        data = {"formation": {"shape": formation, "radius": radius},
                "controller": {"kind": "kinematic"}}
        robots = {"count": n, "preset": preset}
        source = f"shape {formation}"
    robots["poses"] = [[float(a), float(b), float(c)] for a, b, c in np.asarray(poses)]
    data = {k: v for k, v in data.items() if k not in ("failures", "disturbances", "sensing")}
    data["robots"] = robots
    data["name"] = name
    data["description"] = f"recorded run {name} against {source}"
    data["simulation"] = {"loop": "sampled", "dt": float(period), "duration": float(duration),
                          "substeps": 1, "record_every": 1}
    return scenario_from_dict(data, source)


def result_of_bag(bag, formation: str, *, topics=None, robots=None, clock: str = "header",
                  rate: float | None = None, preset: str = "turtlebot3_burger",
                  radius: float = 1.0):
    """The :class:`~phalanx.io.results.Result` of a recorded run (a rosbag2), as
    ``phalanx run`` makes one of a simulated run (:func:`result_of_records`).

    The robots' tracks (:func:`phalanx.io.bags.read_tracks`) are put on one clock at
    ``rate`` [Hz] (None: the slowest pose topic's; :func:`phalanx.io.bags.resample`), the
    scenario is :func:`bag_scenario` of ``formation``; the inputs (F, tau) are the bag's
    Wrench topics (held) where every robot has one, else those that moved the recorded
    velocities (:func:`input_of_velocities`, with the scenario's m, J).
    The commanded twists are kept as ``cmd_v``, ``cmd_omega`` (time, robot); the gaps and
    clock jumps found are the attribute ``bag_gaps`` (JSON) and the metrics ``bag_gaps``
    (count) and ``bag_span_s``. Returns (Result, Tracks).
    """
    import json

    from phalanx.config.scenario import build
    from phalanx.io.bags import read_tracks, resample
    from phalanx.io.results import _variable

    tracks = read_tracks(bag, topics=topics, robots=robots, clock=clock)
    if rate is not None and not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"--rate {rate}: give a rate > 0 [Hz]")
    rs = resample(tracks, None if rate is None else 1.0 / rate)
    n = rs.plant.shape[1]
    duration = rs.period * (len(rs.t) - 1)
    name = Path(bag).name or "bag"
    s = bag_scenario(formation, n, rs.plant[0, :, :3], rs.period, duration, name,
                     preset=preset, radius=radius)
    built = build(s)
    if rs.wrenches is not None:  # the inputs as recorded
        u = rs.wrenches
    else:
        m, J, _ = s.robots.parameters()
        u = input_of_velocities(rs.t, rs.plant, m, J)
    attrs = {"source": "rosbag2", "bag": str(bag), "bag_t0": rs.t0,
             "bag_robots": json.dumps(tracks.robots),
             "bag_topics": json.dumps({k: tr.topic for k, tr in tracks.poses.items()}),
             "bag_gaps": json.dumps(tracks.gaps)}
    res = result_of_records(built, rs.t, rs.plant, u, u, extra_attrs=attrs,
                            extra_metrics={"bag_gaps": len(tracks.gaps),
                                           "bag_span_s": float(duration)})
    if rs.commands is not None:
        res.dataset["cmd_v"] = _variable(("time", "robot"), rs.commands[:, :, 0],
                                         {"units": "m/s", "long_name": "commanded speed"})
        res.dataset["cmd_omega"] = _variable(("time", "robot"), rs.commands[:, :, 1],
                                             {"units": "rad/s",
                                              "long_name": "commanded turn rate"})
    return res, tracks


__all__ = ["OUTPUTS", "Controller", "LiveState", "arc_velocity", "bag_scenario",
           "input_of_velocities", "plant_advance", "predict_pose", "result_of_bag",
           "result_of_records", "trajectory_of_records"]
