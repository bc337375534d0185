"""What a person sees in an animation: frames spread by the motion (a time warp by arc
length, so that a transient of 0.4 s in a 4 s run is not over by frame 2), each robot's
number beside it, and a small preview laid out at its size (no text over the legend, no
label cut off at the frame's edge)."""

import itertools
from importlib.resources import files

import jax
import numpy as np
import pytest
import xarray as xr

import phalanx
from phalanx.config.scenario import load_scenario_dict
from phalanx.io import animation as A
from phalanx.io import plotting as P

jax.config.update("jax_enable_x64", True)

EXAMPLE1 = files("phalanx") / "paper_examples" / "example1.toml"


@pytest.fixture(scope="module")
def run():
    """Example I for 4 s, robot 3 failed from the start (the formation forms in ~0.4 s)."""
    d = load_scenario_dict(EXAMPLE1)
    d["simulation"]["duration"] = 4.0
    d["failures"] = [{"robot": 3, "time": 0.0}]
    return phalanx.run(phalanx.scenario_from_dict(d, "anim"))


def _still_after_half(n_t=401, n=2):
    """Made-up run: robots move at 1 m/s along x for the first half of 10 s, then stop."""
    t = np.linspace(0, 10, n_t)
    x = np.minimum(t, 5.0)[:, None] + np.arange(n)[None, :]
    zeros = np.zeros((n_t, n))
    z = np.stack([x + 0.1, zeros], -1)
    return xr.Dataset({"x": (("time", "robot"), x), "y": (("time", "robot"), zeros),
                       "z": (("time", "robot", "axis"), z)}, coords={"time": t})


def test_motion_progress_is_arc_length_blended_with_time():
    ds = _still_after_half()
    p = A.motion_progress(ds)
    w = A.MOTION_TIME_SHARE
    t = ds["time"].values
    half = np.searchsorted(t, 5.0)
    # all the motion is in the first half: progress (1 - w) + w/2 at t = 5 s
    assert p[half] == pytest.approx((1 - w) + w / 2)
    assert p[0] == 0 and p[-1] == pytest.approx(1.0)
    # in the still half it advances with time only
    assert np.allclose(np.diff(p[half:]), w * np.diff(t[half:]) / 10)
    assert np.all(np.diff(p) >= 0)


def test_frame_plan_spreads_frames_by_progress():
    ds = _still_after_half()
    p = A.motion_progress(ds)
    idx, fps, length = A.frame_plan(len(p), 10.0, fps=10, duration=4.0, progress=p)
    assert len(idx) == 40 and np.all(np.diff(idx) > 0) and idx[0] == 0 and idx[-1] == 400
    t = ds["time"].values[idx]
    moving = np.mean(t <= 5.0)
    w = A.MOTION_TIME_SHARE
    assert moving == pytest.approx((1 - w) + w / 2, abs=0.04)  # 87.5 % of frames, not 50 %
    # equal steps of progress between frames (to the record spacing)
    dp = np.diff(p[idx])
    assert np.allclose(dp, 1 / 39, atol=np.max(np.diff(p)) + 1e-12)
    plain, _, _ = A.frame_plan(len(p), 10.0, fps=10, duration=4.0)
    assert np.mean(ds["time"].values[plain] <= 5.0) == pytest.approx(0.5, abs=0.03)


def test_the_transient_gets_the_frames(run):
    """The formation forms in the first 0.5 s of 4 s: evenly in time that is 1/8 of the
    frames; by the motion warp it is the share of the progress made by then."""
    ds = run.dataset
    t = ds["time"].values
    p = A.motion_progress(ds)
    early = t <= 0.5
    _, idx, fps, _, _ = A._prepare(run, fps=20, duration=4.0, max_frames=80, size=320,
                                   trail=None, until=None, warp="motion")
    share = np.mean(early[idx])
    # as many frames as the progress made by 0.5 s asks for, or as there are records
    # (frames are distinct records: the fastest part of the run gets one frame a record)
    wanted = min(p[early][-1], early.sum() / len(idx))
    assert wanted - 3 / 80 <= share <= p[early][-1] + 1 / 80, (share, wanted)
    assert share > 0.5, share
    _, idx_t, _, _, _ = A._prepare(run, fps=20, duration=4.0, max_frames=80, size=320,
                                   trail=None, until=None, warp="time")
    assert np.mean(early[idx_t]) == pytest.approx(0.125, abs=2 / 80)
    with pytest.raises(A.AnimationError, match="warp = 'fast': use one of motion, time"):
        A._prepare(run, fps=20, duration=4.0, max_frames=80, size=320, trail=None,
                   until=None, warp="fast")


def test_robots_carry_their_numbers(run):
    ds = run.dataset
    r = A.FrameRenderer(ds, size=400)
    try:
        k = len(ds["time"]) - 1
        r.render(k)
        assert [t.get_text() for t in r.numbers] == ["1", "2", "3", "4", "5", "6"]
        for i, num in enumerate(r.numbers):
            x, y = num.get_position()
            d = np.hypot(x - ds["x"].values[k, i], y - ds["y"].values[k, i])
            assert d < 4 * r.rsize  # beside its robot
            assert np.allclose(P.matplotlib.colors.to_rgb(num.get_color()), P.robot_color(i))
    finally:
        r.close()


def _boxes(r):
    fig = r.fig
    rend = fig.canvas.get_renderer()
    ax, axp = r.ax, r.axp
    return {
        "title": r.title.get_window_extent(rend),
        "time and F": r.text.get_window_extent(rend),
        "legend": r.legend.get_window_extent(rend),
        "arena": ax.get_window_extent(rend),
        "arena x label": ax.xaxis.label.get_window_extent(rend),
        "arena y label": ax.yaxis.label.get_window_extent(rend),
        "arena x ticks": ax.xaxis.get_tightbbox(rend),
        "strip": axp.get_window_extent(rend),
        "strip x label": axp.xaxis.label.get_window_extent(rend),
        "strip y label": axp.yaxis.label.get_window_extent(rend),
    }, fig.bbox


@pytest.mark.parametrize("size", [400, 640])
def test_preview_is_laid_out_at_its_size(run, size):
    """Nothing cut off at the frame's edges, and the texts, the legend and the two axes
    apart (the report's 400 px preview had the time over the legend and no x label)."""
    r = A.FrameRenderer(run.dataset, size=size)
    try:
        r.render(len(run.dataset["time"]) - 1)  # the longest text: t, F and "failed: 3"
        assert "failed: 3" in r.text.get_text()
        boxes, frame = _boxes(r)
        for name, b in boxes.items():
            assert b.x0 >= -0.5 and b.y0 >= -0.5, name
            assert b.x1 <= frame.x1 + 0.5 and b.y1 <= frame.y1 + 0.5, name
        apart = ["time and F", "legend", "arena", "strip", "arena x label", "strip x label"]
        for a, b in itertools.combinations(apart, 2):
            A_, B_ = boxes[a], boxes[b]
            assert not (A_.x0 < B_.x1 and B_.x0 < A_.x1 and A_.y0 < B_.y1 and B_.y0 < A_.y1), (
                a, b)
        assert boxes["title"].x1 < boxes["time and F"].x0  # side by side
    finally:
        r.close()
