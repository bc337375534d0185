"""Comparison study files: the pydantic schema, the built-in variant sets, and reading one.

A study file (TOML) runs scenarios under several controllers (``phalanx compare``, the
library in :mod:`phalanx.studies.compare`)::

    [study]
    name = "compare_paper"
    scenarios = ["../paper/example1.toml"]      # relative to the study file
    controllers = ["kinematic", "fl_nominal"]   # default: every available controller
    include_base = true                         # also run each scenario unchanged
    duration = 20.0                             # [s] optional override
    set = { simulation = { dt = 0.005 } }       # deep-merged into every scenario

    [nominal]                                   # the model-based controllers' model guess
    m_error = 0.5                               # 50 % heavier than the truth

    [controllers.fl_soft]                       # a named controller of this study
    kind = "feedback_linearization"
    k1 = 5.0

    [[variants]]
    name = "m +50%"
    plant_m_scale = 1.5                         # the plant's mass; controllers keep the guess

    [[variants]]
    name = "20 dB"
    set = { sensing = { snr_db = 20.0 } }

Unknown keys and out-of-range values raise :class:`CompareError` (one line).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from phalanx.errors import PhalanxError, pydantic_one_line


class CompareError(PhalanxError, ValueError):
    """A comparison that cannot be run as asked."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Variant(_Strict):
    """A change to every scenario of a comparison.

    name: label in the tables; set: a table deep-merged into the scenario (e.g.
    ``set = {sensing = {snr_db = 20}}``); plant_m_scale, plant_J_scale: factors on the
    plant's m and J (the controllers keep the nominal model).
    """

    name: str
    set: dict[str, Any] = Field(default_factory=dict)
    plant_m_scale: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1.0
    plant_J_scale: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1.0


class Nominal(_Strict):
    """The nominal model shared by the model-based controllers (a ``model`` table).

    m [kg], J [kg m^2]: the guess itself (default: the scenario's); m_error, J_error: its
    relative errors (0.5: 50 % more than the truth).
    """

    m: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    J: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    m_error: Annotated[float, Field(gt=-1, allow_inf_nan=False)] = 0.0
    J_error: Annotated[float, Field(gt=-1, allow_inf_nan=False)] = 0.0

    def table(self) -> dict:
        """The ``[controller.model]`` table: the keys that are set."""
        return self.model_dump(exclude_none=True)


class StudyHeader(_Strict):
    """The ``[study]`` table (see :class:`Study`)."""

    name: str = "comparison"
    description: str = ""
    scenarios: list[str]
    controllers: list[str] | None = None
    include_base: bool = True
    duration: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    set: dict[str, Any] = Field(default_factory=dict)


class Study(_Strict):
    """A study file: ``[study]``, optional ``[nominal]``, ``[controllers.NAME]`` tables and
    ``[[variants]]``; scenario paths are relative to the study file.

    ``[study]`` keys: name, description, scenarios, controllers, include_base (run each
    scenario unchanged too), duration (override), set (a table deep-merged into every
    scenario before the variants, e.g. ``set = {simulation = {dt = 0.005}}``)."""

    study: StudyHeader
    nominal: Nominal | None = None
    controllers: dict[str, dict[str, Any]] = Field(default_factory=dict)
    variants: list[Variant] = Field(default_factory=list)


ROBUSTNESS_VARIANTS: tuple[Variant, ...] = (
    Variant(name="m +50%", plant_m_scale=1.5),
    Variant(name="m -50%", plant_m_scale=0.5),
    Variant(name="J +50%", plant_J_scale=1.5),
    Variant(name="J -50%", plant_J_scale=0.5),
    Variant(name="constant d", set={"disturbances": [
        {"kind": "constant", "force": 0.1, "torque": 0.1}]}),
    Variant(name="sinusoidal d", set={"disturbances": [
        {"kind": "sinusoid", "force": 0.1, "torque": 0.1, "frequency": 0.5}]}),
    Variant(name="30 dB", set={"sensing": {"snr_db": 30.0}}),
    Variant(name="20 dB", set={"sensing": {"snr_db": 20.0}}),
    Variant(name="10 dB", set={"sensing": {"snr_db": 10.0}}),
)
"""The robustness set of the example study: +-50 % mass and inertia, a constant and a
sinusoidal disturbance (0.1 N, 0.1 N m; 0.5 Hz), and 30/20/10 dB measurement noise."""

VARIANT_SETS = {"none": (), "robustness": ROBUSTNESS_VARIANTS}
"""The variant sets ``phalanx compare --variants`` names."""


def load_study(path: str | Path) -> Study:
    """Read and validate a study TOML file.

    Parameters
    ----------
    path
        The study file.

    Returns
    -------
    Study
        The validated study; the first problem raises :class:`CompareError` (one line).
    """
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise CompareError(f"{p}: no such file: check the path") from None
    except tomllib.TOMLDecodeError as e:
        raise CompareError(f"{p}: not valid TOML ({e}): fix the syntax") from None
    try:
        return Study.model_validate(data)
    except ValidationError as e:
        raise CompareError(pydantic_one_line(e, str(p))) from None


def is_study_file(path: str | Path) -> bool:
    """Whether a TOML file is a study file.

    Parameters
    ----------
    path
        A TOML file.

    Returns
    -------
    bool
        True when it has a ``[study]`` table (else it is taken for a scenario).
    """
    try:
        return "study" in tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError):
        return False
