"""Frames of an environment's episode, drawn as the animations draw them.

:class:`EpisodeRenderer` keeps the states of the episode so far on the host and draws the
latest with :class:`phalanx.io.animation.FrameRenderer` (robots, wheels, look-ahead points,
fading trails, the fitted target, obstacles and arena, F(t)): an (H, W, 3) uint8 image
(``rgb_array``), or that image in a window (``human``, with Tk where a display exists).
"""

from __future__ import annotations

import os

import numpy as np

from phalanx.env.options import EnvError

RENDER_MODES = ("rgb_array", "human")
_KEEP = 400  # states kept for the trails and the F(t) strip


def check_render_mode(mode: str | None) -> str | None:
    """mode, or EnvError (one line) for an unknown mode or ``human`` without a display."""
    if mode is None:
        return None
    if mode not in RENDER_MODES:
        raise EnvError(f"render_mode = {mode!r}: use one of {', '.join(RENDER_MODES)} or None")
    if mode == "human" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise EnvError("render_mode = 'human' needs a display (DISPLAY is not set): use "
                       "render_mode = 'rgb_array' and show or save the frames")
    return mode


class EpisodeRenderer:
    """The frames of one environment. built: the built scenario; size: frame side [px]."""

    def __init__(self, built, *, size: int = 480):
        from phalanx.model.geometry import points_from_distances

        self.built = built
        self.size = int(size)
        self.L = np.asarray(built.system.robots.L, float)
        tp = built.target_points
        if tp is None:
            tp = points_from_distances(np.asarray(built.system.formation.target_distance))
        self.target_points = np.asarray(tp, float)
        self.fail_time = np.asarray(built.system.failures.fail_time, float)
        self.scene_json = built.scene.to_json()
        self.title = built.scenario.name
        self.t: list[float] = []
        self.plant: list[np.ndarray] = []
        self.potential: list[float] = []
        self._window = None

    def reset(self) -> None:
        self.t, self.plant, self.potential = [], [], []

    def record(self, t: float, plant: np.ndarray, potential: float) -> None:
        """Add a state: time [s], plant (N, 5), F(z) [m^4]."""
        self.t.append(float(t))
        self.plant.append(np.asarray(plant, float))
        self.potential.append(float(potential))
        if len(self.t) > _KEEP:
            del self.t[0], self.plant[0], self.potential[0]

    def dataset(self):
        """The recorded states as the dataset the frame drawing reads."""
        import xarray as xr

        p = np.stack(self.plant)
        z = np.stack([p[..., 0] + self.L * np.cos(p[..., 2]),
                      p[..., 1] + self.L * np.sin(p[..., 2])], -1)
        n = p.shape[1]
        ds = xr.Dataset(
            {"x": (("time", "robot"), p[..., 0]), "y": (("time", "robot"), p[..., 1]),
             "theta": (("time", "robot"), p[..., 2]),
             "z": (("time", "robot", "axis"), z),
             "potential": (("time",), np.asarray(self.potential)),
             "target_points": (("robot", "axis"), self.target_points),
             "fail_time": (("robot",), self.fail_time)},
            coords={"time": np.asarray(self.t), "robot": np.arange(1, n + 1),
                    "axis": ["x", "y"]},
        )
        ds.attrs.update({"title": self.title, "scene": self.scene_json})
        return ds

    def frame(self) -> np.ndarray:
        """The latest state as an (H, W, 3) uint8 image."""
        from phalanx.io.animation import FrameRenderer

        if not self.t:
            raise EnvError("nothing to render: call reset() first")
        r = FrameRenderer(self.dataset(), size=self.size)
        try:
            return r.render(len(self.t) - 1)
        finally:
            r.close()

    def show(self, frame: np.ndarray) -> None:
        """Show a frame in a Tk window (made on the first call)."""
        import tkinter

        from PIL import Image, ImageTk

        if self._window is None:
            root = tkinter.Tk()
            root.title(self.title)
            label = tkinter.Label(root)
            label.pack()
            self._window = (root, label)
        root, label = self._window
        img = ImageTk.PhotoImage(Image.fromarray(frame), master=root)
        label.configure(image=img)
        label.image = img  # keep a reference: Tk does not
        root.update()

    def close(self) -> None:
        if self._window is not None:
            try:
                self._window[0].destroy()
            except Exception:  # the window was closed by the user already
                pass
            self._window = None
