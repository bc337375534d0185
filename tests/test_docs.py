"""The documents run as written: the python blocks of docs/differentiability.md (in one
namespace, from the checkout's root) and the notebook docs/quickstart.ipynb (executed with
nbclient, skipped where it is not installed); docs/gpu.md and the README's links exist."""

import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), re.DOTALL)


def test_differentiability_example_runs(capsys):
    doc = DOCS / "differentiability.md"
    blocks = _python_blocks(doc)
    assert blocks
    namespace: dict = {"__name__": "differentiability"}
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        for i, code in enumerate(blocks):
            exec(compile(code, f"{doc.name} block {i + 1}", "exec"), namespace)  # noqa: S102 - the point
    finally:
        os.chdir(cwd)
    out = capsys.readouterr().out
    assert "dF(T)/dk1 = " in out and "central difference" in out
    assert float(namespace["dF_dk1"]) != 0.0


def test_quickstart_notebook_executes(tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    nb = nbformat.read(DOCS / "quickstart.ipynb", as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=120, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    html = [o["data"]["text/html"] for o in outputs if "text/html" in o.get("data", {})]
    assert any("phalanx-result" in h and "<img" in h and "settling time" in h for h in html)
    assert any("data:image/gif;base64," in h for h in html)  # the animation
    assert any("image/png" in o.get("data", {}) for o in outputs)  # the figure


def test_gpu_doc_and_readme_links():
    gpu = (DOCS / "gpu.md").read_text()
    assert "jax[cuda12]" in gpu and "float64" in gpu
    readme = (ROOT / "README.md").read_text()
    api = readme.split("## Python API", 1)[1]
    for name in ("quickstart.ipynb", "differentiability.md", "gpu.md"):
        assert f"(docs/{name})" in api
        assert (DOCS / name).is_file()


def test_readme_images_exist():
    """The README shows a figure of each kind and the animation of Example I: every image
    it links is in docs/img."""
    readme = (ROOT / "README.md").read_text()
    images = set(re.findall(r"\]\((docs/img/[^)]+)\)", readme))
    images |= set(re.findall(r'<img src="(docs/img/[^"]+)"', readme))
    assert "docs/img/example1.gif" in images
    from phalanx.io.plotting import FIGURES

    for name in FIGURES:
        assert any(name in i for i in images), name
    for i in images:
        assert (ROOT / i).is_file(), i
