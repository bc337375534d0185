"""Tests run in float64 (as the CLI and scenario runner do)."""

import os

# the CLI's persistent compilation cache stays off in tests (test_compile_cache turns it on
# in its own processes): no files outside the test folders, no test depends on another's
os.environ.setdefault("PHALANX_COMPILE_CACHE", "0")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from phalanx.sim import configure_xla_cpu  # noqa: E402

# the tests configure their process as the command line does: XLA:CPU options before the
# backend starts (importing phalanx sets none), float64
configure_xla_cpu()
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
