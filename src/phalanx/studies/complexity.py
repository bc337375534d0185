"""Fig. 2 of the paper, reproduced and measured: controller complexity against swarm size N.

Section 4.2 compares the adaptation rules each robot needs: the proposed controller's
fuzzy approximators use the robot's own position, velocity and heading (Table 3: 21 rules
for H_hat and 3 for G_hat, whatever N is), while the adaptive fuzzy SMC of [34], with two
membership functions for each of z_x, z_y, z'_x, z'_y of every robot, needs 8N rules per
robot. This module counts both from the controllers as built (the shapes of their adapted
parameters, not a formula) and measures their compiled ``step`` time per control step on
the same swarm states, for N = 2 ... 512.

What is timed: one call of ``controller.step(t, state, meas, signals)`` for the whole
swarm, jit-compiled, after a warm-up call, median over repeats, ``block_until_ready``
included. The formation gradient and its rate (f, f'), which every controller needs and
which costs O(N^2) for the complete graph, is timed on its own and reported beside them.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import numpy as np

DEFAULT_NS = (2, 4, 8, 16, 32, 64, 128, 256, 512)
PROPOSED = "adaptive_fuzzy_hinf"
SMC = "fuzzy_smc"


def _swarm(n: int, seed: int, dtype):
    """Measurement and formation signals of n robots at random states (polygon targets)."""
    import jax
    import jax.numpy as jnp

    from phalanx.controllers.base import Signals
    from phalanx.model.formations import distance_table, polynomial_formation, regular_polygon
    from phalanx.model.sensing import true_measurement

    rng = np.random.default_rng(seed)
    radius = max(1.0, n / (2 * np.pi) * 0.5)  # about 0.5 m between neighbours
    plant = np.concatenate([
        rng.uniform(-radius, radius, (n, 2)), rng.uniform(-np.pi, np.pi, (n, 1)),
        rng.normal(0, 0.1, (n, 2)),
    ], axis=1)
    form = polynomial_formation(distance_table(regular_polygon(n, radius)), dtype=dtype)

    @jax.jit
    def signals_of(p):
        meas = true_measurement(p, jnp.full((n,), 0.1, dtype))
        return meas, Signals(*form.gradient_rate(meas.z, meas.zdot))

    meas, signals = signals_of(jnp.asarray(plant, dtype))
    return meas, signals, form


def _build(kind: str, n: int, dtype):
    from phalanx.config.controllers import parse_controller

    cfg = parse_controller({"kind": kind})
    return cfg.build(m_true=np.full(n, 0.2), J_true=np.full(n, 1.0), L=np.full(n, 0.1), n=n,
                     dtype=dtype)


def rules_per_robot(kind: str, controller, state) -> tuple[int, int]:
    """(adaptation rules, adapted scalars) of one robot, read off the built controller."""
    if kind == PROPOSED:
        rules = int(controller.h_basis.n_rules + controller.g_basis.n_rules)
        scalars = int(np.prod(state.phi_H.shape[1:]) + np.prod(state.phi_G.shape[1:]))
        return rules, scalars
    if kind == SMC:
        return int(state.shape[1]), int(np.prod(state.shape[1:]))
    raise ValueError(f"kind={kind!r}: use {PROPOSED!r} or {SMC!r}")


def _time_call(fn, args, repeats: int, min_time: float) -> float:
    """Median wall time [s] of fn(*args) after one warm-up call (blocking on the result)."""
    import jax

    jax.block_until_ready(fn(*args))
    times = []
    t_total = 0.0
    while len(times) < repeats or (t_total < min_time and len(times) < 50 * repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        dt = time.perf_counter() - t0
        times.append(dt)
        t_total += dt
    return float(np.median(times))


def available_kinds() -> list[str]:
    from phalanx.config.controllers import CONFIGS

    return [k for k in (PROPOSED, SMC) if k in CONFIGS]


def complexity_study(
    ns=DEFAULT_NS, *, repeats: int = 20, min_time: float = 0.2, seed: int = 0,
    dtype: str = "float64", progress=None,
) -> dict:
    """Rules per robot and measured step time for each N (see the module docstring).

    Returns {"ns", "rows": [{"n", "<kind>_rules", "<kind>_scalars", "<kind>_step_s",
    "<kind>_step_per_robot_s", "gradient_s"}], "kinds", "device", ...}.
    """
    import jax
    import jax.numpy as jnp

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    dt = jnp.float64 if dtype == "float64" else jnp.float32
    kinds = available_kinds()
    say = progress or (lambda msg: None)
    rows = []
    for n in ns:
        meas, signals, form = _swarm(int(n), seed, dt)
        row = {"n": int(n)}
        grad = jax.jit(form.gradient_rate)
        row["gradient_s"] = _time_call(grad, (meas.z, meas.zdot), repeats, min_time)
        for kind in kinds:
            ctrl = _build(kind, int(n), dt)
            state = ctrl.init(meas, signals)
            rules, scalars = rules_per_robot(kind, ctrl, state)
            step = jax.jit(lambda c, t, s, m, g: c.step(t, s, m, g)[:2])
            t_step = _time_call(step, (ctrl, jnp.asarray(0.0, dt), state, meas, signals),
                                repeats, min_time)
            row.update({f"{kind}_rules": rules, f"{kind}_scalars": scalars,
                        f"{kind}_step_s": t_step, f"{kind}_step_per_robot_s": t_step / n})
        say(f"N = {n}: " + ", ".join(
            f"{k} {row[k + '_rules']} rules, {row[k + '_step_s'] * 1e6:.0f} us" for k in kinds))
        rows.append(row)
    dev = jax.devices()[0]
    return {
        "ns": [int(n) for n in ns], "kinds": kinds, "rows": rows, "dtype": dtype,
        "device": _device_text(dev),
        "cpu": platform.processor() or platform.machine(), "repeats": repeats,
        "jax_version": jax.__version__,
    }


def _us(x: float) -> str:
    return f"{x * 1e6:.1f}" if x < 1e-2 else f"{x * 1e6:.0f}"


def complexity_markdown(res: dict) -> str:
    kinds = res["kinds"]
    names = {PROPOSED: "proposed (adaptive fuzzy H-inf)", SMC: "fuzzy SMC after [34]"}
    head = ["N"]
    for k in kinds:
        head += [f"{names[k]}: rules/robot", "adapted scalars/robot"]
    for k in kinds:
        head += [f"{names[k]}: step [us]", "per robot [us]"]
    head += ["f, f' (shared) [us]"]
    lines = [
        "# Fig. 2: adaptation rules per robot and controller time per step against N", "",
        (f"Rules counted from the built controllers; times: median of >= {res['repeats']} "
        f"jit-compiled `step` calls for the whole swarm on {res['device']} "
        f"({res['cpu']}, {res['dtype']}, JAX {res['jax_version']})."), "",
        "| " + " | ".join(head) + " |", "|" + "---|" * len(head),
    ]
    for r in res["rows"]:
        cells = [str(r["n"])]
        for k in kinds:
            cells += [str(r[f"{k}_rules"]), str(r[f"{k}_scalars"])]
        for k in kinds:
            cells += [_us(r[f"{k}_step_s"]), _us(r[f"{k}_step_per_robot_s"])]
        cells.append(_us(r["gradient_s"]))
        lines.append("| " + " | ".join(cells) + " |")
    if PROPOSED in kinds and SMC in kinds and len(res["rows"]) >= 2:
        a, b = res["rows"][0], res["rows"][-1]
        grow = b["n"] / a["n"]
        lines += [
            "",
            (f"From N = {a['n']} to {b['n']} ({grow:g}x): rules per robot "
            f"{a[PROPOSED + '_rules']} -> {b[PROPOSED + '_rules']} (proposed) and "
            f"{a[SMC + '_rules']} -> {b[SMC + '_rules']} (8N, fuzzy SMC); swarm step time "
            f"x{b[PROPOSED + '_step_s'] / a[PROPOSED + '_step_s']:.1f} (proposed) and "
            f"x{b[SMC + '_step_s'] / a[SMC + '_step_s']:.1f} (fuzzy SMC)."),
        ]
    return "\n".join(lines) + "\n"


def _device_text(dev) -> str:
    """A JAX device as a person names it: ``CPU (x86_64, 2 cores)``, ``GPU (NVIDIA H100)``."""
    import os

    kind = str(getattr(dev, "device_kind", "") or "")
    name = dev.platform.upper()
    if dev.platform == "cpu":
        return f"{name} ({platform.machine()}, {os.cpu_count()} cores)"
    return f"{name} ({kind})" if kind and kind.lower() != dev.platform else name


def complexity_figure(res: dict, path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from phalanx.io.plotting import STYLE

    path = Path(path)
    ns = np.asarray([r["n"] for r in res["rows"]])
    labels = {PROPOSED: "proposed (adaptive fuzzy H-inf)", SMC: "adaptive fuzzy SMC [34]"}
    colors = {PROPOSED: "C0", SMC: "C3"}
    with plt.rc_context(STYLE):
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10.5, 5.0))
        for k in res["kinds"]:
            a1.loglog(ns, [r[f"{k}_rules"] for r in res["rows"]], "o-", base=2,
                      color=colors[k], label=labels[k])
            a2.loglog(ns, [r[f"{k}_step_s"] * 1e6 for r in res["rows"]], "o-",
                      color=colors[k], label=labels[k] + ": swarm step")
            a2.loglog(ns, [r[f"{k}_step_per_robot_s"] * 1e6 for r in res["rows"]], "o:",
                      color=colors[k], alpha=0.6, label=labels[k] + ": per robot")
        a1.loglog(ns, 8 * ns, "k--", lw=0.8, base=2, label="8N")
        a2.loglog(ns, [r["gradient_s"] * 1e6 for r in res["rows"]], "s--", color="0.5",
                  label="f, f' (shared by all)")
        a1.set_xlabel("swarm size N [robots]")
        a1.set_ylabel("adaptation rules per robot [count]")
        a1.set_title("(a) adaptation rules per robot (Sect. 4.2)")
        a1.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2)
        a2.set_xlabel("swarm size N [robots]")
        a2.set_ylabel("controller time per step [µs]")
        a2.set_title(f"(b) measured step time ({res['device']})")
        a2.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2)
        fig.suptitle("Fig. 2: computational complexity against swarm size", fontsize=11)
        fig.tight_layout()
        fig.savefig(path, bbox_inches="tight")
        plt.close(fig)
    return path


def write_complexity(res: dict, out: str | Path, fmt: str = "png") -> list[Path]:
    """complexity.png (or fmt), complexity.md and complexity.json into out."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "complexity.json").write_text(json.dumps(res, indent=2) + "\n")
    (out / "complexity.md").write_text(complexity_markdown(res))
    fig = complexity_figure(res, out / f"complexity.{fmt}")
    return [fig, out / "complexity.md", out / "complexity.json"]
