"""The package's layers: each imports only layers below it (or its own), with no cycles.

The import graph is read from the source (every ``import`` statement, those inside
functions too), so a lazy import counts as a dependency like any other.
"""

import ast
import pathlib

import pytest

SRC = pathlib.Path(__file__).resolve().parents[1] / "src" / "phalanx"

# lowest first; a module may import modules of its own layer or of any layer below
LAYERS = [
    ("base", ("phalanx._version", "phalanx.errors", "phalanx.arrays", "phalanx.pytrees")),
    ("model", ("phalanx.model",)),
    ("controllers", ("phalanx.controllers",)),
    ("sim", ("phalanx.sim",)),
    ("analysis", ("phalanx.analysis",)),
    ("config", ("phalanx.config",)),
    ("io", ("phalanx.io",)),
    ("runner", ("phalanx.runner",)),
    ("studies", ("phalanx.studies", "phalanx.env", "phalanx.live", "phalanx.tune")),
    ("cli", ("phalanx.cli",)),
]


def _modules() -> dict[str, pathlib.Path]:
    mods = {}
    for p in SRC.rglob("*.py"):
        parts = p.relative_to(SRC.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        mods[name] = p
    return mods


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    graph = {}
    for name, path in mods.items():
        pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                subs = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in mods]
                # `from pkg import submodule` depends on the submodule; any other name on pkg
                if len(subs) < len(node.names) and target in mods:
                    deps.add(target)
                deps.update(subs)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name in mods)
        deps.discard(name)
        graph[name] = deps
    return graph


def _layer(module: str) -> int | None:
    for i, (_, prefixes) in enumerate(LAYERS):
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return i
    return None


def _cycles(graph):
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_every_module_has_a_layer():
    unplaced = [m for m in _graph() if m != "phalanx" and _layer(m) is None]
    assert not unplaced, f"modules outside every layer: {unplaced}"


def test_no_import_cycles():
    assert _cycles(_graph()) == []


def test_layers_import_only_downwards():
    bad = []
    for mod, deps in _graph().items():
        if mod == "phalanx":  # the curated top-level API re-exports from every layer
            continue
        for dep in deps:
            if dep == "phalanx":
                bad.append(f"{mod} imports the top-level package (import the module instead)")
            elif _layer(dep) > _layer(mod):
                bad.append(f"{mod} ({LAYERS[_layer(mod)][0]}) imports {dep} "
                           f"({LAYERS[_layer(dep)][0]})")
    assert not bad, "\n".join(sorted(bad))


def test_the_checker_sees_a_cycle_and_an_upward_import():
    # the checks above must be able to fail
    assert _cycles({"a": {"b"}, "b": {"a"}}) == [["a", "b"]]
    assert _layer("phalanx.model.robots") < _layer("phalanx.sim.loop") < _layer("phalanx.cli.app")


@pytest.mark.parametrize("module", ["phalanx", "phalanx.sim", "phalanx.sim.compiled",
                                    "phalanx.runner", "phalanx.cli.app", "phalanx.studies.sweep"])
def test_import_changes_nothing_global(module):
    import os
    import subprocess
    import sys

    code = (
        "import os, json; before = dict(os.environ); import jax; flags = jax.config.values.copy();"
        f"import {module};"
        "after = dict(os.environ);"
        "changed = {k for k in set(before) | set(after) if before.get(k) != after.get(k)};"
        "jchanged = {k for k, v in jax.config.values.items() if flags.get(k) != v};"
        "print(json.dumps([sorted(changed), sorted(jchanged)]))"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True)
    assert out.stdout.strip() == "[[], []]", out.stdout + out.stderr
