"""User controllers and formation potentials: registration, entry points, the worked example.

docs/custom_controller.md runs as written (its python blocks, in order, in one namespace,
in a fresh folder) and its controller does what the page says; registration errors,
duplicate and unknown kinds, strict validation of a plugin's keys; installed packages'
entry points through a real dist-info folder on sys.path, broken ones included.
"""

import importlib.metadata
import os
import re
import textwrap
import tomllib
from pathlib import Path
from typing import Literal

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from pydantic import ConfigDict  # noqa: E402

from phalanx.config import controllers as registry  # noqa: E402
from phalanx.config.controllers import (  # noqa: E402
    ControllerConfig,
    Gain,
    PDGradientConfig,
    config_class,
    controller_kinds,
    parse_controller,
    register_controller,
    unregister_controller,
)
from phalanx.config.plugins import check_formation, potential_formation  # noqa: E402
from phalanx.config.scenario import scenario_from_dict  # noqa: E402
from phalanx.errors import ScenarioError  # noqa: E402
from phalanx.model.formations import regular_polygon  # noqa: E402

DOC = Path(__file__).resolve().parents[1] / "docs" / "custom_controller.md"


@pytest.fixture
def clean_registry():
    """The registry as it was before the test, whatever the test registered."""
    configs, sources = dict(registry.CONFIGS), dict(registry._SOURCES)
    yield
    registry.CONFIGS.clear()
    registry.CONFIGS.update(configs)
    registry._SOURCES.clear()
    registry._SOURCES.update(sources)


def _config(kind: str, **extra):
    """A minimal config class of ``kind`` whose controller is never built in these tests."""
    ns = {"__annotations__": {"kind": Literal[kind], "gain": Gain}, "gain": 1.0,
          "build": lambda self, **kw: None, **extra}
    return type(f"Config_{kind}", (ControllerConfig,), ns)


# --- The worked example ----------------------------------------------------------------


def doc_blocks(fence: str = "python") -> list[str]:
    return re.findall(rf"```{fence}\n(.*?)```", DOC.read_text(), re.DOTALL)


def test_the_worked_example_runs_and_forms_its_shapes(tmp_path, clean_registry, capsys):
    blocks = doc_blocks()
    assert len(blocks) == 5
    # the controller block is "about 30 lines" of code
    code_lines = [ln for ln in blocks[0].splitlines()
                  if ln.strip() and not ln.startswith(("import", "from"))]
    assert len(code_lines) <= 40
    ns: dict = {"__name__": "custom_controller"}
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        for i, code in enumerate(blocks):
            exec(compile(code, f"{DOC.name} block {i + 1}", "exec"), ns)  # noqa: S102 - the point
    finally:
        os.chdir(cwd)
    out = capsys.readouterr().out

    # section 3: the hexagon forms (shape error below 1e-4 m) and |a| <= a_max
    m = ns["result"].metrics
    assert not m["diverged"] and m["shape_error"] < 1e-4, m
    assert m["final_potential"] < 1e-6
    a = np.asarray(ns["a_ref"])
    assert a.shape[1:] == (6, 2)
    speeds = np.linalg.norm(a, axis=-1)
    assert speeds.max() <= 2.0 + 1e-9 and speeds.max() > 1.9  # the saturation was active
    # the bad key was reported in one line naming it
    assert "scenario: unknown key 'controller.k_p': remove it or check its spelling" in out
    # section 4: the TOML file, with a 50 % wrong model, still forms (below 0.01 m)
    w = ns["wrong_model"].metrics
    assert not w["diverged"] and w["shape_error"] < 1e-2 and w["shape_error"] > m["shape_error"]
    assert ns["wrong_model"].dataset.attrs["title"] == "saturated_pd_hexagon"
    # section 5: the user potential's pentagon (below 1e-3 m in 6 s)
    p = ns["pent"].metrics
    assert not p["diverged"] and p["shape_error"] < 1e-3 and p["final_potential"] < 1e-6, p
    z = ns["pent"].dataset["z"].values[-1]  # (5, 2) final look-ahead points [m]
    np.testing.assert_allclose(z - z.mean(0), ns["pentagon"], atol=1e-3)  # shape and orientation
    # section 6: the pyproject snippet declares the class under the group, named by its kind
    (toml,) = doc_blocks("toml")
    eps = tomllib.loads(toml)["project"]["entry-points"][registry.ENTRY_POINT_GROUP]
    assert eps == {"saturated_pd": "phalanx_saturated_pd:SaturatedPDConfig"}


def test_the_doc_potentials_gradient_is_the_closed_form():
    pentagon = regular_polygon(5, 1.0)

    def centred_points(z):
        return jnp.sum((z - z.mean(axis=0) - pentagon) ** 2)

    f = potential_formation(centred_points, target_points=pentagon)
    rng = np.random.default_rng(0)
    z, zdot = rng.normal(size=(5, 2)), rng.normal(size=(5, 2))
    g, gd = f.gradient_rate(jnp.asarray(z), jnp.asarray(zdot))
    np.testing.assert_allclose(g, 2 * (z - z.mean(0) - pentagon), atol=1e-12)
    np.testing.assert_allclose(gd, 2 * (zdot - zdot.mean(0)), atol=1e-12)
    np.testing.assert_allclose(f.target_distance[0, 1], 2 * np.sin(np.pi / 5), atol=1e-12)
    i, j, d = f.shape_pairs()
    assert len(i) == 10 and np.allclose(d, np.asarray(f.target_distance)[i, j])


# --- Registration ----------------------------------------------------------------------


def test_a_registered_kind_is_validated_like_a_built_in_one(clean_registry):
    cls = register_controller(_config("my_pd"))
    assert parse_controller({"kind": "my_pd", "gain": 2.5}).gain == 2.5
    assert isinstance(parse_controller({"kind": "my_pd"}), cls)
    assert controller_kinds()["my_pd"].startswith("registered")
    with pytest.raises(ScenarioError) as e:
        parse_controller({"kind": "my_pd", "gian": 2.0})
    assert str(e.value) == "unknown key 'controller.gian': remove it or check its spelling"
    with pytest.raises(ScenarioError,
                       match=r"^controller.gain = -1.0: Input should be greater than 0$"):
        parse_controller({"kind": "my_pd", "gain": -1.0})
    base = {"robots": {"count": 3, "poses": [[0, 0, 0], [1, 0, 0], [0, 1, 0]]},
            "formation": {"shape": "polygon"}, "controller": {"kind": "my_pd", "nope": 1}}
    with pytest.raises(ScenarioError, match=r"^file.toml: unknown key 'controller.nope'"):
        scenario_from_dict(base, "file.toml")


@pytest.mark.parametrize("bad, message", [
    (dict, "dict is not a controller config"),
    (type("NoKind", (ControllerConfig,), {"build": lambda self, **kw: None}), "needs one kind"),
    (type("TwoKinds", (ControllerConfig,), {"__annotations__": {"kind": Literal["a", "b"]},
                                            "build": lambda self, **kw: None}), "needs one kind"),
    (type("NotLiteral", (ControllerConfig,), {"__annotations__": {"kind": str},
                                              "build": lambda self, **kw: None}), "needs one kind"),
    (type("NoBuild", (ControllerConfig,), {"__annotations__": {"kind": Literal["nob"]}}),
     "has no build method"),
    (_config("loose", model_config=ConfigDict(extra="allow")), "allows unknown keys"),
])
def test_registration_rejects_what_is_no_controller_config(bad, message, clean_registry):
    with pytest.raises(TypeError, match=message) as e:
        register_controller(bad)
    assert "\n" not in str(e.value)
    assert set(registry.CONFIGS) == set(registry.BUILTIN_CONFIGS)


def test_a_kind_that_exists_needs_replace(clean_registry):
    with pytest.raises(ValueError,
                       match=r"kind 'pd_gradient' exists \(built in, PDGradientConfig\)"):
        register_controller(_config("pd_gradient"))
    with pytest.raises(ValueError, match="'fl' is an alias of 'feedback_linearization'"):
        register_controller(_config("fl"))
    mine = register_controller(_config("pd_gradient"), replace=True)
    assert type(parse_controller({"kind": "pd_gradient"})) is mine
    unregister_controller("pd_gradient")  # the built-in class comes back
    assert type(parse_controller({"kind": "pd_gradient"})) is PDGradientConfig

    first = register_controller(_config("twice"))
    assert register_controller(first) is first  # the same class again: nothing changes
    with pytest.raises(ValueError, match=r"kind 'twice' exists \(registered, .*pass replace=True"):
        register_controller(_config("twice"))
    unregister_controller("twice")
    with pytest.raises(ScenarioError, match="unknown controller"):
        parse_controller({"kind": "twice"})
    with pytest.raises(ValueError, match="is built in"):
        unregister_controller("kinematic")


def test_an_unknown_kind_lists_the_built_in_and_registered_ones(clean_registry, monkeypatch):
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda **kw: [])
    register_controller(_config("my_pd"))
    with pytest.raises(ScenarioError) as e:
        parse_controller({"kind": "magic"})
    msg = str(e.value)
    assert msg.startswith("controller.kind = 'magic': unknown controller: use one of ")
    assert ", ".join(sorted(registry.BUILTIN_CONFIGS)) + " (built in)" in msg
    assert "my_pd (registered)" in msg and "\n" not in msg
    with pytest.raises(ScenarioError, match="must be a string"):
        parse_controller({"kind": 3})


def test_built_in_and_registered_kinds_never_read_entry_points(clean_registry, monkeypatch):
    calls = []
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda **kw: calls.append(kw) or [])
    register_controller(_config("my_pd"))
    for kind in (*registry.BUILTIN_CONFIGS, "fl", "adaptive", "my_pd"):
        parse_controller({"kind": kind})
    parse_controller({})  # the default kind
    assert calls == []
    with pytest.raises(ScenarioError):
        parse_controller({"kind": "elsewhere"})
    assert calls == [{"group": "phalanx.controllers"}]


# --- Entry points of installed packages --------------------------------------------------

PLUGIN = '''
from typing import Literal

from phalanx.config.controllers import ControllerConfig, Gain


class DemoConfig(ControllerConfig):
    kind: Literal["demo_pd"]
    kp: Gain = 1.0

    def build(self, *, m_true, J_true, L, n, dtype):
        from phalanx.arrays import const
        from phalanx.controllers.pd_gradient import PDGradient

        return PDGradient(k_p=const(self.kp, dtype), k_d=const(3.0, dtype),
                          m_model=const(m_true, dtype), J_model=const(J_true, dtype),
                          L=const(L, dtype))


def helper():
    return None
'''

ENTRY_POINTS = """
[phalanx.controllers]
demo_pd = phalanx_demo_plugin:DemoConfig
broken = phalanx_demo_plugin_missing:Config
wrong_kind = phalanx_demo_plugin:DemoConfig
not_a_config = phalanx_demo_plugin:helper
"""


@pytest.fixture
def installed_plugin(tmp_path, monkeypatch, clean_registry):
    """A package 'phalanx-demo-plugin' installed on sys.path: a module and its dist-info."""
    (tmp_path / "phalanx_demo_plugin.py").write_text(PLUGIN)
    info = tmp_path / "phalanx_demo_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: phalanx-demo-plugin\nVersion: 0.1\n"
    )
    (info / "entry_points.txt").write_text(ENTRY_POINTS)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    import sys

    sys.modules.pop("phalanx_demo_plugin", None)


def test_a_kind_of_an_installed_package_is_loaded_when_named(installed_plugin):
    assert "demo_pd" not in registry.CONFIGS  # nothing loaded before a scenario names it
    cfg = parse_controller({"kind": "demo_pd", "kp": 2.0})
    assert type(cfg).__module__ == "phalanx_demo_plugin" and cfg.kp == 2.0
    assert controller_kinds()["demo_pd"] == (
        "entry point 'demo_pd = phalanx_demo_plugin:DemoConfig' of package 'phalanx-demo-plugin'"
    )
    assert config_class("demo_pd") is type(cfg)
    with pytest.raises(ScenarioError) as e:  # strict keys, as for every kind
        parse_controller({"kind": "demo_pd", "kq": 2.0})
    assert str(e.value) == "unknown key 'controller.kq': remove it or check its spelling"


def test_an_installed_kind_runs_from_a_scenario_file(installed_plugin):
    import phalanx

    path = installed_plugin / "demo.toml"
    path.write_text(textwrap.dedent("""
        [robots]
        count = 3
        poses = [[1.0, 0.0, 0.0], [-0.5, 0.7, 1.0], [-0.4, -0.6, -1.0]]
        [formation]
        shape = "polygon"
        radius = 0.5
        [controller]
        kind = "demo_pd"
        kp = 2.0
        [simulation]
        dt = 0.01
        duration = 2.0
        record_every = 10
    """))
    r = phalanx.run(phalanx.load_scenario(path))
    shape = r.dataset["shape_error"].values
    assert not r.metrics["diverged"] and shape[-1] < 0.2 * shape[0]


@pytest.mark.parametrize("kind, message", [
    ("broken",
     "controller.kind = 'broken': entry point 'broken = phalanx_demo_plugin_missing:Config' "
     "of package 'phalanx-demo-plugin' cannot be loaded (ModuleNotFoundError: No module "
     "named 'phalanx_demo_plugin_missing'): fix or reinstall that package"),
    ("wrong_kind",
     "controller.kind = 'wrong_kind': entry point 'wrong_kind = phalanx_demo_plugin:DemoConfig' "
     "of package 'phalanx-demo-plugin' loads a config of kind 'demo_pd': name the entry point "
     "after the kind its class declares"),
    ("not_a_config",
     "controller.kind = 'not_a_config': entry point 'not_a_config = phalanx_demo_plugin:helper' "
     "of package 'phalanx-demo-plugin': helper is not a controller config: subclass "
     "phalanx.config.controllers.ControllerConfig"),
])
def test_a_broken_entry_point_gives_one_line(installed_plugin, kind, message):
    with pytest.raises(ScenarioError) as e:
        parse_controller({"kind": kind})
    assert str(e.value) == message
    assert kind not in registry.CONFIGS


def test_an_unknown_kind_lists_the_installed_ones(installed_plugin):
    with pytest.raises(ScenarioError) as e:
        parse_controller({"kind": "magic"})
    assert "broken, demo_pd, not_a_config, wrong_kind (installed)" in str(e.value)


def test_two_packages_with_one_kind_are_an_error(installed_plugin):
    other = installed_plugin / "other_plugin-1.0.dist-info"
    other.mkdir()
    (other / "METADATA").write_text("Metadata-Version: 2.1\nName: other-plugin\nVersion: 1.0\n")
    (other / "entry_points.txt").write_text(
        "[phalanx.controllers]\ndemo_pd = other_plugin:Config\n"
    )
    with pytest.raises(ScenarioError, match=r"installed by several packages \('other-plugin' "
                                            r"\(other_plugin:Config\), 'phalanx-demo-plugin'"):
        parse_controller({"kind": "demo_pd"})


# --- User formations ---------------------------------------------------------------------


def test_check_formation_errors_are_one_line():
    tri = regular_polygon(3, 1.0)
    f = potential_formation(lambda z: jnp.sum(z**2), target_points=tri)
    with pytest.raises(ScenarioError,
                       match=r"^formation: its target_distance is \(3, 3\) for 4 robots"):
        check_formation(f, 4)
    vector = potential_formation(lambda z: z**2, target_points=tri)
    with pytest.raises(ScenarioError, match=r"returns shape \(3, 2\), not a scalar"):
        check_formation(vector, 3)
    failing = potential_formation(lambda z: jnp.sum(z @ jnp.ones((3, 3))), target_points=tri)
    with pytest.raises(ScenarioError, match=r"^formation: the potential fails on z of shape "
                                            r"\(3, 2\) \(TypeError: .*\): make it a JAX "
                                            r"function") as e:
        check_formation(failing, 3)
    assert "\n" not in str(e.value)
    with pytest.raises(ScenarioError, match="has no potential, gradient_rate, shape_pairs"):
        check_formation(object(), 3)
    with pytest.raises(ValueError, match="give the target shape as target_points"):
        potential_formation(lambda z: jnp.sum(z**2))
    with pytest.raises(ValueError, match=r"target_points has shape \(3,\)"):
        potential_formation(lambda z: jnp.sum(z**2), target_points=[1.0, 2.0, 3.0])


def test_check_formation_converts_to_the_runs_dtype_and_keeps_parameters():
    tri = regular_polygon(3, 1.0)

    def weighted(z, params):
        return params["w"] * jnp.sum((z - z.mean(0) - tri) ** 2)

    f = potential_formation(weighted, target_points=tri, params={"w": 3.0})
    f32 = check_formation(f, 3, jnp.float32)
    assert f32.target_distance.dtype == jnp.float32 and f32.params["w"].dtype == jnp.float32
    z = jnp.asarray(1.3 * tri + np.array([0.2, -0.1]), jnp.float32)
    np.testing.assert_allclose(f32.gradient(z), 3.0 * 2 * 0.3 * tri, atol=1e-5)
    # one function wrapped twice is one static part: a compiled run is reused
    g = potential_formation(jnp.linalg.norm, target_points=tri)
    h = potential_formation(jnp.linalg.norm, target_points=tri)
    assert g.fn == h.fn and hash(g.fn) == hash(h.fn)
