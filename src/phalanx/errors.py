"""Errors a user can cause. Each carries one line that names the field, the value and the fix."""

from __future__ import annotations


class PhalanxError(Exception):
    """A user-facing error: its message is one line, printed without a traceback by the CLI."""


class ScenarioError(PhalanxError, ValueError):
    """A scenario or sweep file that cannot be run as written."""


class ResultFileError(PhalanxError, ValueError):
    """A result file that cannot be read by this version."""


def pydantic_one_line(err, source: str = "", loc_prefix: str = "") -> str:
    """Turn the first error of a pydantic ValidationError into one line: field, value, fix."""
    e = err.errors()[0]
    loc = ".".join(
        [loc_prefix] * bool(loc_prefix)
        + [str(p) for p in e.get("loc", ()) if not str(p).startswith("function-")]
    )
    msg = e.get("msg", "invalid value")
    typ = e.get("type", "")
    inp = e.get("input")
    prefix = f"{source}: " if source else ""
    if typ == "extra_forbidden":
        return f"{prefix}unknown key '{loc}': remove it or check its spelling"
    if typ == "missing":
        return f"{prefix}missing key '{loc}': add it"
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
    shown = repr(inp)
    if len(shown) > 60:
        shown = shown[:57] + "..."
    return f"{prefix}{loc} = {shown}: {msg}"
