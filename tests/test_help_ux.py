"""Help texts as a person reads them: every option's value is named (``--fps FPS``,
``--out DIR``) or its allowed values listed (``png|svg|pdf``), never a type such as
``<path>`` or ``<float>``; flags show nothing after them."""

import os
import re
import subprocess
import sys

import pytest

from phalanx.cli.app import METAVARS, app, value_name

COMMANDS = ["run", "validate", "reproduce", "plot", "animate", "compare", "complexity",
            "adaptation", "sweep", "sweep-report"]


def _help(command: str) -> str:
    env = dict(os.environ, COLUMNS="160", TERM="dumb", NO_COLOR="1")
    p = subprocess.run([sys.executable, "-m", "phalanx.cli.app", command, "--help"],
                       capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    return p.stdout


@pytest.fixture(scope="module")
def helps():
    return {c: _help(c) for c in COMMANDS}


def test_no_type_placeholders(helps):
    for c, text in helps.items():
        assert not re.search(r"<(path|str|int|float|bool|text|list\[str\])>", text), c
        assert "<" not in re.sub(r"<sweep name>", "", text.split("Options", 1)[-1]), c


def test_option_rows_name_their_values(helps):
    rows = {
        "animate": {"--out": "FILE", "--fps": "FPS", "--duration": "SECONDS",
                    "--size": "PIXELS", "--warp": "motion|time"},
        "plot": {"--format": "png|svg|pdf", "--figure": "NAME", "--out": "DIR"},
        "compare": {"--variants": "none|robustness", "--controllers": "NAME,..."},
        "complexity": {"--dtype": "float64|float32", "--ns": "N,N,..."},
        "sweep": {"--scheduler": "tcp://HOST:PORT", "--workers": "N",
                  "--compile-cache": "DIR|none"},
        "sweep-report": {"--metric": "METRIC"},
        "reproduce": {"--examples": "DIR"},
    }
    for c, want in rows.items():
        for opt, metavar in want.items():
            line = next(x for x in helps[c].splitlines() if re.search(rf"\s{opt}\s", x))
            assert re.search(rf"{re.escape(opt)}\s+(-\w\s+)?{re.escape(metavar)}\s", line), (
                c, line)
    quiet = next(x for x in helps["run"].splitlines() if "--quiet" in x)
    assert re.search(r"--quiet\s+-q\s+Print", quiet)  # a flag: nothing between


def test_every_option_of_every_command_has_a_value_name():
    import typer.main

    group = typer.main.get_command(app)
    for name, cmd in group.commands.items():
        for p in cmd.params:
            if getattr(p, "is_flag", False) or p.param_type_name != "option":
                continue
            shown = value_name(p)
            assert shown and "<" not in shown, (name, p.name, shown)
            assert shown == shown.upper() or "|" in shown or shown in METAVARS.values(), (
                name, p.name, shown)
