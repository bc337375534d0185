"""Figures, animations and progress: what a user sees of a run.

Animations must have the expected number of frames and show the robots and the target
shape; ``phalanx plot`` must redraw every figure from a saved result without running
anything; the progress bar's chunked simulation must give the one-call trajectory.
"""

import io
import itertools
import json
from importlib.resources import files

import jax
import numpy as np
import pytest
from conftest import cli

import phalanx
from phalanx.config.scenario import load_scenario_dict

jax.config.update("jax_enable_x64", True)

EXAMPLE1 = files("phalanx") / "paper_examples" / "example1.toml"


def short_example1(duration: float = 2.0, **tables) -> phalanx.Scenario:
    """Example I cut to a few seconds (optionally with tables changed or added)."""
    d = load_scenario_dict(EXAMPLE1)
    d["simulation"]["duration"] = duration
    for k, v in tables.items():
        d[k] = v
    return phalanx.scenario_from_dict(d, "short example1")


@pytest.fixture(scope="module")
def result():
    return phalanx.run(short_example1())


@pytest.fixture(scope="module")
def failed_result():
    """Robot 3 stationary from t = 0 (as in Example III), robot 5 failing at t = 1 s."""
    return phalanx.run(short_example1(failures=[{"robot": 3, "time": 0.0},
                                                {"robot": 5, "time": 1.0}]))


@pytest.fixture(scope="module")
def result_file(result, tmp_path_factory):
    return result.save(tmp_path_factory.mktemp("run") / "result.nc")



# --- animation ------------------------------------------------------------------


def test_frame_plan_bounds_long_runs():
    from phalanx.io.animation import frame_plan

    idx, fps, length = frame_plan(3001, 30.0, fps=20, max_frames=100)
    assert len(idx) == 100 and idx[0] == 0 and idx[-1] == 3000
    # length kept, rate lowered
    assert length == pytest.approx(15.0) and fps == pytest.approx(100 / 15)
    idx, fps, length = frame_plan(3001, 30.0, fps=10, duration=4)
    assert len(idx) == 40 and fps == 10 and length == pytest.approx(4)
    idx, fps, length = frame_plan(11, 0.1, fps=20, duration=2)  # fewer records than frames
    assert len(idx) == 11 and length == pytest.approx(2)
    assert np.all(np.diff(idx) > 0)


def test_animate_gif_and_mp4_have_the_expected_frames(result, tmp_path):
    import imageio_ffmpeg
    from PIL import Image

    from phalanx.io.animation import animate

    gif = animate(result, tmp_path / "a.gif", fps=10, duration=1.2, size=320)
    assert gif.n_frames == 12 and gif.fps == 10 and gif.frame_times[-1] == pytest.approx(2.0)
    with Image.open(tmp_path / "a.gif") as im:
        assert im.n_frames == 12 and im.size == (320, 320)
        assert im.info["duration"] == 100
    mp4 = animate(result, tmp_path / "sub" / "a.mp4", fps=10, duration=1.2, size=320)
    frames, secs = imageio_ffmpeg.count_frames_and_secs(str(tmp_path / "sub" / "a.mp4"))
    assert mp4.n_frames == frames == 12 and secs == pytest.approx(1.2, abs=0.05)


def test_animate_command_gif_and_mp4(result_file, tmp_path, capsys):
    import imageio_ffmpeg
    from PIL import Image

    code, out, err = cli(capsys, "animate", result_file, "--out", tmp_path / "run.gif",
                         "--fps", 8, "--duration", 1, "--size", 256)
    assert code == 0, err
    assert "8 frames" in err and out == ""
    with Image.open(tmp_path / "run.gif") as im:
        assert im.n_frames == 8
    code, _, err = cli(capsys, "animate", result_file, "--out", tmp_path / "run.mp4",
                       "--max-frames", 6, "--duration", 2, "--size", 256, "--until", 1.0)
    assert code == 0, err
    assert imageio_ffmpeg.count_frames_and_secs(str(tmp_path / "run.mp4"))[0] == 6
    assert "t = 0 to 1 s" in err


def _pixel(renderer, x, y):
    """Image (row, column) of data point (x, y) in the arena axes of a frame."""
    px, py = renderer.ax.transData.transform((x, y))
    return round(renderer.size - py), round(px)


def test_frames_show_robots_target_and_failures(failed_result):
    from phalanx.io.animation import FrameRenderer
    from phalanx.io.plotting import fitted_target_ring, robot_color

    ds = failed_result.dataset
    r = FrameRenderer(ds, size=480)
    try:
        k = len(ds["time"]) - 1
        img = r.render(k).astype(float) / 255
        assert img.shape == (480, 480, 3)
        for i in range(6):
            x, y, th = (float(ds[v][k, i]) for v in ("x", "y", "theta"))
            # failed robots keep their colour (and get a cross on top, checked below): points
            # inside the body in its frame, some of them clear of the cross's diagonals
            want = np.array(matplotlib_rgb(robot_color(i)))
            best = np.inf
            c, s_ = np.cos(th), np.sin(th)
            for a, b in ((-0.3, 0), (0.5, 0), (0.4, 0.3), (0.4, -0.3), (-0.4, 0.3), (-0.4, -0.3),
                         (0, 0.4), (0, -0.4)):
                row, col = _pixel(r, x + r.rsize * (a * c - b * s_), y + r.rsize * (a * s_ + b * c))
                patch = img[row - 1:row + 2, col - 1:col + 2].reshape(-1, 3)
                best = min(best, float(np.min(np.abs(patch - want).sum(1))))
            assert best < 0.15, f"robot {i + 1} not drawn at its pose"
        # the dashed target outline: dark pixels along the fitted polygon
        ring = fitted_target_ring(ds, ds["z"].values[k])
        pts = np.concatenate([np.linspace(a, b, 40, endpoint=False)
                              for a, b in itertools.pairwise(ring)])
        dark = 0
        for p in pts:
            row, col = _pixel(r, *p)
            dark += img[row - 1:row + 2, col - 1:col + 2].sum(-1).min() < 0.6
        assert dark / len(pts) > 0.4
        # failed robots: red crosses at robots 3 and 5
        assert (sorted(np.round(r.cross.get_xdata(), 6))
                == sorted(np.round(ds["x"].values[k, [2, 4]], 6)))
        assert "failed: 3, 5" in r.text.get_text() and "t = 2.00 s" in r.text.get_text()
        r.render(50)  # t = 0.5 s: robot 5 not failed yet
        assert list(np.round(r.cross.get_xdata(), 6)) == [round(float(ds["x"][50, 2]), 6)]
    finally:
        r.close()


def matplotlib_rgb(color):
    from matplotlib.colors import to_rgb

    return to_rgb(color)


def test_bad_animation_options_are_one_line_errors(result, tmp_path):
    from phalanx.io.animation import AnimationError, animate

    for kw, word in (({"fps": 0}, "fps"), ({"size": 20}, "size"), ({"until": -1.0}, "until"),
                     ({"duration": -2.0}, "duration"), ({"max_frames": 0}, "max_frames")):
        with pytest.raises(AnimationError, match=word):
            animate(result, tmp_path / "x.gif", **kw)
    with pytest.raises(AnimationError, match=r"\.gif or \.mp4"):
        animate(result, tmp_path / "x.avi")


# --- figures --------------------------------------------------------------------


def test_plot_redraws_every_figure_from_the_file_without_rerunning(result_file, tmp_path, capsys,
                                                                    monkeypatch):
    import phalanx.runner
    import phalanx.sim.loop

    def no_run(*a, **k):
        raise AssertionError("phalanx plot must not simulate")

    monkeypatch.setattr(phalanx.runner, "run", no_run)
    monkeypatch.setattr(phalanx.sim.loop, "run", no_run)
    names = ["trajectory", "potential", "shape_error", "distances", "inputs", "speeds",
             "controller"]
    code, _, err = cli(capsys, "plot", result_file, "--out", tmp_path / "png")
    assert code == 0, err
    for n in names:
        assert (tmp_path / "png" / f"{n}.png").read_bytes().startswith(b"\x89PNG"), n
    for fmt, magic in (("svg", b"<?xml"), ("pdf", b"%PDF")):  # vector formats, for print
        code, _, err = cli(capsys, "plot", result_file, "--out", tmp_path / fmt, "--format", fmt,
                           "--figure", "trajectory", "--figure", "inputs")
        assert code == 0, err
        for n in ("trajectory", "inputs"):
            assert (tmp_path / fmt / f"{n}.{fmt}").read_bytes().startswith(magic), (fmt, n)
    code, _, err = cli(capsys, "plot", result_file, "--out", tmp_path / "two",
                       "--figure", "potential", "--figure", "trajectory", "--report")
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == [
        "manifest.json", "potential.png", "report.html", "trajectory.png"]
    listed = json.loads((tmp_path / "two" / "manifest.json").read_text())["files"]
    assert listed == ["potential.png", "report.html", "trajectory.png"]
    # its own files are redrawn without asking; a file no phalanx command wrote is not
    code, _, err = cli(capsys, "plot", result_file, "--out", tmp_path / "two",
                       "--figure", "potential")
    assert code == 0, err
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "potential.png").write_text("my own figure")
    code, _, err = cli(capsys, "plot", result_file, "--out", tmp_path / "mine",
                       "--figure", "potential")
    assert code == 2 and "potential.png" in err and "--overwrite" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert (tmp_path / "mine" / "potential.png").read_text() == "my own figure"
    code, _, err = cli(capsys, "plot", result_file, "--out", tmp_path / "mine",
                       "--figure", "potential", "--overwrite")
    assert code == 0, err
    assert (tmp_path / "mine" / "potential.png").read_bytes().startswith(b"\x89PNG")


def test_svg_figures_are_reproducible(result, tmp_path):
    from phalanx.io.plotting import write_all_figures

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = write_all_figures(result, tmp_path / "a", "svg", names=["trajectory", "potential"])
    b = write_all_figures(result, tmp_path / "b", "svg", names=["trajectory", "potential"])
    for n in a:
        assert a[n].read_bytes() == b[n].read_bytes(), n


def test_figures_have_units_legends_and_paper_labels(result, failed_result):
    import matplotlib.pyplot as plt

    from phalanx.io.plotting import FIGURES

    for name, (fn, caption) in FIGURES.items():
        fig = fn(result.dataset)
        assert fig is not None, name
        for ax in fig.axes:
            if ax.get_xlabel():
                assert "[" in ax.get_xlabel(), (name, ax.get_xlabel())
            if ax.get_ylabel():  # (the zoomed time axes share the y label of their row)
                assert "[" in ax.get_ylabel(), (name, ax.get_ylabel())
        assert any(ax.get_legend() is not None for ax in fig.axes), name
        assert caption
        plt.close(fig)
    assert "Fig. 3a" in FIGURES["trajectory"][1] and "Fig. 3b" in FIGURES["potential"][1]
    fig = FIGURES["trajectory"][0](failed_result.dataset)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert "failed (stationary)" in labels and "target shape (fitted)" in labels
    plt.close(fig)
    fig = FIGURES["potential"][0](failed_result.dataset)
    assert any("robot 5 fails" in t.get_text() for t in fig.axes[0].texts)
    plt.close(fig)


def test_old_plotting_api_still_works(result, tmp_path):
    from phalanx.io.plotting import plot_potential, plot_trajectory, write_run_figures

    paths = write_run_figures(result.dataset, tmp_path)
    assert [p.name for p in paths] == ["trajectory.png", "potential.png"]
    for fn in (plot_trajectory, plot_potential):
        fig = fn(result)  # a Result works as well as its dataset
        assert fig.axes


# --- progress -------------------------------------------------------------------


def test_chunked_simulation_is_the_one_call_simulation():
    from phalanx import runner
    from phalanx.cli import progress
    from phalanx.config.scenario import build

    s = short_example1(sensing={"snr_db": 20.0})  # noise: the PRNG keys must carry over too
    d = s.model_dump()
    d["simulation"]["record_every"] = 2
    built = build(phalanx.scenario_from_dict(d))
    one, _ = runner.simulate_built(built)
    seen = []
    chunked, _ = progress.simulate_chunked(built, lambda t, n, w: seen.append((t, n)), length=10)
    assert len(seen) == 10 and seen[-1][1] == 200 and seen[-1][0] == pytest.approx(2.0)
    assert [n for _, n in seen] == list(range(20, 201, 20))
    for f in ("t", "plant", "u_cmd", "u", "d", "potential"):
        a, b = np.asarray(getattr(one, f)), np.asarray(getattr(chunked, f))
        assert a.shape == b.shape, f
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12, err_msg=f)
    for k in one.aux:
        np.testing.assert_allclose(chunked.aux[k], one.aux[k], rtol=1e-12, atol=1e-12)
    assert int(chunked.n_valid) == int(one.n_valid) and int(chunked.status) == int(one.status)


def test_progress_bar_shows_simulated_time_and_rate():
    from rich.console import Console

    from phalanx.cli import progress

    assert progress.chunk_length(3000) == 30 and progress.chunk_length(7) is None
    buf = io.StringIO()
    console = Console(file=buf, force_terminal=True, width=140)
    s = short_example1()
    with progress.ProgressBar(total_runs=2, console=console) as bar:
        cb = bar.start_run("short", s.simulation.duration, s.simulation.n_steps)
        res = progress.run(s, cb)
        bar.finish_run()
    text = buf.getvalue()
    assert "t = 2/2 s" in text and "2 runs" in text
    assert res.metrics["final_potential"] == pytest.approx(
        phalanx.run(s).metrics["final_potential"], rel=1e-9)


def test_no_progress_bar_off_a_terminal(capsys):
    from phalanx.cli.app import show_progress

    assert not show_progress()  # pytest captures stderr: not a terminal
    assert not show_progress(quiet=True) and not show_progress(as_json=True)


def test_run_json_prints_only_json(tmp_path, capsys):
    code, out, err = cli(capsys, "run", short_example1_file(tmp_path), "--out", tmp_path / "o",
                         "--json")
    assert code == 0, err
    m = json.loads(out)
    assert m["duration_s"] == pytest.approx(2.0) and err == ""
    assert {"trajectory.png", "potential.png", "report.html", "result.nc", "metrics.json"} <= {
        p.name for p in (tmp_path / "o").iterdir()}


def short_example1_file(tmp_path):
    p = tmp_path / "short.toml"
    p.write_text(EXAMPLE1.read_text().replace("duration = 30.0", "duration = 2.0"))
    return p
