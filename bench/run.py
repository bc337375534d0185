#!/usr/bin/env python
"""phalanx benchmarks: ``python bench/run.py [--only NAME[,NAME...]] [--json] [--quick]``.

Runs every benchmark (or the named ones) and prints a table, or with ``--json`` one JSON
object holding every figure. Each figure is the median over repeats after warm-up; its
spread (quartiles, min, max, repeats) is under ``spread``. Timings that are compared are
measured alternately in the same process (phalanx and the C loop take turns), so that the
load of a shared machine hits both alike. See bench/README.md.

Benchmarks (``--only``): example1, cold, example2, sweep, batch, scaling, numpy, float32,
safety, qp, live, env, stream.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
BUILD = HERE / "build"
sys.path.insert(0, str(HERE))

import jax
import jax.numpy as jnp
import numpy as np

import phalanx.sim as sim

# phalanx's XLA:CPU options, before anything runs on JAX's backend (as the command line)
sim.configure_xla_cpu()
from phalanx.controllers import FeedbackLinearization
from phalanx.model.actuators import ideal_actuators
from phalanx.model.events import no_disturbance, no_failures
from phalanx.model.formations import (
    distance_table,
    lattice_points,
    polynomial_formation,
    regular_polygon,
    sparse_formation,
)
from phalanx.model.robots import RobotParams
from phalanx.model.sensing import sensing_from_snr

jax.config.update("jax_enable_x64", True)

PAPER_POSES = np.array(
    [[0.6, -0.8, 0.3], [0.9, 0.4, 2.0], [-1.0, 1.0, -0.8],
     [-0.5, -0.2, 1.2], [0.1, 0.9, -2.5], [-0.7, -0.9, 0.5]]
)
STEPS = 3000  # 30 s at 0.01 s
DT = 0.01

FIGURES: dict = {}
SPREAD: dict = {}
NOTES: dict = {}
UNITS: dict = {}


# --- helpers ----------------------------------------------------------------------


def summary(xs) -> dict:
    a = np.asarray(xs, float)
    return {
        "median": float(np.median(a)), "q25": float(np.percentile(a, 25)),
        "q75": float(np.percentile(a, 75)), "min": float(a.min()), "max": float(a.max()),
        "n": int(a.size),
    }


def put(key, samples_or_value, unit="", note=""):
    """Record a figure: a list of samples (median + spread) or a single value."""
    if isinstance(samples_or_value, (list, tuple, np.ndarray)):
        s = summary(samples_or_value)
        FIGURES[key] = s["median"]
        SPREAD[key] = s
    else:
        FIGURES[key] = samples_or_value
    if unit:
        UNITS[key] = unit
    if note:
        NOTES[key] = note


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def block(x):
    jax.block_until_ready(x)
    return x


class PeakRSS:
    """The peak resident memory [MB] of this process while the ``with`` block runs (the
    current RSS from /proc/self/statm, sampled every 2 ms by a thread; ru_maxrss where
    /proc is missing, which is the peak since the process started)."""

    def __enter__(self):
        import threading

        self.peak = self._now()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    @staticmethod
    def _now() -> float:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
        except (OSError, ValueError):
            import resource

            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    def _sample(self):
        while not self._stop.wait(0.002):
            self.peak = max(self.peak, self._now())

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._now())


def timed(fn, repeats, warmup=1):
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def build_example1(dtype=jnp.float64, poses=PAPER_POSES):
    """Example I from the core modules: (System, plant0)."""
    n = poses.shape[0]
    ones = jnp.ones(n, dtype)
    rob = RobotParams(0.2 * ones, 1.0 * ones, 0.1 * ones)
    form = polynomial_formation(distance_table(regular_polygon(n)), dtype=dtype)
    ctrl = FeedbackLinearization(
        jnp.asarray(15.0, dtype), jnp.asarray(4.0, dtype), rob.m, rob.J, rob.L, "paper"
    )
    system = sim.System(
        rob, form, ctrl, sensing_from_snr(None, dtype), no_disturbance(n, dtype),
        no_failures(n, dtype), ideal_actuators(n, dtype),
    )
    plant0 = jnp.asarray(np.concatenate([poses, np.zeros((n, 2))], axis=1), dtype)
    return system, plant0


def build_example2():
    """Example II from examples/paper/example2.toml: (System, plant0, key, cfg) or raises."""
    from phalanx.config.scenario import build, load_scenario

    s = load_scenario(str(ROOT / "examples" / "paper" / "example2.toml"))
    b = build(s)
    return b.system, b.plant0, b.key, b.cfg


def example2_or_skip():
    try:
        import phalanx.controllers.adaptive_fuzzy  # noqa: F401

        return build_example2()
    except Exception as e:  # noqa: BLE001 - not written yet, or its scenario support missing
        msg = ("example2 skipped: the adaptive fuzzy controller is not usable yet "
               f"({type(e).__name__}: {e})")
        log(msg)
        NOTES["example2"] = msg
        return None


def c_library():
    """Compile bench/c_loop.c with gcc -O2 into bench/build/ and load it."""
    BUILD.mkdir(exist_ok=True)
    lib = BUILD / "libc_loop.so"
    src = HERE / "c_loop.c"
    if not lib.exists() or lib.stat().st_mtime < src.stat().st_mtime:
        cc = shutil.which("gcc") or shutil.which("cc")
        if cc is None:
            raise RuntimeError("no C compiler (gcc) to build bench/c_loop.c")
        subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(lib), str(src), "-lm"], check=True)
    so = ctypes.CDLL(str(lib))
    so.c_loop_run.restype = ctypes.c_double
    so.c_loop_run.argtypes = [ctypes.c_int, ctypes.c_double] + [ctypes.c_void_p] * 3
    return so


def final_shape_error(plant, L, target):
    """Largest |d_ij - target_ij| [m] over all pairs of the final look-ahead points."""
    p = np.asarray(plant, float)
    z = p[:, :2] + np.asarray(L, float)[:, None] * np.stack([np.cos(p[:, 2]), np.sin(p[:, 2])], 1)
    return float(np.max(np.abs(distance_table(z) - distance_table(target))))


# --- benchmarks -------------------------------------------------------------------


def bench_example1(args):
    """Example I, 30 s at 0.01 s, continuous loop: phalanx (compiled) and the C loop,
    alternately."""
    system, plant0 = build_example1()
    cfg = sim.SimConfig(dt=DT, n_records=STEPS)
    key = jax.random.PRNGKey(0)
    try:
        so = c_library()
    except (OSError, RuntimeError, subprocess.CalledProcessError) as e:
        NOTES["example1_c_loop_s"] = f"C loop not built ({e}): no comparison"
        log(NOTES["example1_c_loop_s"])
        ts = timed(lambda: block(sim.simulate_jit(system, plant0, key, cfg)),
                   10 if args.quick else 40, 3)
        put("example1_steady_s", ts, "s",
            "one 30 s run after compilation (simulate_jit), wall clock")
        return
    rec_plant = np.empty((STEPS + 1, 6, 5))
    rec_u = np.empty((STEPS + 1, 6, 2))
    y_end = np.empty(6 * 7)

    def run_c():
        return so.c_loop_run(STEPS, DT, rec_plant.ctypes.data, rec_u.ctypes.data, y_end.ctypes.data)

    def run_phalanx():
        return block(sim.simulate_jit(system, plant0, key, cfg))

    tr = run_phalanx()
    f_c = run_c()
    dev = float(np.max(np.abs(np.asarray(tr.plant) - rec_plant)))
    put("example1_c_max_state_difference", dev, "m, rad, m/s, rad/s",
        "largest difference between phalanx's and the C loop's recorded states")
    put("example1_final_potential", float(tr.potential[-1]))
    put("example1_c_final_potential", float(f_c))
    reps = 10 if args.quick else 40
    for _ in range(3):
        run_phalanx()
        run_c()
    tp, tc, cp, cc = [], [], [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        run_phalanx()
        t1, c1 = time.perf_counter(), time.process_time()
        run_c()
        t2, c2 = time.perf_counter(), time.process_time()
        tp.append(t1 - t0)
        tc.append(t2 - t1)
        cp.append(c1 - c0)
        cc.append(c2 - c1)
    put("example1_steady_s", tp, "s", "one 30 s run after compilation (simulate_jit), wall clock")
    put("example1_c_loop_s", tc, "s",
        "the same maths as a plain C loop (gcc -O2), same process, wall")
    put("example1_steady_cpu_s", cp, "s", "CPU time of the process for one run (all threads)")
    put("example1_c_loop_cpu_s", cc, "s", "CPU time of one C run")
    put("example1_vs_c_ratio", float(np.median(cp) / np.median(cc)), "x",
        "CPU time, phalanx / C (target <= 2); wall-clock time is skewed by other processes")
    put("example1_vs_c_ratio_wall", float(np.median(tp) / np.median(tc)), "x",
        "wall clock, phalanx / C")
    put("example1_vs_c_ratio_per_pair", [a / b for a, b in zip(cp, cc, strict=True)], "x",
        "CPU-time ratio of each alternate pair")
    put("example1_robot_steps_per_s", 6 * STEPS / float(np.median(tp)), "robot-steps/s")
    put("example1_us_per_step", 1e6 * float(np.median(cp)) / STEPS, "us", "CPU time per step")


COLD_SCRIPT = r"""
import time
t0 = time.perf_counter()
import phalanx.sim as sim
sim.configure_xla_cpu()
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np
from phalanx.model.actuators import ideal_actuators
from phalanx.controllers import FeedbackLinearization
from phalanx.model.events import no_disturbance, no_failures
from phalanx.model.formations import distance_table, polynomial_formation, regular_polygon
from phalanx.model.robots import RobotParams
from phalanx.model.sensing import sensing_from_snr
P = np.array([[0.6, -0.8, 0.3], [0.9, 0.4, 2.0], [-1.0, 1.0, -0.8],
              [-0.5, -0.2, 1.2], [0.1, 0.9, -2.5], [-0.7, -0.9, 0.5]])
o = jnp.ones(6)
rob = RobotParams(0.2 * o, 1.0 * o, 0.1 * o)
system = sim.System(rob, polynomial_formation(distance_table(regular_polygon(6))),
    FeedbackLinearization(jnp.asarray(15.0), jnp.asarray(4.0), rob.m, rob.J, rob.L, "paper"),
    sensing_from_snr(None), no_disturbance(6), no_failures(6), ideal_actuators(6))
plant0 = jnp.asarray(np.concatenate([P, np.zeros((6, 2))], 1))
tr = sim.simulate_jit(system, plant0, jax.random.PRNGKey(0), sim.SimConfig(dt=0.01, n_records=3000))
jax.block_until_ready(tr)
print(time.perf_counter() - t0, float(tr.potential[-1]))
"""


def _cold_env(cache_dir=None):
    env = dict(os.environ)
    for k in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
        env.pop(k, None)
    if cache_dir:
        env["JAX_COMPILATION_CACHE_DIR"] = str(cache_dir)
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
        env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    return env


def bench_cold(args):
    """Example I cold: a new Python process, import, compile, run (no compilation cache)."""
    reps = 2 if args.quick else 3
    wall, inner = [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = subprocess.run([sys.executable, "-c", COLD_SCRIPT], capture_output=True, text=True,
                             env=_cold_env(), cwd=ROOT, check=True)
        wall.append(time.perf_counter() - t0)
        inner.append(float(out.stdout.split()[0]))
    put("example1_cold_s", wall, "s", "new process: Python start, import, compile, one run")
    put("example1_cold_in_process_s", inner, "s", "the same from the first import on")
    with tempfile.TemporaryDirectory() as cache:
        subprocess.run([sys.executable, "-c", COLD_SCRIPT], capture_output=True,
                       env=_cold_env(cache), cwd=ROOT, check=True)
        cached = []
        for _ in range(reps):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", COLD_SCRIPT], capture_output=True,
                           env=_cold_env(cache), cwd=ROOT, check=True)
            cached.append(time.perf_counter() - t0)
    put("example1_cold_cached_s", cached, "s", "cold, with JAX's persistent compilation cache warm")
    exe = shutil.which("phalanx")
    if exe is None:
        NOTES["phalanx_run_cold_s"] = "no phalanx executable on PATH"
        return
    toml = ROOT / "examples" / "paper" / "example1.toml"

    def cli_runs(env, n):
        runs = []
        for _ in range(n):
            with tempfile.TemporaryDirectory() as out:
                t0 = time.perf_counter()
                r = subprocess.run([exe, "run", str(toml), "-q", "-o", out], capture_output=True,
                                   text=True, env=env, cwd=ROOT, check=False)
                runs.append(time.perf_counter() - t0)
                if r.returncode != 0:
                    NOTES["phalanx_run_cold_s"] = f"phalanx run failed: {r.stderr.strip()[-300:]}"
                    return None
        return runs

    # first run ever: no compilation cache (the CLI's own cache switched off)
    for name, scenario, what in (
        ("phalanx_run_cold_s", "example1",
         "`phalanx run examples/paper/example1.toml` in a new process, no compilation cache "
         "(writes result.nc, metrics, 7 figures, animation preview, report); target < 5"),
        ("phalanx_run_example2_cold_s", "example2",
         "the same for examples/paper/example2.toml (the adaptive controller, the H-infinity "
         "criterion); target < 5"),
    ):
        toml = ROOT / "examples" / "paper" / f"{scenario}.toml"
        runs = cli_runs(dict(_cold_env(), PHALANX_COMPILE_CACHE="0"), reps)
        if runs is None:
            return
        put(name, runs, "s", what)
    toml = ROOT / "examples" / "paper" / "example1.toml"
    with tempfile.TemporaryDirectory() as cache:
        env = dict(_cold_env(), PHALANX_CACHE_DIR=cache)
        if cli_runs(env, 1) is None:  # fills the CLI's compilation cache
            return
        runs = cli_runs(env, reps)
    if runs is not None:
        put("phalanx_run_cached_s", runs, "s",
            "the same with the CLI's persistent compilation cache warm (any run after the "
            "first with the same shapes)")


def bench_example2(args):
    """Example II (adaptive fuzzy H-infinity), 30 s at 0.01 s, continuous loop, and Example I
    alternately (their ratio in the same run)."""
    ex = example2_or_skip()
    if ex is None:
        return
    system, plant0, key, cfg = ex
    t0 = time.perf_counter()
    tr = block(sim.simulate_jit(system, plant0, key, cfg))
    put("example2_first_call_s", time.perf_counter() - t0, "s", "compilation and one run")
    system1, plant1 = build_example1()
    cfg1 = sim.SimConfig(dt=DT, n_records=STEPS)
    key1 = jax.random.PRNGKey(0)

    def run2():
        return block(sim.simulate_jit(system, plant0, key, cfg))

    def run1():
        return block(sim.simulate_jit(system1, plant1, key1, cfg1))

    for _ in range(2):
        run2()
        run1()
    reps = 5 if args.quick else 15
    t2, t1, c2, c1 = [], [], [], []
    for _ in range(reps):  # alternately, so that the machine's load hits both alike
        w0, p0 = time.perf_counter(), time.process_time()
        run2()
        w1, p1 = time.perf_counter(), time.process_time()
        run1()
        w2, p2 = time.perf_counter(), time.process_time()
        t2.append(w1 - w0)
        t1.append(w2 - w1)
        c2.append(p1 - p0)
        c1.append(p2 - p1)
    put("example2_steady_s", t2, "s", "one 30 s run after compilation, wall clock")
    put("example2_example1_steady_s", t1, "s",
        "Example I (30 s, simulate_jit) measured alternately with Example II, wall clock")
    put("example2_vs_example1_ratio", [a / b for a, b in zip(t2, t1, strict=True)], "x",
        "Example II / Example I per alternate pair, wall clock (goal <= 3)")
    put("example2_vs_example1_ratio_cpu", [a / b for a, b in zip(c2, c1, strict=True)], "x",
        "the same in CPU time of the process")
    put("example2_final_potential", float(tr.potential[-1]))
    put("example2_robot_steps_per_s", 6 * STEPS / float(np.median(t2)), "robot-steps/s")


def _stack(system, b):
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), system)


def _batch_poses(b, seed=0):
    rng = np.random.default_rng(seed)
    p = np.concatenate([PAPER_POSES, np.zeros((6, 2))], 1)[None]
    noise = np.concatenate([rng.uniform(-0.05, 0.05, (b, 6, 3)), np.zeros((b, 6, 2))], 2)
    return p + noise


BATCH_SIZES = (1, 4, 16, 64, 256, 1024, 4096)
BATCH_CFG = sim.SimConfig(dt=DT, n_records=30, record_every=100)  # 30 s, a record per second


def _batch_throughput(system, plant_b, cfg, sizes, reps, label):
    best = (0.0, None)
    table = {}
    for b in sizes:
        sb = _stack(system, b)
        p0 = jnp.asarray(plant_b[:b])
        keys = jax.random.split(jax.random.PRNGKey(1), b)
        t0 = time.perf_counter()
        out = block(sim.simulate_batch(sb, p0, keys, cfg))
        first = time.perf_counter() - t0
        r = reps if b < 1024 else max(1, reps // 2)
        ts = timed(lambda sb=sb, p0=p0, keys=keys: block(sim.simulate_batch(sb, p0, keys, cfg)),
                   r, 0)
        rate = b * 6 * cfg.n_steps / float(np.median(ts))
        ok = int(np.sum(np.asarray(out.status) == 0))
        table[str(b)] = {"s": float(np.median(ts)), "robot_steps_per_s": rate,
                         "first_call_s": first, "ok": ok}
        SPREAD[f"{label}_batch{b}_s"] = summary(ts)
        log(f"  {label} batch {b:5d}: {np.median(ts):8.3f} s  "
            f"{rate / 1e6:7.2f} M robot-steps/s  ({ok}/{b} ok)")
        if rate > best[0]:
            best = (rate, b)
    return table, best


BATCH2_SCRIPT = r"""
import json, sys
sys.path.insert(0, {here!r})
import phalanx.sim as sim
sim.configure_xla_cpu(devices=2)
import run as bench
import jax
print(json.dumps(bench.batch_two_devices({sizes!r}, {reps!r})))
"""


def batch_two_devices(sizes, reps):
    """(In a process started with two CPU devices.) Example I batches split over both."""
    assert len(jax.devices()) == 2, jax.devices()
    system, _ = build_example1()
    plant_b = _batch_poses(max(sizes))
    table, best = _batch_throughput(system, plant_b, BATCH_CFG, sizes, reps, "example1_2dev")
    return {"table": table, "best": best,
            "spread": {k: v for k, v in SPREAD.items() if "2dev" in k}}


def _sizes(text, default):
    return [int(x) for x in text.split(",")] if text else list(default)


def bench_batch(args):
    """Batches of N = 6 runs (vmap), 30 s each; robot-steps per second per batch size."""
    sizes = _sizes(args.batch_sizes, BATCH_SIZES[:-1] if args.quick else BATCH_SIZES)
    reps = 2 if args.quick else 3
    system, _ = build_example1()
    plant_b = _batch_poses(max(sizes))
    table, (rate, b) = _batch_throughput(system, plant_b, BATCH_CFG, sizes, reps, "example1")
    put("batch_1dev_robot_steps_per_s", rate, "robot-steps/s",
        f"Example I, best batch ({b}), one device, lanes (the default path)")
    put("batch_best_size", b)
    FIGURES["example1_batch_table"] = table
    # the same with vmap (batch on the leading axis), the path before lanes, in this run
    vsizes = [x for x in sizes if x <= 1024]
    vtable, (vrate, vb) = _batch_throughput(system, plant_b, BATCH_CFG._replace(lanes=False),
                                            vsizes, reps, "example1_vmap")
    put("batch_vmap_robot_steps_per_s", vrate, "robot-steps/s",
        f"Example I, best batch ({vb}), one device, vmap (SimConfig.lanes = False)")
    put("lanes_speedup_vs_vmap", rate / vrate, "x",
        "best lanes batch / best vmap batch, one device")
    FIGURES["example1_batch_vmap_table"] = vtable
    # the same split over two CPU devices (one per core), in a process that has two
    if jax.default_backend() != "cpu":
        NOTES["batch_2dev"] = "not run: the backend is " + jax.default_backend()
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    big = [s for s in sizes if s >= 16] if jax.default_backend() == "cpu" else []
    r = subprocess.run(
        [sys.executable, "-c", BATCH2_SCRIPT.format(here=str(HERE), sizes=big, reps=reps)],
        capture_output=True, text=True, env=env, cwd=ROOT, check=False,
    )
    best, where = rate, "one device"
    if r.returncode == 0 and big:
        res = json.loads(r.stdout.strip().splitlines()[-1])
        FIGURES["example1_batch_2dev_table"] = res["table"]
        SPREAD.update(res.get("spread", {}))
        put("batch_2dev_robot_steps_per_s", res["best"][0], "robot-steps/s",
            f"Example I, best batch ({res['best'][1]}) split over 2 CPU devices (one per core)")
        if res["best"][0] > best:
            best, where = res["best"][0], f"2 CPU devices, batch {res['best'][1]}"
    elif big:
        NOTES["batch_2dev"] = f"two-device run failed: {r.stderr.strip()[-400:]}"
    put("batch_robot_steps_per_s", best, "robot-steps/s",
        f"Example I, best batch on this machine ({where}); target >= 20 M")
    ex = example2_or_skip()
    if ex is None:
        return
    system2, plant0, _, cfg2 = ex
    cfg2 = cfg2._replace(n_records=30, record_every=100)
    sizes2 = [s for s in sizes if s <= args.example2_max_batch]
    p2 = np.asarray(plant0)[None] + (
        _batch_poses(max(sizes2)) - np.concatenate([PAPER_POSES, np.zeros((6, 2))], 1)[None]
    )
    table2, (rate2, b2) = _batch_throughput(system2, p2, cfg2, sizes2, reps, "example2")
    put("example2_batch_robot_steps_per_s", rate2, "robot-steps/s",
        f"Example II, best batch ({b2})")
    FIGURES["example2_batch_table"] = table2


def _per_step(system, plant0, steps, reps):
    cfg = sim.SimConfig(dt=DT, n_records=1, record_every=steps)
    key = jax.random.PRNGKey(0)
    block(sim.simulate_jit(system, plant0, key, cfg))
    ts = timed(lambda: block(sim.simulate_jit(system, plant0, key, cfg)), reps, 0)
    return [t / steps for t in ts]


def _fit_exponent(ns, ts):
    x, y = np.log(np.asarray(ns, float)), np.log(np.asarray(ts, float))
    return float(np.polyfit(x, y, 1)[0])


def _system_for(form, n):
    ones = jnp.ones(n)
    rob = RobotParams(0.2 * ones, 1.0 * ones, 0.1 * ones)
    ctrl = FeedbackLinearization(jnp.asarray(15.0), jnp.asarray(4.0), rob.m, rob.J, rob.L, "zero")
    return sim.System(rob, form, ctrl, sensing_from_snr(None), no_disturbance(n), no_failures(n),
                      ideal_actuators(n))


def _start(points, seed, spread):
    rng = np.random.default_rng(seed)
    n = points.shape[0]
    poses = np.concatenate([points + rng.uniform(-spread, spread, (n, 2)),
                            rng.uniform(-np.pi, np.pi, (n, 1))], 1)
    return jnp.asarray(np.concatenate([poses, np.zeros((n, 2))], 1))


def bench_scaling(args):
    """Time per step against N: all pairs (N^2) and a sparse k-neighbour graph (N k)."""
    dense_ns = _sizes(args.dense_sizes,
                      [6, 16, 64, 256, 1024] if args.quick else [6, 16, 64, 256, 1024, 4096])
    sparse_ns = _sizes(args.sparse_sizes,
                       [100, 1000, 10000] if args.quick else [100, 1000, 10000, 100000])
    k = 6
    reps = 3
    rss = {}
    dense = {}
    for n in dense_ns:
        pts = regular_polygon(n, max(1.0, n / (2 * np.pi)))
        form = polynomial_formation(distance_table(pts))
        steps = int(np.clip(4e6 / (n * n), 4, 300))
        with PeakRSS() as mem:
            t = _per_step(_system_for(form, n), _start(pts, 0, 0.1), steps, reps)
        rss[f"dense_{n}"] = mem.peak
        dense[str(n)] = float(np.median(t))
        SPREAD[f"scaling_dense_{n}_s_per_step"] = summary(t)
        log(f"  dense  N = {n:6d}: {np.median(t) * 1e6:10.1f} us per step")
    sparse = {}
    for n in sparse_ns:
        pts = lattice_points(n)
        form = sparse_formation(pts, graph="knn", k=k)
        steps = int(np.clip(2e6 / (n * form.degree), 4, 300))
        with PeakRSS() as mem:
            t = _per_step(_system_for(form, n), _start(pts, 0, 0.1), steps, reps)
        rss[f"sparse_{n}"] = mem.peak
        sparse[str(n)] = float(np.median(t))
        SPREAD[f"scaling_sparse_{n}_s_per_step"] = summary(t)
        log(f"  sparse N = {n:6d}: {np.median(t) * 1e6:10.1f} us per step "
            f"(k = {k}, padded degree {form.degree})")
    FIGURES["scaling_dense_s_per_step"] = dense
    FIGURES["scaling_sparse_s_per_step"] = sparse
    FIGURES["peak_rss_mb"] = rss
    UNITS["peak_rss_mb"] = "MB"
    NOTES["peak_rss_mb"] = ("peak resident memory of this process during each scaling case "
                            "(compilation, a run of one record; the process's own ~0.3 GB "
                            "included)")
    big_d = [n for n in dense_ns if n >= 256]
    big_s = [n for n in sparse_ns if n >= 1000]
    put("scaling_dense_exponent", _fit_exponent(big_d, [dense[str(n)] for n in big_d]), "",
        "slope of log(time per step) against log N for N >= 256 (N^2: 2)")
    put("scaling_sparse_exponent", _fit_exponent(big_s, [sparse[str(n)] for n in big_s]), "",
        "same for the sparse graph, N >= 1000 (N k: 1)")
    # the sparse formation still converges to its shape
    n = 400 if args.quick else 1024
    pts = lattice_points(n)
    form = sparse_formation(pts, graph="knn", k=k)
    system = _system_for(form, n)
    plant0 = _start(pts, 3, 0.15)
    cfg = sim.SimConfig(dt=DT, n_records=30, record_every=100)
    tr = block(sim.simulate_jit(system, plant0, jax.random.PRNGKey(0), cfg))
    pot = np.asarray(tr.potential)
    i, j, target = form.shape_pairs()
    p = np.asarray(tr.plant[-1])
    z = p[:, :2] + 0.1 * np.stack([np.cos(p[:, 2]), np.sin(p[:, 2])], 1)
    edge_err = float(np.max(np.abs(np.linalg.norm(z[i] - z[j], axis=1) - target)))
    put("sparse_convergence_n", n)
    put("sparse_convergence_potential_ratio", float(pot[-1] / pot[0]), "",
        f"F(30 s) / F(0), lattice of {n} robots, knn k = {k}, start within +-0.15 m of the shape")
    put("sparse_convergence_edge_error_m", edge_err, "m", "largest |edge length - target| at 30 s")
    put("sparse_convergence_shape_error_m", final_shape_error(tr.plant[-1], system.robots.L, pts),
        "m", "largest |d_ij - target| over all pairs at 30 s")
    put("sparse_convergence_status", int(tr.status))


def bench_numpy(args):
    """A hand-written NumPy loop of Example I beside phalanx."""
    import numpy_loop

    reps = 3 if args.quick else 5
    tn = timed(lambda: numpy_loop.run(STEPS, DT), reps, warmup=1)
    put("numpy_loop_s", tn, "s", "bench/numpy_loop.py: NumPy over robots, a Python loop over time")
    if "example1_steady_s" not in FIGURES:
        system, plant0 = build_example1()
        cfg = sim.SimConfig(dt=DT, n_records=STEPS)
        ts = timed(lambda: block(sim.simulate_jit(system, plant0, jax.random.PRNGKey(0), cfg)),
                   10, 3)
        put("example1_steady_s", ts, "s", "one 30 s run after compilation (simulate_jit)")
    put("speedup_vs_numpy", float(np.median(tn)) / FIGURES["example1_steady_s"], "x")
    _, _, f_np = numpy_loop.run(STEPS, DT)
    put("numpy_loop_final_potential", float(f_np))


def bench_float32(args):
    """Example I in float32 against float64: time and final shape error."""
    target = regular_polygon(6)
    out = {}
    reps = 10 if args.quick else 30
    cfg = sim.SimConfig(dt=DT, n_records=STEPS)
    runs = {}
    for name, dtype in (("f64", jnp.float64), ("f32", jnp.float32)):
        system, plant0 = build_example1(dtype)
        tr = block(sim.simulate_jit(system, plant0, jax.random.PRNGKey(0), cfg))
        runs[name] = (system, plant0)
        out[name] = tr
    tt = {"f64": [], "f32": []}
    for run in runs.values():
        for _ in range(3):
            block(sim.simulate_jit(*run, jax.random.PRNGKey(0), cfg))
    for _ in range(reps):
        for name, run in runs.items():
            t0 = time.perf_counter()
            block(sim.simulate_jit(*run, jax.random.PRNGKey(0), cfg))
            tt[name].append(time.perf_counter() - t0)
    put("float64_steady_s", tt["f64"], "s")
    put("float32_steady_s", tt["f32"], "s")
    put("float32_speedup", float(np.median(tt["f64"]) / np.median(tt["f32"])), "x")
    for name in runs:
        tr = out[name]
        put(f"{'float64' if name == 'f64' else 'float32'}_final_shape_error_m",
            final_shape_error(tr.plant[-1], runs[name][0].robots.L, target), "m",
            "largest |d_ij - target| at 30 s")
        put(f"{'float64' if name == 'f64' else 'float32'}_final_potential", float(tr.potential[-1]))
    put("float32_max_state_difference", float(np.max(np.abs(
        np.asarray(out["f32"].plant, np.float64) - np.asarray(out["f64"].plant)))), "",
        "largest difference of the recorded states from the float64 run")


def _safe_system(system, n, neighbors=6, range_m=1.5, dt=DT):
    from phalanx.controllers.safe import SafeController
    from phalanx.model.safety import cbf_filter

    rob = system.robots
    filt = cbf_filter(radius=np.full(n, 0.05), L=np.asarray(rob.L), m=np.asarray(rob.m),
                      J=np.asarray(rob.J), gamma=3.0, margin=0.02, range_m=range_m,
                      neighbors=neighbors)
    return system._replace(controller=SafeController(system.controller, filt, jnp.asarray(dt)))


def _robotarium_qp(x, dxi, gamma=100.0, safety_radius=0.17, magnitude_limit=0.2):
    """The Robotarium's single-integrator barrier certificate (rps/utilities/barrier_certificates
    .py, create_single_integrator_barrier_certificate), as it solves it: one QP of 2N variables
    and N (N - 1) / 2 pair constraints with cvxopt. x, dxi: (2, N)."""
    from cvxopt import matrix, solvers

    solvers.options["show_progress"] = False
    n = dxi.shape[1]
    m = n * (n - 1) // 2
    A = np.zeros((m, 2 * n))
    b = np.zeros(m)
    count = 0
    for i in range(n - 1):
        for j in range(i + 1, n):
            err = x[:, i] - x[:, j]
            h = err @ err - safety_radius**2
            A[count, 2 * i:2 * i + 2] = -2 * err
            A[count, 2 * j:2 * j + 2] = 2 * err
            b[count] = gamma * h**3
            count += 1
    norms = np.linalg.norm(dxi, 2, 0)
    idx = norms > magnitude_limit
    dxi = dxi.copy()
    dxi[:, idx] *= magnitude_limit / norms[idx]
    H = 2 * np.identity(2 * n)
    f = -2 * dxi.reshape(-1, order="F")
    result = solvers.qp(matrix(H), matrix(f), matrix(A), matrix(b))["x"]
    return np.reshape(result, (2, n), order="F")


def _qpax_solve(x0, g, b):
    """min |x - x0|^2 s.t. g x >= b by qpax (a primal-dual interior-point QP solver in JAX)."""
    import qpax

    on = jnp.isfinite(b)
    G = jnp.where(on[:, None], -g, 0.0)
    h = jnp.where(on, -b, 1.0)  # an inactive row: 0 <= 1
    return qpax.solve_qp(2.0 * jnp.eye(2), -2.0 * x0, jnp.zeros((0, 2)), jnp.zeros((0,)), G, h)[0]


def bench_qp_solvers(args):
    """The filter's per-robot QP (two variables, K rows): the exact solvers of model/safety.py
    (the line-interval solver the filter uses, and the enumeration of every active set) against
    qpax on the same random feasible problems, batch 64 x 6 robots; K = 6 (six neighbours),
    12, 24 (the sampled form with walls, a disc, a polygon)."""
    try:
        import qpax  # noqa: F401
    except ImportError:
        NOTES["safety_qpax"] = "skipped: pip install qpax (the bench extra)"
        return
    from phalanx.model.safety import solve_all, solve_qp2_enumerated

    reps = 3 if args.quick else 5
    ours = jax.jit(jax.vmap(solve_all))
    theirs = jax.jit(jax.vmap(jax.vmap(_qpax_solve)))
    enum = jax.jit(jax.vmap(jax.vmap(solve_qp2_enumerated)))
    for k in (6, 12, 24):
        rng = np.random.default_rng(k)
        g = rng.normal(size=(64, 6, k, 2))
        b = np.einsum("bnkd,bnd->bnk", g, rng.normal(size=(64, 6, 2))) - rng.uniform(
            0, 1, (64, 6, k))  # feasible by construction
        x0, g, b = (jnp.asarray(a) for a in (rng.normal(size=(64, 6, 2)) * 3, g, b))
        xo, _ = block(ours(x0, g, b))
        xt = block(theirs(x0, g, b))
        block(enum(x0, g, b))
        to, tt, te = [], [], []
        for _ in range(reps):
            for f, acc in ((ours, to), (theirs, tt), (enum, te)):
                t0 = time.perf_counter()
                for _ in range(20):
                    r = f(x0, g, b)
                block(r)
                acc.append((time.perf_counter() - t0) / 20 / 64)
        viol = float(jnp.max(b - jnp.einsum("bnkd,bnd->bnk", g, xt)))
        put(f"safety_qp_k{k}_exact_s", to, "s", "per member (six robots), line-interval, exact")
        put(f"safety_qp_k{k}_qpax_s", tt, "s", "per member, qpax interior point")
        put(f"safety_qp_k{k}_enumeration_over_exact", [e / o for e, o in zip(te, to, strict=True)],
            "x", "every active set enumerated (O(K^3)) over the line-interval solver (O(K^2))")
        put(f"safety_qp_k{k}_qpax_over_exact", [t / o for t, o in zip(tt, to, strict=True)],
            "x", "> 1: the exact solver is faster")
        put(f"safety_qp_k{k}_qpax_max_difference", float(jnp.max(jnp.abs(xo - xt))), "",
            f"largest |x_qpax - x_exact|; qpax's worst row violation {viol:.1e}")


def bench_safety(args):
    """Safety filter: step cost against the unfiltered step (N = 6 and 100, batched), and per
    call against the Robotarium's barrier certificate (cvxopt QP) at the same N."""
    reps = 3 if args.quick else 5
    # --- whole steps, batched: filtered / unfiltered, measured alternately
    cases = []
    system6, plant6 = build_example1()
    cases.append(("n6", system6, jnp.asarray(_batch_poses(64)), 64))
    n = 100
    pts = lattice_points(n, 1.0)
    form = sparse_formation(pts, k=6)
    system100 = _system_for(form, n)
    plant100 = jnp.stack([_start(pts, s, 0.1) for s in range(8)])
    cases.append(("n100", system100, plant100, 8))
    secs = 2.0 if args.quick else 5.0
    loops = (  # (name, control period [s], RK4 sub-steps per period)
        ("", DT, 1, "continuous"), ("_sampled20hz", 0.05, 5, "sampled"))
    for label, system, plant_b, b in cases:
        nn = plant_b.shape[1]
        keys = jax.random.split(jax.random.PRNGKey(1), b)
        for suffix, dt, sub, loop in loops:
            cfg = sim.SimConfig(dt=dt, n_records=1, record_every=int(round(secs / dt)),
                                substeps=sub, loop=loop)
            variants = {"plain": _stack(system, b),
                        "cbf": _stack(_safe_system(system, nn, dt=dt), b)}
            for sb in variants.values():
                block(sim.simulate_batch(sb, plant_b, keys, cfg))
            ts = {k: [] for k in variants}
            for _ in range(reps):
                for k, sb in variants.items():
                    t0 = time.perf_counter()
                    block(sim.simulate_batch(sb, plant_b, keys, cfg))
                    ts[k].append((time.perf_counter() - t0) / (b * cfg.n_steps))
            ratio = [c / p for c, p in zip(ts["cbf"], ts["plain"], strict=True)]
            how = ("the filter in every RK4 stage, 10 ms step" if loop == "continuous" else
                   "sampled loop at 20 Hz, 5 RK4 sub-steps per period, one filter call per period")
            put(f"safety_{label}{suffix}_step_plain_s", ts["plain"], "s",
                f"per member step, batch {b}, FL controller, {how}")
            put(f"safety_{label}{suffix}_step_cbf_s", ts["cbf"], "s",
                "the same with the CBF filter")
            put(f"safety_{label}{suffix}_cbf_over_plain", ratio, "x",
                "goal <= 2 at N = 6, <= 3 at N = 100 (6 nearest neighbours in range)")
            log(f"  {label}{suffix}: filtered / plain = {np.median(ratio):.2f}")
    # --- whole runs: Example I's 30 s, where the filter acts while the hexagon forms and
    # then passes every nominal (a cond skips the QP in a call where no member needs it)
    keys = jax.random.split(jax.random.PRNGKey(1), 64)
    for suffix, dt, sub, loop in loops:
        cfg = sim.SimConfig(dt=dt, n_records=1, record_every=int(round(30.0 / dt)),
                            substeps=sub, loop=loop)
        variants = {"plain": _stack(system6, 64),
                    "cbf": _stack(_safe_system(system6, 6, dt=dt), 64)}
        for sb in variants.values():
            block(sim.simulate_batch(sb, cases[0][2], keys, cfg))
        ts = {k: [] for k in variants}
        for _ in range(reps):
            for k, sb in variants.items():
                t0 = time.perf_counter()
                block(sim.simulate_batch(sb, cases[0][2], keys, cfg))
                ts[k].append(time.perf_counter() - t0)
        put(f"safety_n6{suffix}_run30s_cbf_over_plain",
            [c / p for c, p in zip(ts["cbf"], ts["plain"], strict=True)], "x",
            f"Example I's whole 30 s run, batch 64, filtered / unfiltered ({loop} loop)")
        log(f"  n6{suffix} 30 s runs: filtered / plain = "
            f"{np.median(ts['cbf']) / np.median(ts['plain']):.2f}")
    # --- one filter call per step: the Robotarium's QP (cvxopt) and phalanx's kinematic form
    try:
        import cvxopt  # noqa: F401
    except ImportError:
        NOTES["safety_robotarium"] = "skipped: pip install cvxopt (the bench extra)"
        return
    from phalanx.model.safety import cbf_filter

    rng = np.random.default_rng(0)
    for nn in (6, 100):
        side = 0.3 * np.sqrt(nn)
        x = rng.uniform(-side, side, (2, nn))
        dxi = rng.normal(0, 0.1, (2, nn))
        calls = 200 if nn == 6 else 20
        filt = cbf_filter(radius=np.full(nn, 0.05), L=np.full(nn, 0.03), m=np.full(nn, 0.07),
                          J=np.full(nn, 1e-4), gamma=3.0, margin=0.02, range_m=1.0,
                          neighbors=min(6, nn - 1), form="kinematic")
        fv = jax.jit(filt.filter_velocity)
        zj, vj = jnp.asarray(x.T), jnp.asarray(dxi.T)
        block(fv(zj, vj))
        ours, theirs = [], []
        for _ in range(reps):
            t0 = time.perf_counter()
            for _ in range(calls):
                block(fv(zj, vj))
            ours.append((time.perf_counter() - t0) / calls)
            t0 = time.perf_counter()
            for _ in range(max(calls // 10, 2)):
                _robotarium_qp(x, dxi)
            theirs.append((time.perf_counter() - t0) / max(calls // 10, 2))
        put(f"safety_robotarium_n{nn}_call_s", theirs, "s",
            "Robotarium barrier certificate (cvxopt, centralised), one call")
        put(f"safety_phalanx_n{nn}_call_s", ours, "s",
            "phalanx kinematic CBF filter (exact per-robot QPs, jit), one call from Python")
        put(f"safety_n{nn}_robotarium_over_phalanx",
            [t / o for t, o in zip(theirs, ours, strict=True)], "x")
        put(f"safety_robotarium_n{nn}_robot_steps_per_s", nn / float(np.median(theirs)), "1/s")
        put(f"safety_phalanx_n{nn}_robot_steps_per_s", nn / float(np.median(ours)), "1/s")
        log(f"  N = {nn}: Robotarium QP {np.median(theirs) * 1e3:.2f} ms, phalanx "
            f"{np.median(ours) * 1e3:.3f} ms per call")


def _live_scenario(n: int):
    """A TurtleBot3 Burger swarm of n robots on a regular polygon, kinematic baseline at 20 Hz."""
    from phalanx.config.scenario import scenario_from_dict

    side = 0.6 * np.sqrt(n)
    return scenario_from_dict({
        "name": f"live_n{n}",
        "robots": {"count": n, "preset": "turtlebot3_burger",
                   "random": {"seed": 1, "x": [-side, side], "y": [-side, side]}},
        "formation": {"shape": "polygon", "radius": 0.25 * n / np.pi,
                      "graph": "complete" if n <= 6 else "knn", "neighbors": 4},
        "controller": {"kind": "kinematic", "limits": "turtlebot3_burger"},
        "simulation": {"loop": "sampled", "dt": 0.05, "substeps": 5, "duration": 1.0},
    })


def bench_live(args):
    """Live controller: cost of one tick from Python (phalanx.live), N = 6 and 50."""
    from phalanx import live
    from phalanx.config.scenario import build

    reps = 5 if args.quick else 15
    ticks = 100 if args.quick else 400
    for n in (6, 50):
        built = build(_live_scenario(n))
        ctl = live.Controller(built, output="twist")
        p0 = np.asarray(built.plant0)[:, :3]
        ctl.reset(p0, 0.0)
        rng = np.random.default_rng(0)
        poses = [p0 + 0.001 * rng.standard_normal(p0.shape) for _ in range(ticks)]
        # the baseline: the bare compiled controller (measurement, formation terms, step)
        # called from Python on the same poses, without the live layer's filter, prediction
        # and bookkeeping
        from phalanx.controllers.base import Signals
        from phalanx.model.sensing import true_measurement
        from phalanx.sim.field import formation_terms

        system = built.system
        cstate = ctl.state.cstate

        @jax.jit
        def bare(p, cs, system=system):
            plant = jnp.concatenate([p, jnp.zeros((p.shape[0], 2), p.dtype)], axis=1)
            meas = true_measurement(plant, system.robots.L)
            f, fdot = formation_terms(system.formation, meas.z, meas.zdot)
            return system.controller.step(0.0, cs, meas, Signals(f, fdot))[0]

        block(bare(poses[0], cstate))
        live_s, bare_s = [], []
        t = [0.0]
        for _ in range(reps):  # alternately, so that the machine's load hits both alike
            t0 = time.perf_counter()
            for p in poses:
                t[0] += 0.05
                ctl(t[0], p)
            live_s.append((time.perf_counter() - t0) / ticks)
            t0 = time.perf_counter()
            for p in poses:
                np.asarray(bare(p, cstate))
            bare_s.append((time.perf_counter() - t0) / ticks)
        put(f"live_tick_s_n{n}", live_s, "s",
            f"phalanx.live.Controller tick, N = {n} (budget {'1' if n == 6 else '5'} ms)")
        put(f"live_bare_step_s_n{n}", bare_s, "s",
            "baseline: the compiled controller step alone, called from Python")
        put(f"live_n{n}_tick_over_bare", [a / b for a, b in zip(live_s, bare_s, strict=True)],
            "x")
        log(f"  N = {n}: tick {np.median(live_s) * 1e3:.3f} ms, bare step "
            f"{np.median(bare_s) * 1e3:.3f} ms")
    FIGURES["live_tick_s"] = FIGURES["live_tick_s_n6"]
    UNITS["live_tick_s"] = "s"
    NOTES["live_tick_s"] = "the issue's figure: one live tick, N = 6 (see live_tick_s_n50)"


ENV2_SCRIPT = r"""
import json, sys
sys.path.insert(0, {here!r})
import phalanx.sim as sim
sim.configure_xla_cpu(devices=2)
import jax
import env_vmas as ev
env = ev.phalanx_env({n!r}, "float32")
acts = ev.actions({n!r}, {b!r}, {steps!r})
print(json.dumps([{n!r} * {b!r} * {steps!r} / ev.time_phalanx(env, acts) for _ in range({reps!r})]))
"""


def bench_env(args):
    """phalanx.env beside VMAS: agent-steps/s of a single and a batched environment."""
    import env_vmas as ev

    try:
        import torch  # noqa: F401
        import vmas  # noqa: F401
    except ImportError:
        NOTES["env"] = ("skipped: pip install vmas torch (the bench extra; torch's CPU wheel: "
                        "--index-url https://download.pytorch.org/whl/cpu)")
        return
    n, reps = 6, 2 if args.quick else 3
    env = ev.phalanx_env(n, "float32")
    cases = [("single", 1, 100 if args.quick else 300),
             ("batched", 256 if args.quick else 1024, 30 if args.quick else 100)]
    for label, b, steps in cases:
        acts = ev.actions(n, b, steps)
        venv = ev.vmas_env(n, b)
        ours, theirs = [], []
        for _ in range(reps):  # alternately, so that the machine's load hits both alike
            ours.append(n * b * steps / ev.time_phalanx(env, acts))
            theirs.append(n * b * steps / ev.time_vmas(venv, acts))
        scan = n * b * steps / ev.time_phalanx_scan(env, acts)
        if b > 1:  # the Gymnasium vector env: the same step, its outputs on the host
            vec = n * b * steps / ev.time_vector_env(env, acts)
            put(f"env_vector_agent_steps_per_s_{label}", vec, "1/s",
                f"phalanx.env.vector_env (Gymnasium), one step per call; N = {n}, batch {b}")
            put(f"env_vector_over_vmas_{label}", vec / float(np.median(theirs)), "x",
                "the Gymnasium vector env / VMAS per-call steps")
        what = f"N = {n}, batch {b}, {steps} steps, float32, CPU"
        put(f"env_agent_steps_per_s_{label}", ours, "1/s",
            f"phalanx.env, one compiled step per call from Python; {what}")
        put(f"vmas_agent_steps_per_s_{label}", theirs, "1/s",
            f"VMAS DiffDrive agents, torch CPU, one step per call; {what}")
        put(f"env_over_vmas_{label}", [o / t for o, t in zip(ours, theirs, strict=True)], "x",
            "goal >= 100" if b == 1 else "goal >= 10")
        put(f"env_scan_agent_steps_per_s_{label}", scan, "1/s",
            f"phalanx.env, the rollout compiled (lax.scan); {what}")
        put(f"env_scan_over_vmas_{label}", scan / float(np.median(theirs)), "x",
            "compiled rollout / VMAS per-call steps")
        log(f"  {label} (batch {b}): phalanx {np.median(ours):.3g}, scan {scan:.3g}, "
            f"VMAS {np.median(theirs):.3g} agent-steps/s")
        if b == 1 or jax.default_backend() != "cpu":
            continue
        # the batch split over two CPU devices (one per core, as VMAS's torch uses both), in
        # a process that has two; VMAS's figure is the one above
        env2 = dict(os.environ)
        env2.pop("XLA_FLAGS", None)
        r = subprocess.run([sys.executable, "-c", ENV2_SCRIPT.format(
            here=str(HERE), n=n, b=b, steps=steps, reps=reps)], capture_output=True, text=True,
            env=env2, cwd=ROOT, check=False)
        if r.returncode != 0:
            NOTES["env_2dev"] = f"two-device run failed: {r.stderr.strip()[-400:]}"
            continue
        two = json.loads(r.stdout.strip().splitlines()[-1])
        put(f"env_agent_steps_per_s_{label}_2dev", two, "1/s",
            f"phalanx.env, the batch split over 2 CPU devices; {what}")
        put(f"env_over_vmas_{label}_2dev", float(np.median(two)) / float(np.median(theirs)),
            "x", "two-device phalanx / VMAS (torch on both cores); goal >= 10")
        log(f"  {label} (batch {b}) over 2 CPU devices: phalanx {np.median(two):.3g} "
            "agent-steps/s")


def _sweep_file(tmp: Path, seeds: int | None) -> Path:
    """examples/studies/example3_snr_failures.toml in tmp, its base made absolute (and its
    seeds cut to ``seeds`` for --quick)."""
    import re

    src = ROOT / "examples" / "studies" / "example3_snr_failures.toml"
    text = src.read_text().replace('base = "../paper/example3.toml"',
                                   f'base = "{(src.parent / "../paper/example3.toml").resolve()}"')
    if seeds is not None:
        text = re.sub(r"(?m)^seeds = \d+", f"seeds = {seeds}", text)
    out = tmp / src.name
    out.write_text(text)
    return out


def bench_sweep(args):
    """The Example III study (examples/studies/example3_snr_failures.toml) as a sweep, cold, on
    a local cluster of two workers, against the batch engine on the same runs."""
    from phalanx.config.scenario import build, scenario_from_dict
    from phalanx.studies.batch import run_batch
    from phalanx.studies.sweep.engine import run_sweep
    from phalanx.studies.sweep.plan import load_sweep_file, make_tasks

    try:
        from phalanx.studies.sweep.engine import sweep_config
    except ImportError:  # a tree from before sweeps had their own settings (before/after runs)
        def sweep_config(cfg):
            return cfg

    seeds = 2 if args.quick else None
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        path = _sweep_file(tmp, seeds)
        # the sweep, end to end and cold: planning, a new local cluster, an empty
        # compilation cache, the parts and trajectories written (no report)
        t0 = time.perf_counter()
        plan = load_sweep_file(path)
        t_plan = time.perf_counter() - t0
        outcome = run_sweep(plan, tmp / "out", workers=2, quiet=True, report=False,
                            cache_dir=str(tmp / "jax-cache"))
        wall = time.perf_counter() - t0
        n = plan.size
        put("sweep_runs", n, "", f"runs of {path.name}" + (" (--quick: 2 seeds)" if seeds else ""))
        put("sweep_wall_s", wall, "s", "phalanx sweep end to end: plan, cluster, compile, runs, "
            "parts written; 2 workers, cold compilation cache")
        put("sweep_plan_s", t_plan, "s", "of which planning (validating every variant)")
        put("sweep_runs_per_s", n / wall, "1/s", "goal >= 8 on two cores")
        put("sweep_failed_tasks", len(outcome.failed_tasks))
        # the batch engine on the same runs and tasks, in this process, compiled before the
        # clock starts
        bs = plan.auto_batch_size(2)
        tasks = make_tasks(plan, bs)
        outputs = plan.sweep.outputs
        keep = bool(outputs.trajectories)

        def run_task(task):
            builts = [build(scenario_from_dict(r["scenario"], r["run_id"])) for r in task["runs"]]
            for b in builts:  # the sweep's settings (its RK4 stages looped)
                b.cfg = sweep_config(b.cfg)
            return run_batch(builts, pad_to=task["pad_to"], keep_trajectories=keep,
                             features_hint=task["features"], extra_metrics=outputs.extra_metrics)

        t0 = time.perf_counter()
        first = run_task(tasks[0])
        put("sweep_batch_first_task_s", time.perf_counter() - t0, "s",
            f"the batch engine's first task of {len(tasks[0]['runs'])} runs, compilation "
            f"included ({first.compile_s:.1f} s)")
        t0 = time.perf_counter()
        for task in tasks:
            run_task(task)
        batch_wall = time.perf_counter() - t0
    put("sweep_batch_runs_per_s", n / batch_wall, "1/s",
        f"the same runs with studies.batch.run_batch in tasks of {bs} (build, simulate, "
        "metrics), compiled, one process")
    put("sweep_vs_batch_ratio", (n / wall) / (n / batch_wall), "x",
        "sweep runs/s (cold, 2 workers) / batch engine runs/s (warm, this process); goal >= 0.5")
    log(f"  sweep {n / wall:.2f} runs/s ({wall:.1f} s, plan {t_plan:.1f} s), batch engine "
        f"{n / batch_wall:.2f} runs/s")


def bench_stream(args):
    """Long and large runs streamed to disk (``[outputs] stream``): peak memory against
    the duration, and of a large sparse swarm (10^5 robots, 30 s; --quick: 10^4), each run
    in a process of its own (bench/stream_case.py)."""
    out = Path(tempfile.mkdtemp(prefix="phalanx-stream-"))
    short, long_ = (60.0, 600.0) if args.quick else (360.0, 3600.0)
    big = 10_000 if args.quick else 100_000
    # the large swarm at 5 ms: at 10 ms its stiffest robots (the worst of a random start,
    # which gets worse with N) put RK4 past its stability limit from about 3 x 10^4 robots
    cases = [("long_short", 100, short, 10, "stream", 0.01),
             ("long", 100, long_, 10, "stream", 0.01),
             ("long_in_memory", 100, long_, 10, "memory", 0.01),
             ("large", big, 30.0, 200, "stream", 0.005)]
    rows = {}
    try:
        for name, n, dur, every, mode, dt in cases:
            r = subprocess.run([sys.executable, str(HERE / "stream_case.py"), name, str(n),
                                str(dur), str(every), mode, str(out / f"{name}.nc"), str(dt)],
                               capture_output=True, text=True, cwd=ROOT, check=False,
                               env={k: v for k, v in os.environ.items() if k != "XLA_FLAGS"})
            if r.returncode:
                NOTES[f"stream_{name}"] = f"failed: {r.stderr.strip()[-300:]}"
                continue
            row = json.loads(r.stdout.strip().splitlines()[-1])
            (out / f"{name}.nc").unlink(missing_ok=True)
            rows[name] = row
            put(f"stream_{name}_peak_rss_mb", row["peak_rss_mb"], "MB",
                f"N = {n}, {dur:g} s simulated at dt {dt:g} s, {row['records']} records "
                f"({row['file_mb']:.0f} MB file), {mode}, {row['wall_s']:.1f} s wall"
                + (", DIVERGED (the file holds the records up to it)" if row["diverged"]
                   else ""))
            log(f"  {name}: N = {n}, {dur:g} s, {mode}: peak {row['peak_rss_mb']:.0f} MB, "
                f"{row['wall_s']:.1f} s, file {row['file_mb']:.0f} MB")
    finally:
        shutil.rmtree(out, ignore_errors=True)
    if "long" in rows and "long_short" in rows:
        put("stream_long_over_short_rss", rows["long"]["peak_rss_mb"]
            / rows["long_short"]["peak_rss_mb"], "x",
            f"peak memory of the {long_:g} s run over the {short:g} s run, both streamed "
            "(memory independent of the duration: about 1)")


BENCHES = {
    "example1": bench_example1,
    "cold": bench_cold,
    "example2": bench_example2,
    "sweep": bench_sweep,
    "batch": bench_batch,
    "scaling": bench_scaling,
    "numpy": bench_numpy,
    "float32": bench_float32,
    "safety": bench_safety,
    "qp": bench_qp_solvers,
    "live": bench_live,
    "env": bench_env,
    "stream": bench_stream,
}


def machine() -> dict:
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import jaxlib

    return {
        "cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(),
        "python": platform.python_version(), "jax": jax.__version__, "jaxlib": jaxlib.__version__,
        "devices": [str(d) for d in jax.devices()], "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "load_average_start": list(os.getloadavg()),
    }


def print_table(fig):
    rows = []
    for k, v in fig.items():
        if isinstance(v, dict):
            continue
        s = SPREAD.get(k)
        if isinstance(v, float):
            val = f"{v:.4g}"
        else:
            val = str(v)
        spread = f"[{s['q25']:.4g}, {s['q75']:.4g}] n={s['n']}" if s else ""
        rows.append((k, val, UNITS.get(k, ""), spread, NOTES.get(k, "")))
    w = [max(len(r[i]) for r in rows) if rows else 0 for i in range(4)]
    print(f"{'figure':{w[0]}}  {'median':>{w[1]}}  {'unit':{w[2]}}  {'quartiles':{w[3]}}  note")
    for r in rows:
        print(f"{r[0]:{w[0]}}  {r[1]:>{w[1]}}  {r[2]:{w[2]}}  {r[3]:{w[3]}}  {r[4]}")
    for k, v in fig.items():
        if isinstance(v, dict):
            print(f"\n{k}:")
            for kk, vv in v.items():
                if isinstance(vv, dict):
                    print(f"  {kk:>8}: " + ", ".join(
                        f"{a} {b:.4g}" if isinstance(b, float) else f"{a} {b}"
                        for a, b in vv.items()))
                else:
                    print(f"  {kk:>8}: {vv:.4g}")
    for k, v in NOTES.items():
        if k not in fig:
            print(f"note: {k}: {v}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", help=f"comma-separated benchmarks: {', '.join(BENCHES)}")
    ap.add_argument("--json", action="store_true", help="print one JSON object with every figure")
    ap.add_argument("--quick", action="store_true", help="fewer repeats and smaller sizes")
    ap.add_argument("--batch-sizes", help="batch sizes of the batch benchmark, e.g. 1,64,4096")
    ap.add_argument("--example2-max-batch", type=int, default=1024, help="largest Example II batch")
    ap.add_argument("--dense-sizes", help="N of the all-pairs scaling runs, e.g. 6,64,4096")
    ap.add_argument("--sparse-sizes", help="N of the sparse scaling runs, e.g. 1000,100000")
    ap.add_argument("--out", help="also write the JSON object to this file")
    args = ap.parse_args(argv)
    names = list(BENCHES) if not args.only else [n.strip() for n in args.only.split(",")]
    for n in names:
        if n not in BENCHES:
            ap.error(f"unknown benchmark {n!r}: use one of {', '.join(BENCHES)}")
    if args.out:  # checked before the benchmarks run, so that no figure is lost at the end
        out = Path(args.out)
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            ap.error(f"--out {out}: cannot create its folder ({e.strerror}): "
                     "choose a writable path")
        if out.is_dir() or not os.access(out.parent, os.W_OK):
            ap.error(f"--out {out}: not a writable file path: choose a file in a writable folder")
    info = machine()
    t0 = time.perf_counter()
    for n in names:
        log(f"[{n}] {BENCHES[n].__doc__.splitlines()[0]}")
        t = time.perf_counter()
        BENCHES[n](args)
        log(f"[{n}] done in {time.perf_counter() - t:.0f} s")
    info["load_average_end"] = list(os.getloadavg())
    info["bench_wall_s"] = time.perf_counter() - t0
    result = {**FIGURES, "spread": SPREAD, "units": UNITS, "notes": NOTES, "machine": info}
    if args.out:
        try:
            Path(args.out).write_text(json.dumps(result, indent=1))
        except OSError as e:  # the figures still go to stdout below
            print(f"error: --out {args.out}: cannot write ({e.strerror})", file=sys.stderr)
            args.json = True
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"machine: {info['cpu']}, {info['cores']} cores, jax {info['jax']}, "
              f"load {info['load_average_start'][0]:.1f} -> {info['load_average_end'][0]:.1f}")
        print_table(FIGURES)


if __name__ == "__main__":
    main()
