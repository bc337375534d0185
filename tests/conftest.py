"""Tests run in float64 (as the CLI and scenario runner do)."""

import os
import shutil
import tempfile

# the CLI's persistent compilation cache stays off in tests (test_compile_cache turns it on
# in its own processes): no files outside the test folders
os.environ.setdefault("PHALANX_COMPILE_CACHE", "0")
# one JAX compilation cache for this test session, in a temporary folder removed at its
# end: the worker processes and the command lines the tests start inherit it, so a
# program that several test files compile (the paper's examples, the sweep's runs) is
# compiled once. Executables are keyed by their program and options: a hit is the same
# executable a compilation would give. A cache the user set is used as it is.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="phalanx-tests-xla-")
    os.environ["PHALANX_TESTS_OWN_XLA_CACHE"] = os.environ["JAX_COMPILATION_CACHE_DIR"]
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from phalanx.sim import configure_xla_cpu  # noqa: E402

# the tests configure their process as the command line does: XLA:CPU options before the
# backend starts (importing phalanx sets none), float64. All but one: the small-while-loop
# threshold stays XLA's own (1 kB), as the option compiles the simulator's loops several
# times slower (a minute for a noisy run); it changes how the loop is emitted, not what it
# computes. The command lines the tests start inherit it; test_compile_cache runs the
# command line with its own options and checks its numbers against this process's.
configure_xla_cpu(small_loop_bytes=1024)
jax.config.update("jax_enable_x64", True)

PAPER_POSES = np.array(
    [
        [0.6, -0.8, 0.3],
        [0.9, 0.4, 2.0],
        [-1.0, 1.0, -0.8],
        [-0.5, -0.2, 1.2],
        [0.1, 0.9, -2.5],
        [-0.7, -0.9, 0.5],
    ]
)


SLOW = bool(os.environ.get("PHALANX_SLOW_TESTS"))


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "slow: a further case of a check the default suite already makes; runs with "
        "PHALANX_SLOW_TESTS=1")


def pytest_collection_modifyitems(config, items):
    if SLOW:
        return
    skip = pytest.mark.skip(reason="a further case of a check made by the default suite: set "
                            "PHALANX_SLOW_TESTS=1")
    for item in items:
        if item.get_closest_marker("slow"):
            item.add_marker(skip)


def pytest_unconfigure(config):
    own = os.environ.get("PHALANX_TESTS_OWN_XLA_CACHE")
    if own and not hasattr(config, "workerinput"):  # the session's first process
        shutil.rmtree(own, ignore_errors=True)


@pytest.fixture
def paper_poses():
    return PAPER_POSES.copy()


def cli(capsys, *args):
    """Run the command line in this process: (exit code, stdout, stderr)."""
    from phalanx.cli.app import main

    try:
        main([str(a) for a in args])
        code = 0
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err
