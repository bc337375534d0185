"""phalanx: formation control of swarms of nonholonomic differential-drive robots.

The public API (everything else may move):

>>> import phalanx
>>> scenario = phalanx.load_scenario("examples/paper/example1.toml")
>>> result = phalanx.run(scenario)
>>> result.metrics["final_potential"]

Float64 is used when a scenario asks for it (the default): :func:`run` enables
``jax_enable_x64`` for that; importing phalanx changes no JAX setting.
"""

from phalanx._version import __version__
from phalanx.config.scenario import Scenario, build, load_scenario, scenario_from_dict  # noqa: E402
from phalanx.errors import PhalanxError, ResultFileError, ScenarioError  # noqa: E402
from phalanx.runner import run, run_streamed  # noqa: E402

# Heavier parts of the API, imported on first use (keeps ``import phalanx`` and the CLI fast).
_LAZY = {
    "Result": "phalanx.io.results",  # xarray: the command line imports it while XLA compiles
    "load_result": "phalanx.io.results",
    "plot_trajectory": "phalanx.io.plotting",
    "plot_potential": "phalanx.io.plotting",
    "write_all_figures": "phalanx.io.plotting",
    "animate": "phalanx.io.animation",
    "write_report": "phalanx.io.report",
    "run_many": "phalanx.studies.batch",
    "run_sweep": "phalanx.studies.sweep",
    "load_sweep": "phalanx.studies.sweep",
    "compare_scenario": "phalanx.studies.compare",
    "write_comparison": "phalanx.studies.compare",
    "adaptation_study": "phalanx.studies.adaptation",
    "register_controller": "phalanx.config.controllers",
    "ControllerConfig": "phalanx.config.controllers",
    "potential_formation": "phalanx.config.plugins",
}


# subpackages and modules reached as attributes (``phalanx.live.Controller``), imported on use
_SUBMODULES = ("live",)


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    if name in _SUBMODULES:
        import importlib

        return importlib.import_module(f"phalanx.{name}")
    raise AttributeError(f"module 'phalanx' has no attribute {name!r}")


__all__ = [
    "ControllerConfig",
    "PhalanxError",
    "Result",
    "ResultFileError",
    "Scenario",
    "ScenarioError",
    "__version__",
    "build",
    "load_result",
    "load_scenario",
    "potential_formation",
    "register_controller",
    "run",
    "run_streamed",
    "scenario_from_dict",
]
