"""What a person sees: rounded numbers in reports, summaries and tables (JSON keeps every
digit), help texts that lose nothing and name their values, defaults that work from any
folder, a .gitignore that covers what the README's commands write, a Result that a notebook
shows as a table and a figure, and an animation inline."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import phalanx
from phalanx.io.numbers import format_number

ROOT = Path(__file__).resolve().parents[1]


def _significant_digits(text: str) -> int:
    mantissa = text.lower().split("e")[0].lstrip("-").replace(".", "").lstrip("0")
    return len(mantissa)


@pytest.fixture(scope="module")
def short_run():
    d = phalanx.load_scenario(ROOT / "examples/paper/example1.toml").model_dump()
    d["simulation"]["duration"] = 1.0
    return phalanx.run(phalanx.scenario_from_dict(d))


# --- numbers ---------------------------------------------------------------------------


def test_format_number_rounds_sums_of_steps():
    assert format_number(0.22000000000000006) == "0.22"
    assert format_number(88.29000000000826) == "88.29"
    assert format_number(1.7348632703979481e-09) == "1.735e-09"
    assert format_number(206889.92459925264) == "206890"
    assert format_number(3) == "3" and format_number(True) == "True"
    assert format_number(None) == "" and format_number(float("nan")) == "nan"


def test_report_numbers_have_at_most_four_significant_digits(short_run, tmp_path):
    from phalanx.io.report import write_report

    assert len(repr(short_run.metrics["settling_time_s"])) > 6  # a sum of steps, not rounded
    html = write_report(short_run, tmp_path, figures=None, animation=False).read_text()
    cells = re.findall(r"<td class='num'>([^<]*)</td>", html)
    assert cells
    for c in cells:
        if re.fullmatch(r"-?[0-9.]+(e[-+][0-9]+)?", c) and ("e" in c or "." in c):
            assert _significant_digits(c) <= 4, c
    row = re.search(r"settling time</td><td class='num'>([^<]*)<", html).group(1)
    assert _significant_digits(row) <= 4, row


def test_summary_rounds_and_json_keeps_precision(tmp_path):
    from phalanx.cli.app import SUMMARY_KEYS, write_summary

    row = {k: None for k in SUMMARY_KEYS} | {
        "settling_time_s": 88.29000000000826,
        "final_potential": 0.22000000000000006,
        "diverged": False,
    }
    write_summary({"example1": row}, tmp_path)
    md = (tmp_path / "summary.md").read_text()
    assert "| 88.29 |" in md and "| 0.22 |" in md and "00000" not in md
    js = json.loads((tmp_path / "summary.json").read_text())
    assert js["example1"]["settling_time_s"] == 88.29000000000826


# --- help and paths --------------------------------------------------------------------


def _phalanx(*args, cwd=None) -> subprocess.CompletedProcess:
    env = dict(os.environ, COLUMNS="200", TERM="dumb", NO_COLOR="1")
    return subprocess.run(
        [sys.executable, "-m", "phalanx.cli.app", *args],
        capture_output=True, text=True, cwd=cwd, env=env, timeout=120,
    )


def test_run_help_keeps_brackets_and_names_values():
    p = _phalanx("run", "--help")
    assert p.returncode == 0, p.stderr
    out = p.stdout
    assert "[outputs]" in out
    assert "<bool>" not in out
    assert "Usage: phalanx run [OPTIONS] SCENARIO" in out
    assert "{scenario}" not in out
    # paragraphs are wrapped by the terminal, not where the docstring broke its lines:
    # at 200 columns the second paragraph's first two source lines share one line
    assert re.search(r"distances\.png, inputs\.png,\s+speeds\.png", out.replace("\n", " "))
    line = next(x for x in out.splitlines() if "The figures are" in x)
    assert "speeds.png" in line


def test_sweep_report_help_lists_metrics():
    out = _phalanx("sweep-report", "--help").stdout
    for m in ("shape_error", "final_potential", "settling_time_s", "min_distance"):
        assert m in out
    assert "<bool>" not in out and "{DIR}" not in out


def test_adaptation_default_exists_from_another_folder(tmp_path):
    out = _phalanx("adaptation", "--help", cwd=tmp_path).stdout
    default = re.search(r"\[default: ([^\]]*example2\.toml)\]", out)
    assert default, out
    path = Path(default.group(1))
    assert (path if path.is_absolute() else tmp_path / path).is_file()


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_gitignore_covers_what_the_readme_writes():
    names = ["reproduce/summary.md", "out/ex1/result.nc", "runs/ex3/sweep.json",
             ".reproduce.phalanx-tmp-123/x", "out/.phalanx-tmp-9/x", "ex1.gif", "ex1.mp4"]
    p = subprocess.run(["git", "check-ignore", *names], cwd=ROOT, capture_output=True,
                       text=True)
    if p.returncode == 128:
        pytest.skip("not a git checkout")
    assert sorted(p.stdout.split()) == sorted(names)


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_gitignore_covers_every_out_of_the_readme():
    """Every ``--out PATH`` of the README's and docs' commands (and the default folders of
    the commands that have one) is ignored by git, wherever it is written in them."""
    text = (ROOT / "README.md").read_text() + "".join(
        p.read_text() for p in (ROOT / "docs").glob("*.md"))
    outs = set(re.findall(r"--out ([A-Za-z0-9_./-]+)", text)) - {"DIR", "OUT"}
    outs |= {"reproduce", "adaptation", "compare", "complexity", "runs/tiny"}  # defaults
    assert {"reproduce", "out/ex1", "ex1.gif", "runs/ex3"} <= outs
    # a name with a suffix is a file (ex1.gif, my_robot.toml), the others folders
    names = [o if Path(o).suffix else f"{o}/x.png" for o in sorted(outs)]
    p = subprocess.run(["git", "check-ignore", *names], cwd=ROOT, capture_output=True,
                       text=True)
    if p.returncode == 128:
        pytest.skip("not a git checkout")
    assert sorted(p.stdout.split()) == sorted(names)


# --- notebooks -------------------------------------------------------------------------


def test_result_repr_html_has_metrics_and_figure(short_run):
    html = short_run._repr_html_()
    assert "settling time" in html and "final_potential" in html
    assert "<img" in html and "data:image/png;base64," in html
    settling = re.search(r"settling time</td><td class='num'>([^<]*)<", html).group(1)
    assert _significant_digits(settling) <= 4


def test_animation_show_is_inline(short_run):
    from phalanx.io.animation import show

    shown = show(short_run, max_frames=4, size=160)
    if isinstance(shown, bytes):
        assert shown[:6] == b"GIF89a"
    else:
        assert "data:image/gif;base64," in shown.data
