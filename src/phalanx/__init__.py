"""phalanx: formation control of swarms of nonholonomic differential-drive robots.

The public API (everything else may move):

>>> import phalanx
>>> scenario = phalanx.load_scenario("examples/paper/example1.toml")
>>> result = phalanx.run(scenario)
>>> result.metrics["final_potential"]

Float64 is used when a scenario asks for it (the default): :func:`run` enables
``jax_enable_x64`` for that; importing phalanx changes no JAX setting.
"""

__version__ = "0.1.0"

from .errors import PhalanxError, ResultFileError, ScenarioError  # noqa: E402
from .runner import run  # noqa: E402
from .scenario import Scenario, build, load_scenario, scenario_from_dict  # noqa: E402

# Heavier parts of the API, imported on first use (keeps ``import phalanx`` and the CLI fast).
_LAZY = {
    "Result": "phalanx.results",  # xarray: the command line imports it while XLA compiles
    "load_result": "phalanx.results",
    "plot_trajectory": "phalanx.plotting",
    "plot_potential": "phalanx.plotting",
    "write_all_figures": "phalanx.plotting",
    "animate": "phalanx.animation",
    "write_report": "phalanx.report",
    "run_many": "phalanx.batch",
    "run_sweep": "phalanx.sweep",
    "load_sweep": "phalanx.sweep",
    "compare_scenario": "phalanx.compare",
    "write_comparison": "phalanx.compare",
    "adaptation_study": "phalanx.adaptation_study",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'phalanx' has no attribute {name!r}")


__all__ = [
    "PhalanxError",
    "Result",
    "ResultFileError",
    "Scenario",
    "ScenarioError",
    "__version__",
    "build",
    "load_result",
    "load_scenario",
    "run",
    "scenario_from_dict",
]
