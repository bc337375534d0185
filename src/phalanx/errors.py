"""Errors a user can cause. Each carries one line that names the field, the value and the fix."""

from __future__ import annotations


class PhalanxError(Exception):
    """A user-facing error: its message is one line, printed without a traceback by the CLI."""


class ScenarioError(PhalanxError, ValueError):
    """A scenario or sweep file that cannot be run as written."""


class ResultFileError(PhalanxError, ValueError):
    """A result file that cannot be read by this version."""


def pydantic_one_line(err, source: str = "", loc_prefix: str = "") -> str:
    """Turn a pydantic ValidationError into one line: the file, the key as the user wrote it
    (``robots.m[3]``), the value and the fix.

    Of the errors of one value that may take several forms (one number or a list), the one
    of the form that was written is reported. An error of a whole table (a check across its
    keys) is its message alone, which names the keys; without a location too.
    """
    errors = err.errors()
    e = _pick(errors) if errors else {}
    loc = key_path(e.get("loc", ()), loc_prefix)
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
    if typ in ("value_error", "assertion_error") and isinstance(inp, dict):
        # a check across the keys of a table: its message names them
        if not loc or msg.startswith(loc) or f"{loc}." in msg:
            return f"{prefix}{msg}"
        return f"{prefix}{loc}: {msg}"
    if typ != "value_error":
        msg = _fix(typ, msg, inp)
    shown = _toml(inp)
    if len(shown) > 60:
        shown = shown[:57] + "..."
    if not loc:
        return f"{prefix}{msg}"
    return f"{prefix}{loc} = {shown}: {msg}"


def _is_tag(part) -> bool:
    """Whether a part of a pydantic error location is a schema tag (``constrained-float``,
    ``list[float]``, ``function-after[...]``) rather than a key the user wrote."""
    return isinstance(part, str) and (
        "[" in part or "-" in part or part in _TAGS
    )


_TAGS = frozenset({"float", "int", "str", "bool", "list", "tuple", "dict", "none", "set"})


def key_path(loc, prefix: str = "") -> str:
    """A pydantic location as the user writes it: ``robots.m[3]``, ``failures[0].robot``
    (list entries counted from 0, schema tags left out)."""
    out = prefix
    for p in loc:
        if _is_tag(p):
            continue
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            out += f".{p}" if out else str(p)
    return out


def _pick(errors: list[dict]) -> dict:
    """The error to report: the first, or where it is one branch of a union (a value that
    may be one number or a list), the branch that matches what was written: the deepest
    location (an entry of a list), else one that is not a type mismatch."""
    first = errors[0]
    loc = tuple(first.get("loc", ()))
    cut = next((i for i, p in enumerate(loc) if _is_tag(p)), None)
    if cut is None:
        return first
    head = tuple(p for p in loc[:cut])

    def keys(e):
        return tuple(p for p in e.get("loc", ()) if not _is_tag(p))

    same = [e for e in errors if keys(e)[: len(head)] == head]
    deepest = max(len(keys(e)) for e in same)
    same = [e for e in same if len(keys(e)) == deepest]
    fitting = [e for e in same if not str(e.get("type", "")).endswith("_type")]
    return (fitting or same)[0]


def _fix(typ: str, msg: str, inp) -> str:
    """What pydantic says, as what to write instead."""
    quoted = isinstance(inp, str)
    flag = isinstance(inp, bool)
    if typ == "float_type":
        if quoted:
            return "must be a number, not a string: remove the quotes"
        if flag:
            return "must be a number, not true/false: write a number"
        if isinstance(inp, int):
            return "must be a number of at most 1e308: write a smaller number"
        return "must be a number: write a number"
    if typ == "int_type":
        if quoted:
            return "must be a whole number, not a string: remove the quotes"
        if flag:
            return "must be a whole number, not true/false: write a whole number"
        if isinstance(inp, float):
            return "must be a whole number: write it without a decimal point"
        return "must be a whole number: write one, e.g. 3"
    if typ == "bool_type":
        return "must be true or false (without quotes)"
    if typ == "string_type":
        return "must be a string: write it in quotes"
    if typ in ("list_type", "tuple_type"):
        return "must be a list: write [a, b, ...]"
    if typ in ("model_type", "dict_type", "model_attributes_type"):
        return "must be a table: write it as [table] or {key = value, ...}"
    if typ == "finite_number":
        return "must be a finite number (not nan or inf): write a number"
    # bounds ("Input should be greater than 0") say what to write as they are
    if typ == "literal_error":
        return msg.replace("Input should be", "use", 1)
    if typ in ("too_short", "too_long"):
        return f"{msg[0].lower()}{msg[1:]}: give the right number of entries"
    return msg


def _toml(value) -> str:
    """A value as it is written in TOML (``true``, ``nan``, ``"text"``, ``[1, 2]``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if value != value:
            return "nan"
        if value in (float("inf"), float("-inf")):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + "}"
    return repr(value)
