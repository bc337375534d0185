"""What a person checks in a figure: no tick labels printed over each other (their
bounding boxes), legends that cover no data, a unit on every axis label, one colour per
robot in every figure and in the animation, and a zoomed time axis where a transient is
too fast for the whole run's axis. On short runs of Example I (a 0.4 s transient) and
of Example I with robot 3 failed from the start under 20 dB noise (Example III's setup)."""

import itertools
import re
from importlib.resources import files

import jax
import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.colors import to_rgb  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

import phalanx  # noqa: E402
from phalanx.config.scenario import load_scenario_dict  # noqa: E402
from phalanx.io import plotting as P  # noqa: E402

jax.config.update("jax_enable_x64", True)

EXAMPLE1 = files("phalanx") / "paper_examples" / "example1.toml"
UNIT = re.compile(r"\[[^\]]+\]")


def _scenario(duration, **tables):
    d = load_scenario_dict(EXAMPLE1)
    d["simulation"]["duration"] = duration
    d.update(tables)
    return phalanx.scenario_from_dict(d, "figures")


@pytest.fixture(scope="module")
def fast():
    """Example I for 4 s: the formation is reached in about 0.4 s."""
    return phalanx.run(_scenario(4.0))


@pytest.fixture(scope="module")
def failed():
    """Robot 3 stationary from t = 0, 20 dB noise: Example III's setup, 2 s."""
    return phalanx.run(_scenario(2.0, failures=[{"robot": 3, "time": 0.0}],
                                 sensing={"snr_db": 20.0}))


def _drawn(fig):
    if fig.get_layout_engine() is not None:
        fig.get_layout_engine().execute(fig)
    fig.canvas.draw()
    return fig.canvas.get_renderer()


def _overlaps(a, b, pad=0.0) -> bool:
    return (a.x0 < b.x1 - pad and b.x0 < a.x1 - pad and a.y0 < b.y1 - pad
            and b.y0 < a.y1 - pad)


def overlapping_tick_labels(fig) -> list[tuple[str, str]]:
    """Pairs of visible tick labels of one axis whose bounding boxes intersect."""
    r = _drawn(fig)
    bad = []
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            labels = [t for t in axis.get_ticklabels() if t.get_visible() and t.get_text()]
            lo, hi = sorted(axis.get_view_interval())
            labels = [t for t, loc in zip(axis.get_ticklabels(), axis.get_ticklocs(),
                                          strict=False)
                      if t.get_visible() and t.get_text() and lo <= loc <= hi]
            boxes = [(t.get_text(), t.get_window_extent(r)) for t in labels]
            for (ta, a), (tb, b) in itertools.combinations(boxes, 2):
                if _overlaps(a, b):
                    bad.append((ta, tb))
    return bad


def data_under_legends(fig) -> list[str]:
    """Data (line vertices, patch corners) of any axes lying inside a legend's box."""
    r = _drawn(fig)
    legends = [lg for ax in fig.axes if (lg := ax.get_legend()) is not None] + fig.legends
    bad = []
    for lg in legends:
        box = lg.get_window_extent(r)
        for ax in fig.axes:
            clip = ax.get_window_extent(r)
            for line in ax.get_lines():
                xy = np.column_stack(line.get_data()).astype(float)
                if not len(xy):
                    continue
                pts = line.get_transform().transform(xy)
                inside_ax = ((pts[:, 0] >= clip.x0) & (pts[:, 0] <= clip.x1)
                             & (pts[:, 1] >= clip.y0) & (pts[:, 1] <= clip.y1))
                inside = ((pts[:, 0] > box.x0) & (pts[:, 0] < box.x1)
                          & (pts[:, 1] > box.y0) & (pts[:, 1] < box.y1) & inside_ax)
                if inside.any():
                    bad.append(f"line {line.get_label()!r}")
            for patch in ax.patches:
                if _overlaps(patch.get_window_extent(r), box):
                    bad.append(f"patch {patch!r}")
    return bad


def _all_figures(run):
    out = {}
    for name, (fn, _) in P.FIGURES.items():
        fig = fn(run)
        if fig is not None:
            out[name] = fig
    return out


@pytest.fixture(scope="module")
def figures(fast, failed):
    # every figure of two runs is held open for this module's tests, on purpose
    plt.close("all")
    with plt.rc_context({"figure.max_open_warning": 0}):
        figs = {("fast", k): v for k, v in _all_figures(fast).items()}
        figs |= {("failed", k): v for k, v in _all_figures(failed).items()}
    yield figs
    for f in figs.values():
        plt.close(f)


def test_the_tick_label_check_sees_overprinted_labels():
    """The check itself: matplotlib's default symlog ticks with a linear part of 1 % of
    the peak (what the inputs figure had) put 10^-1, 0 and -10^-1 on top of each other."""
    fig, ax = plt.subplots(figsize=(5.8, 2.5))
    t = np.linspace(0, 30, 3001)
    ax.plot(t, 90 * np.exp(-5 * t) * np.cos(20 * t))
    ax.set_yscale("symlog", linthresh=0.9)
    assert overlapping_tick_labels(fig)
    plt.close(fig)


def test_no_tick_labels_overlap(figures):
    for key, fig in figures.items():
        assert overlapping_tick_labels(fig) == [], key


def test_inputs_and_speeds_use_decade_ticks_on_symlog_axes(figures):
    for name in ("inputs", "speeds"):
        fig = figures[("fast", name)]
        for ax in fig.axes:
            assert ax.get_yscale() == "symlog"
            lin = ax.yaxis.get_transform().linthresh
            assert np.log10(lin) == pytest.approx(round(np.log10(lin)))  # a decade
            ticks = [v for v in ax.get_yticks() if v != 0]
            assert ticks and all(abs(v) >= lin for v in ticks)
            assert np.allclose(np.log10(np.abs(ticks)), np.round(np.log10(np.abs(ticks))))


def test_legends_cover_no_data(figures):
    for key, fig in figures.items():
        assert data_under_legends(fig) == [], key


def test_every_axis_label_has_a_unit(figures):
    for key, fig in figures.items():
        labels = [(ax.get_xlabel(), ax.get_ylabel()) for ax in fig.axes]
        assert any(x for x, _ in labels) and any(y for _, y in labels), key
        for x, y in labels:
            for text in (x, y):
                assert not text or UNIT.search(text), (key, text)


def test_example3_legend_shows_the_failed_robot_as_drawn(figures):
    fig = figures[("failed", "trajectory")]
    ax = fig.axes[0]
    entries = dict(zip([t.get_text() for t in ax.get_legend().get_texts()],
                       ax.get_legend().legend_handles, strict=True))
    robot3 = next(h for label, h in entries.items() if label.startswith("robot 3"))
    assert "fails at 0 s" in next(k for k in entries if k.startswith("robot 3"))
    assert isinstance(robot3, Line2D)
    assert np.allclose(to_rgb(robot3.get_color()), P.robot_color(2))
    assert robot3.get_marker() == "x"
    assert np.allclose(to_rgb(robot3.get_markeredgecolor()), to_rgb(P.FAILED_MARK))
    # the end pose of robot 3 is filled in its own colour, with the cross on it
    end_faces = [p for p in ax.patches if p.get_facecolor()[3] > 0.9
                 and np.allclose(p.get_facecolor()[:3], P.robot_color(2))]
    assert end_faces, "robot 3's end pose is not drawn in its colour"


def _line_colors(fig) -> dict[str, tuple]:
    out = {}
    for ax in fig.axes:
        for line in ax.get_lines():
            m = re.match(r"robot (\d+)", str(line.get_label()))
            if m:
                out.setdefault(int(m.group(1)), set()).add(to_rgb(line.get_color()))
    return out


def test_a_robot_has_one_colour_in_every_figure_and_the_animation(figures, failed):
    from phalanx.io.animation import FrameRenderer

    seen: dict[int, set] = {}
    for fig in figures.values():
        for robot, cols in _line_colors(fig).items():
            seen.setdefault(robot, set()).update(cols)
    assert sorted(seen) == [1, 2, 3, 4, 5, 6]
    for robot, cols in seen.items():
        assert cols == {tuple(P.robot_color(robot - 1))}, robot
    ds = failed.dataset
    r = FrameRenderer(ds, size=320)
    try:
        r.render(len(ds["time"]) - 1)
        for i, body in enumerate(r.bodies):  # failed robot 3 included
            assert np.allclose(body.get_facecolor()[:3], P.robot_color(i)), i + 1
    finally:
        r.close()


def test_fast_transients_get_a_zoomed_time_axis(figures, fast):
    t = fast.dataset["time"].values
    end = P.action_end(t, fast.dataset["u"].values, fast.dataset["u_cmd"].values)
    assert 0.1 < end < 1.0
    for name in ("inputs", "speeds", "distances"):
        fig = figures[("fast", name)]
        left, right = fig.axes[0], fig.axes[1]
        assert left.get_xlim()[1] <= 0.5 * t[-1], name
        assert right.get_xlim() == pytest.approx((t[0], t[-1])), name
        assert "first" in fig.axes[-2].get_xlabel() or "first" in left.get_xlabel()
    # inputs: the zoom holds the action
    zoom = figures[("fast", "inputs")].axes[0].get_xlim()[1]
    assert zoom >= P.action_end(t, fast.dataset["v"].values) or zoom >= end


def test_action_end_and_zoom_of_known_signals():
    t = np.linspace(0, 30, 3001)
    a = np.exp(-t / 0.1)[:, None]
    # |a - a(T)| <= 2 % of its peak from t = 0.1 ln 50 = 0.391 s
    assert P.action_end(t, a) == pytest.approx(0.1 * np.log(50), abs=0.011)
    assert P.time_zoom(t, a) == 1.0  # 1.5 x 0.39 = 0.59, rounded up to a round number
    slow = np.exp(-t / 5)[:, None]  # acts over 20 s of 30: no zoom
    assert P.time_zoom(t, slow) is None
    assert P.action_end(t, np.ones((len(t), 2))) is None


def test_symlog_axis_decades():
    fig, ax = plt.subplots()
    ax.plot([0, 1], [-2609.0, 1.0])
    P.symlog_axis(ax, 2609.0)
    assert ax.yaxis.get_transform().linthresh == 10.0
    ticks = set(ax.yaxis.get_major_locator().tick_values(-1e4, 1e4))
    assert {0.0, 10.0, 100.0, 1000.0, 10000.0, -10.0, -10000.0} <= ticks
    plt.close(fig)


def test_complexity_figure_names_the_device_and_its_units(tmp_path, monkeypatch):
    """Fig. 2's figure: axis labels with units (µs, not us), the device as a person names
    it (not "cpu: cpu")."""
    import jax

    from phalanx.studies import complexity as C

    dev = C._device_text(jax.devices()[0])
    assert dev.startswith("CPU (") and "cores" in dev and "cpu: cpu" not in dev
    def row(n):  # the README's measured shape: flat for the proposed law, 8N for the SMC
        r = {"n": n, "gradient_s": 1e-5 * n}
        for k in C.available_kinds():
            flat = k == C.PROPOSED
            step = 1e-4 if flat else 1e-5 * n
            r |= {f"{k}_rules": 24 if flat else 8 * n, f"{k}_scalars": 54 if flat else 16 * n,
                  f"{k}_step_s": step, f"{k}_step_per_robot_s": step / n}
        return r

    rows = [row(n) for n in (2, 8, 32, 128, 512)]
    res = {"ns": [r["n"] for r in rows], "kinds": C.available_kinds(), "rows": rows,
           "device": dev}
    figs = []
    monkeypatch.setattr(plt, "close", lambda fig=None: figs.append(fig))
    C.complexity_figure(res, tmp_path / "c.png")
    fig = figs[0]
    for ax in fig.axes:
        for label in (ax.get_xlabel(), ax.get_ylabel()):
            assert UNIT.search(label), label
    assert any("[µs]" in ax.get_ylabel() for ax in fig.axes)
    assert any(dev in ax.get_title() for ax in fig.axes)
    assert overlapping_tick_labels(fig) == []
    assert data_under_legends(fig) == []
    plt.close(fig)
