"""The options of a learning environment (keyword arguments of :func:`phalanx.env.make`).

Everything about the robots, formation, obstacles, noise, failures and limits comes from
the scenario; these options say what the learner sees, does and is rewarded for:

- ``action``: ``"force"`` ((F [N], tau [N m]) per robot), ``"velocity"`` ((v [m/s],
  omega [rad/s]) set-points of the robot's low-level velocity loop) or ``"wheels"``
  ((w_R, w_L) [rad/s] wheel speed set-points, through the same loop).
- ``neighbors``: how many neighbours each observation holds (None: all others, in
  robot order; k: the k nearest, nearest first).
- ``weights``: ``{"formation": 1.0, "collision": 10.0, "effort": 0.0}``, the weights
  of the reward's terms (see :mod:`phalanx.env.core`).
- ``settle_fraction``, ``settle_speed``: an episode ends as settled when the RMS shape
  error is at most ``settle_fraction`` of the largest target length (the run metrics'
  settling threshold, 2 %) and no look-ahead point moves faster than ``settle_speed``
  [m/s].
- ``max_steps``: the time limit in control periods (None: the scenario's duration).
- ``start_jitter``: ``(position [m], heading [rad])``: reset draws each start pose
  uniformly within +- these of the scenario's start (0: the scenario's start exactly).
- ``stages``: ``"looped"`` (the RK4 stages and sub-steps as loops over one copy of the
  vector field, as ``phalanx run`` compiles them: about a third of the compile time) or
  ``"unrolled"`` (written out); :attr:`phalanx.sim.SimConfig.stages`.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from phalanx.errors import PhalanxError, pydantic_one_line

ACTIONS = ("force", "velocity", "wheels")

NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False, strict=True)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)]


class EnvError(PhalanxError, ValueError):
    """An environment option or input that cannot be used as given (one line)."""


class RewardWeights(BaseModel):
    """Weights of the reward's terms: formation (RMS shape error [m]), collision (overlap
    depth [m]) and effort (F^2 + tau^2 of the applied input)."""

    model_config = ConfigDict(extra="forbid")
    formation: NonNeg = 1.0
    collision: NonNeg = 10.0
    effort: NonNeg = 0.0


class EnvOptions(BaseModel):
    """See the module docstring."""

    model_config = ConfigDict(extra="forbid")
    action: Literal["force", "velocity", "wheels"] = "force"
    neighbors: Annotated[int, Field(ge=1, strict=True)] | None = None
    weights: RewardWeights = RewardWeights()
    settle_fraction: Positive = 0.02
    settle_speed: Positive = 0.01
    max_steps: Annotated[int, Field(ge=1, strict=True)] | None = None
    start_jitter: tuple[NonNeg, NonNeg] = (0.0, 0.0)
    stages: Literal["looped", "unrolled"] = "looped"


def env_options(**options) -> EnvOptions:
    """The options, validated; :class:`EnvError` (one line naming the option) otherwise."""
    try:
        return EnvOptions.model_validate(options)
    except ValidationError as e:
        raise EnvError(pydantic_one_line(e, "phalanx.env option")) from None
