"""The sweep report and the comparison figures as a person reads them:
``sweep-report --metric`` writes its own files beside the sweep's summary (which keeps its
shape-error columns), the success heatmap in percent with a colour bar in percent and cell
labels that contrast with their cells (WCAG ratio), a unit on every axis label (the sweep
axes' from their keys), the comparison's legends beside its data; and a missing extra is
one line with the pip command. On made-up sweep folders and comparisons (the report reads
only sweep.json and metrics/)."""

import json
import subprocess
import sys

import matplotlib
import numpy as np
import pandas as pd
import pytest

matplotlib.use("Agg")

from phalanx.io import plotting as P  # noqa: E402
from phalanx.studies.sweep import report as R  # noqa: E402


@pytest.fixture
def sweep_folder(tmp_path):
    """Two axes (snr 3 values x failed robot 2 values) x 4 seeds, known outcomes."""
    rng = np.random.default_rng(0)
    rows = []
    for snr in (10.0, 20.0, 30.0):
        for failed in ("none", "2"):
            for seed in range(4):
                settled = seed < {10.0: 1, 20.0: 3, 30.0: 4}[snr]
                rows.append({
                    "run_id": f"{snr}-{failed}-{seed}", "status": "ok", "seed": seed,
                    "sensing.snr_db": snr, "failed_robot": failed,
                    "shape_error": float(rng.uniform(1e-3, 1e-1)),
                    "final_potential": float(rng.uniform(1e-4, 1.0)),
                    "settling_time_s": float(rng.uniform(1, 9)) if settled else None,
                    "wall_time_s": 0.5,
                })
    (tmp_path / "metrics").mkdir()
    pd.DataFrame(rows).to_parquet(tmp_path / "metrics" / "part-0.parquet")
    (tmp_path / "sweep.json").write_text(json.dumps({
        "name": "made-up", "n_runs": len(rows), "seeds": [0, 1, 2, 3],
        "axes": [{"name": "sensing.snr_db", "field": "sensing.snr_db",
                  "values": [10.0, 20.0, 30.0]},
                 {"name": "failed_robot", "field": "failed_robot", "values": ["none", "2"]}],
    }))
    return tmp_path


def test_metric_report_keeps_the_summary(sweep_folder):
    R.write_report(sweep_folder)
    summary = (sweep_folder / "report" / "summary.md").read_text()
    assert "shape_error_median" in summary
    files = R.write_report(sweep_folder, metric="final_potential")
    names = {f.name for f in files}
    assert {"summary_final_potential.md", "summary_final_potential.csv",
            "final_potential_vs_sensing.snr_db.png"} <= names
    assert "summary.md" not in names
    assert (sweep_folder / "report" / "summary.md").read_text() == summary
    other = (sweep_folder / "report" / "summary_final_potential.md").read_text()
    assert "final_potential_p90" in other and "shape_error_median" in other
    index = json.loads((sweep_folder / "report" / "report.json").read_text())
    assert set(index["metrics"]) == {"shape_error", "final_potential"}
    assert "summary.md" in index["files"] and "summary_final_potential.md" in index["files"]
    assert R.summary_path(sweep_folder, "final_potential").name == "summary_final_potential.md"


def test_metric_report_first_writes_the_summary_too(sweep_folder):
    files = {f.name for f in R.write_report(sweep_folder, metric="final_potential")}
    assert {"summary.md", "summary_final_potential.md"} <= files
    assert "shape_error_median" in (sweep_folder / "report" / "summary.md").read_text()


def test_summary_numbers_are_rounded(sweep_folder):
    R.write_report(sweep_folder)
    md = (sweep_folder / "report" / "summary.md").read_text()
    cells = [c.strip() for line in md.splitlines() if line.startswith("| ")
             for c in line.strip("|").split("|")]
    for c in cells:
        try:
            float(c)
        except ValueError:
            continue
        digits = c.lower().split("e")[0].lstrip("-").replace(".", "").lstrip("0")
        assert len(digits) <= 3, c


def test_contrast_helpers():
    assert P.contrast_ratio((0, 0, 0), (1, 1, 1)) == pytest.approx(21.0)
    assert P.contrast_ratio((0.5, 0.5, 0.5), (0.5, 0.5, 0.5)) == pytest.approx(1.0)
    assert P.text_color_on((0.0, 0.4, 0.1)) == "w"  # dark green
    assert P.text_color_on((1.0, 1.0, 0.75)) == "k"  # pale yellow


def test_axis_labels_carry_the_unit_of_their_key():
    assert R.axis_label("communication.delay_s") == "communication.delay_s [s]"
    assert R.axis_label("communication.range_m") == "communication.range_m [m]"
    assert R.axis_label("sensing.snr_db") == "sensing.snr_db [dB]"
    assert R.axis_label("communication.dropout") == "communication.dropout [probability]"
    assert R.axis_label("robots.m") == "robots.m [kg]"
    assert R.axis_label("failed_robot") == "failed_robot [robot, 1-based]"
    assert R.axis_label("controller.k1") == "controller.k1 [scenario units]"
    assert R.axis_label("controller") == "controller"  # a named axis of several fields


def _keep_figures(monkeypatch) -> dict:
    """Figures saved while the patch holds, drawn, by the path they were saved to."""
    import matplotlib.pyplot as plt

    seen = {}
    savefig = matplotlib.figure.Figure.savefig

    def keep(fig, *a, **k):
        seen[str(a[0]) if a else "?"] = fig
        fig.canvas.draw()
        return savefig(fig, *a, **k)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep)
    monkeypatch.setattr(plt, "close", lambda *a: None)
    return seen


def _cell_labels_readable(ax, cmap_of_text) -> None:
    for t in ax.texts:
        cell = cmap_of_text(t)
        assert P.contrast_ratio(cell, matplotlib.colors.to_rgb(t.get_color())) >= 4.5, (
            t.get_text(), t.get_color())


def test_heatmap_in_percent_with_readable_labels(sweep_folder, monkeypatch):
    seen = _keep_figures(monkeypatch)
    R.write_report(sweep_folder)
    grid = next(f for p, f in seen.items() if "success_sensing" in p)
    ax, cbar = grid.axes
    assert "[%]" in cbar.get_ylabel() and "[%]" not in ax.get_title()
    lo, hi = ax.images[0].get_clim()
    assert (lo, hi) == (0, 100)
    texts = {(round(t.get_position()[1]), round(t.get_position()[0])): t for t in ax.texts}
    assert texts[(0, 0)].get_text() == "25" and texts[(2, 0)].get_text() == "100"
    im = ax.images[0]
    _cell_labels_readable(ax, lambda t: im.cmap(im.norm(float(t.get_text()))))
    _read_as_a_person_would(seen)


def _read_as_a_person_would(seen: dict) -> None:
    import matplotlib.pyplot as plt
    from test_figures_ux import data_under_legends, overlapping_tick_labels

    assert seen
    for path, fig in seen.items():
        assert data_under_legends(fig) == [], path
        assert overlapping_tick_labels(fig) == [], path
        for a in fig.axes:
            for label in (a.get_xlabel(), a.get_ylabel()):
                if label:
                    assert "[" in label and "]" in label, (path, label)
        plt.close(fig)


def test_comparison_figures_keep_legends_off_the_data_and_label_cells_readably(
        tmp_path, monkeypatch):
    from phalanx.studies.compare import Comparison, write_comparison_figures

    t = np.linspace(0, 5, 200)
    comp = Comparison(name="made-up", cases=["nominal", "20 dB"],
                      controllers=["feedback_linearization", "pd_gradient", "fuzzy_smc"])
    for k, case in enumerate(comp.cases):
        for j, c in enumerate(comp.controllers):
            diverged = (case, c) == ("20 dB", "fuzzy_smc")
            decay = np.exp(-(j + 1) * t)
            comp.series[(case, c)] = {"t": t, "shape_error": 0.5 * decay + 1e-4 * (k + 1),
                                      "potential": decay**2 + 1e-8,
                                      "effort_rate": 10 * decay + 1e-3}
            comp.rows.append({"case": case, "controller": c, "diverged": diverged,
                              "shape_error": None if diverged else 10.0 ** (-1 - j - k)})
    seen = _keep_figures(monkeypatch)
    paths = write_comparison_figures(comp, tmp_path)
    assert {p.name for p in paths} >= {"shape_error.png", "potential.png", "effort.png",
                                       "summary.png"}
    heat = next(f for p, f in seen.items() if p.endswith("summary.png"))
    ax = heat.axes[0]
    im = ax.images[0]
    labels = {t.get_text() for t in ax.texts}
    assert labels == {"div", "-1.0", "-2.0", "-3.0"}
    _cell_labels_readable(ax, lambda t: im.cmap.get_bad() if t.get_text() == "div"
                          else im.cmap(im.norm(float(t.get_text()))))
    assert "[m]" in heat.axes[1].get_ylabel()
    _read_as_a_person_would(seen)


def _blocked(modules: set[str], code: str) -> subprocess.CompletedProcess:
    """Run code in a Python where the given top-level modules cannot be imported."""
    prelude = (
        "import sys\n"
        "class _Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        f"        if name.split('.')[0] in {sorted(modules)!r}:\n"
        "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
        "        return None\n"
        "sys.meta_path.insert(0, _Block())\n"
    )
    return subprocess.run([sys.executable, "-c", prelude + code], capture_output=True,
                          text=True, timeout=120)


def test_a_missing_extra_is_one_line_with_the_pip_command(sweep_folder, tmp_path):
    main = "from phalanx.cli.app import main; main(sys.argv[1:])"
    p = _blocked({"distributed", "dask"},
                 "sys.argv[1:] = ['sweep', 'examples/studies/tiny.toml', '--out', "
                 f"{str(tmp_path / 'x')!r}]\n" + main)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines() == [
        "error: phalanx sweep needs the 'sweep' extra (distributed is not installed): "
        "pip install 'phalanx[sweep]'"]
    p = _blocked({"pyarrow"}, f"sys.argv[1:] = ['sweep-report', {str(sweep_folder)!r}]\n" + main)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    assert "pip install 'phalanx[sweep]'" in p.stderr
    # any other place that imports a module of an extra
    p = _blocked({"distributed"}, "sys.argv[1:] = ['x']\nimport phalanx.cli.app as a\n"
                 "a.app.command('x')(lambda: __import__('distributed'))\n" + main)
    assert p.returncode == 2, p.stderr
    assert "error: this needs the 'sweep' extra" in p.stderr and "Traceback" not in p.stderr


def test_mp4_without_the_video_extra_is_one_line(tmp_path):
    code = (
        "import numpy as np, xarray as xr\n"
        "from phalanx.io.animation import AnimationError, _write_mp4\n"
        "from pathlib import Path\n"
        "try:\n"
        f"    _write_mp4(iter([]), Path({str(tmp_path / 'a.mp4')!r}), 10.0, 160)\n"
        "except AnimationError as e:\n"
        "    print(e)\n"
    )
    p = _blocked({"imageio_ffmpeg"}, code)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == ("a.mp4: MP4 needs the 'video' extra (imageio_ffmpeg is not "
                                "installed): pip install 'phalanx[video]', or write a .gif")


def _slow_exit():
    """In a worker: make its interpreter's exit take 6 s (as JAX's teardown can on a busy
    machine), beyond the nanny's 4 s."""
    import atexit
    import time

    atexit.register(time.sleep, 6.0)
    return True


@pytest.mark.parametrize("with_plugin", [False, True])
def test_own_workers_end_without_the_nannys_kill_warning(with_plugin, caplog):
    """A worker slow to exit is killed by its nanny with a warning; the sweep's own
    LocalCluster registers a plugin that ends each worker at once when it closes."""
    import logging

    from distributed import Client, LocalCluster

    from phalanx.studies.sweep.engine import _exit_at_close

    cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=logging.WARNING)
    client = Client(cluster)
    try:
        if with_plugin:
            client.register_plugin(_exit_at_close(), name="phalanx-exit-at-close")
        assert client.run(_slow_exit)
        with caplog.at_level(logging.WARNING, logger="distributed.nanny"):
            client.close()
            cluster.close()
    finally:
        client.close()
        cluster.close()
    killed = [r for r in caplog.records if "still alive" in r.getMessage()]
    assert bool(killed) is (not with_plugin), [r.getMessage() for r in caplog.records]


def test_progress_line_says_what_its_rate_is():
    import io

    from phalanx.studies.sweep.engine import Progress

    out = io.StringIO()
    p = Progress(10, 0, quiet=False, stream=out, workers=2)
    p.t0 -= 10.0  # ten seconds since the start, compilation included
    p.update(5, busy_s=2.5)  # two workers at 2 runs/s each while computing
    line = out.getvalue()
    assert "4.00 runs/s computing" in line
    # the ETA at the rate since the start: 5 runs left at 0.5 runs/s
    assert "0.50 runs/s since the start" in line and "ETA 10 s" in line, line


def test_the_communication_study_figure_draws_every_run(tmp_path, monkeypatch):
    """examples/studies/communication_figure.py on a made-up sweep folder: a point per run
    that did not diverge and a cross per diverged run, in the panel of its range."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parent.parent / "examples" / "studies" / "communication_figure.py"
    spec = importlib.util.spec_from_file_location("communication_figure", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rows = []
    for kind in ("feedback_linearization", "adaptive_fuzzy_hinf", "kinematic"):
        for delay in (0.0, 0.1):
            for dropout in (0.0, 0.3, 0.6):
                for rng in ("none", "1.2"):
                    bad = kind == "adaptive_fuzzy_hinf" and rng == "1.2" and dropout == 0.6
                    rows.append({"controller": json.dumps([kind, "none"]), "status":
                                 "non-finite state" if bad else "ok",
                                 "communication.delay_s": delay,
                                 "communication.dropout": dropout,
                                 "communication.range_m": rng, "shape_error": 0.01})
    (tmp_path / "metrics").mkdir()
    pd.DataFrame(rows).to_parquet(tmp_path / "metrics" / "part-0.parquet")
    seen = _keep_figures(monkeypatch)
    out = mod.draw(tmp_path, tmp_path / "fig.png")
    assert out.exists()
    fig = next(iter(seen.values()))
    everyone, short = fig.axes[:2]
    assert "everyone" in everyone.get_title() and "1.2 m" in short.get_title()

    def count(ax, top):
        return sum(int(np.sum((c.get_offsets()[:, 1] >= 1.0) == top))
                   for c in ax.collections)

    assert count(everyone, top=False) == 18 and count(everyone, top=True) == 0
    assert count(short, top=False) == 16 and count(short, top=True) == 2
    _read_as_a_person_would(seen)
    r = subprocess.run([sys.executable, str(path), str(tmp_path / "nowhere"), "x.png"],
                       capture_output=True, text=True, check=False)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert r.stderr.strip().startswith("error:") and "--out FOLDER" in r.stderr
