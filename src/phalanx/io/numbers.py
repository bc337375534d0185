"""Numbers as people read them: the one formatting of numbers in reports, summaries, the
command line's tables and notebooks (:func:`format_number`); files keep every digit."""

from __future__ import annotations

import math

import numpy as np


def format_number(value, digits: int = 4) -> str:
    """A number as reports, summaries and tables print it: ``digits`` significant digits.

    The one formatting of numbers meant for people (HTML reports, ``summary.md``, the
    command line's tables, :meth:`Result._repr_html_`); JSON and NetCDF files keep every
    digit. Sums of time steps such as 0.22000000000000006 print as 0.22, 88.29000000000826
    as 88.29; numbers from ``10**digits`` up to 1e9 print as whole numbers, not in
    exponent notation.

    Parameters
    ----------
    value : float, int, bool, None or NumPy scalar
        The number; anything else is printed with ``str``.
    digits : int
        Significant digits of a float.

    Returns
    -------
    str
        ``"nan"``, ``"inf"`` and ``"-inf"`` for the non-finite floats, ``""`` for None.
    """
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if not isinstance(value, (float, np.floating)):
        return str(value)
    v = float(value)
    if not math.isfinite(v):
        return str(v)
    if 10**digits <= abs(v) < 1e9:
        return f"{v:.0f}"
    text = f"{v:.{digits}g}"
    return "0" if text == "-0" else text
