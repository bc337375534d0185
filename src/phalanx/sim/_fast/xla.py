"""XLA:CPU options the simulator is fast with, set by an explicit call (never on import).

A run's time loop is a tiny computation repeated thousands of times. XLA's CPU runtime
dispatches every fused kernel of a loop body separately unless the whole ``while`` loop
is compiled into one function, which it does only for loops under
``xla_cpu_small_while_loop_byte_threshold`` (1 kB by default). :func:`configure_xla_cpu`
adds to ``XLA_FLAGS``, keeping every option the user set:

- ``--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=2^30``: the
  whole time loop as one function;
- ``xla_cpu_flatten_after_fusion`` (in the same option): the call graph flattened after
  fusion rather than before (XLA fuses the loop's computations before inlining them);
- ``--xla_cpu_experimental_ynn_fusion_type=`` (empty: off): the experimental YNNPACK
  kernels are slower for small arrays and keep the loop from being one function;
- ``--xla_cpu_multi_thread_eigen=false``: the small matrix products handed to Eigen run
  on its single-threaded device (the thread pool costs more per call than it shares);
- with ``devices=n``, ``--xla_force_host_platform_device_count=n``: n CPU devices, over
  which batches are split (one per core).

XLA reads ``XLA_FLAGS`` once, when JAX's CPU backend starts: call this first. The command
line calls it at its start; a library user calls it (or sets the flags) before running
any JAX computation. The figures are in ``bench/README.md``.
"""

from __future__ import annotations

import os
import warnings

SMALL_WHILE_LOOP_FLAG = "xla_cpu_small_while_loop_byte_threshold"
SMALL_WHILE_LOOP_BYTES = 1 << 30
FLATTEN_FLAG = "xla_cpu_flatten_after_fusion"
YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type"
EIGEN_FLAG = "--xla_cpu_multi_thread_eigen"
DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"


def xla_cpu_flags(flags: str = "", *, devices: int | None = None,
                  small_loop_bytes: int = SMALL_WHILE_LOOP_BYTES) -> tuple[str, list[str]]:
    """``flags`` with phalanx's XLA:CPU options added where the user set none.

    Parameters
    ----------
    flags : the current ``XLA_FLAGS``.
    devices : number of CPU devices to ask for (None: leave it).
    small_loop_bytes : the small-while-loop threshold [bytes].

    Returns
    -------
    (new flags, the options that were added)
    """
    parts = flags.split()
    added = []
    for name, opt in ((SMALL_WHILE_LOOP_FLAG, f"{SMALL_WHILE_LOOP_FLAG}={int(small_loop_bytes)}"),
                      (FLATTEN_FLAG, FLATTEN_FLAG)):
        if name in flags:
            continue
        for i, p in enumerate(parts):
            if p.startswith("--xla_backend_extra_options="):
                parts[i] = p + ("," if not p.endswith("=") else "") + opt
                break
        else:
            parts.append(f"--xla_backend_extra_options={opt}")
        added.append(opt)
    if YNN_FLAG not in flags:
        parts.append(YNN_FLAG + "=")
        added.append(YNN_FLAG + "=")
    if EIGEN_FLAG not in flags:
        parts.append(EIGEN_FLAG + "=false")
        added.append(EIGEN_FLAG + "=false")
    if devices and DEVICE_COUNT_FLAG not in flags:
        parts.append(f"{DEVICE_COUNT_FLAG}={int(devices)}")
        added.append(parts[-1])
    return " ".join(parts), added


def configure_xla_cpu(*, devices: int | None = None,
                      small_loop_bytes: int = SMALL_WHILE_LOOP_BYTES) -> str:
    """Add phalanx's XLA:CPU options to ``os.environ["XLA_FLAGS"]``; returns the result.

    An option the user set is never changed. If JAX's backend has started already, the
    flags cannot take effect: this warns and changes nothing.

    Parameters
    ----------
    devices : with n, ask for n CPU devices (batches are split over them).
    small_loop_bytes : XLA's small-while-loop threshold [bytes] (loops below it are
        compiled into one function).
    """
    flags = os.environ.get("XLA_FLAGS", "")
    new, added = xla_cpu_flags(flags, devices=devices, small_loop_bytes=small_loop_bytes)
    if not added:
        return flags
    if backend_started():
        warnings.warn(
            "phalanx: JAX's backend has started, so the XLA options "
            f"{' '.join(added)} cannot take effect and small runs will be several times "
            "slower: call phalanx.sim.configure_xla_cpu() before running JAX code, or set "
            "XLA_FLAGS yourself",
            stacklevel=2,
        )
        return flags
    os.environ["XLA_FLAGS"] = new
    return new


def backend_started() -> bool:
    """Whether JAX's backends have been initialised (then XLA_FLAGS is read already)."""
    import sys

    if "jax" not in sys.modules:  # nothing has started it (and it need not be imported)
        return False
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", None))
    except (ImportError, AttributeError):  # private API moved: assume not started
        return False
