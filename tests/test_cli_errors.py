"""Every error a user can cause: one line on stderr, exit code 2, no traceback; --debug
shows the traceback.

Most cases call the entry point in-process (``phalanx.cli.app.main``, exactly what the
``phalanx`` script runs); two run the installed script in a subprocess.
"""

import subprocess
import sys
from importlib.resources import files
from pathlib import Path

import jax
import pytest
from conftest import cli

import phalanx
from phalanx.cli.app import main
from phalanx.config.scenario import load_scenario_dict

jax.config.update("jax_enable_x64", True)

EXAMPLE1 = files("phalanx") / "paper_examples" / "example1.toml"



def assert_user_error(capsys, *args, says: str = ""):
    code, _, err = cli(capsys, *args)
    lines = err.strip().splitlines()
    assert code == 2, (args, code, err)
    assert len(lines) == 1, (args, err)
    assert lines[0].startswith("error: ") and "Traceback" not in err, (args, err)
    assert says.lower() in lines[0].lower(), (args, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def result_file(tmp_path_factory):
    d = load_scenario_dict(EXAMPLE1)
    d["simulation"]["duration"] = 2.0
    path = tmp_path_factory.mktemp("run") / "result.nc"
    return phalanx.run(phalanx.scenario_from_dict(d)).save(path)


@pytest.fixture
def blocker(tmp_path):
    """A plain file: a folder below it cannot be created."""
    p = tmp_path / "a_file"
    p.write_text("not a folder")
    return p


def test_scenario_file_errors(tmp_path, capsys):
    assert_user_error(capsys, "run", tmp_path / "missing.toml", says="no such file")
    assert_user_error(capsys, "validate", tmp_path / "missing.toml", says="no such file")
    assert_user_error(capsys, "run", tmp_path, says="folder")
    bad = tmp_path / "bad.toml"
    bad.write_text("[robots\ncount = ")
    assert_user_error(capsys, "run", bad, says="not valid TOML")
    bad.write_text("")
    assert_user_error(capsys, "validate", bad, says="empty")
    bad.write_text(EXAMPLE1.read_text().replace("[formation]", "[formation]\nshapee = 'line'"))
    assert_user_error(capsys, "run", bad, says="unknown key 'formation.shapee'")
    bad.write_text(EXAMPLE1.read_text().replace("dt = 0.01", "dt = -0.01"))
    assert_user_error(capsys, "run", bad, says="simulation.dt")
    bad.write_bytes(b"\xff\xfe\x00garbage")
    assert_user_error(capsys, "run", bad, says="bad.toml")


def test_output_folder_errors(tmp_path, blocker, result_file, capsys):
    assert_user_error(capsys, "run", EXAMPLE1, "--out", blocker / "sub", says="--out")
    assert_user_error(capsys, "run", EXAMPLE1, "--out", blocker, says="--out")
    assert_user_error(capsys, "reproduce", "--out", blocker / "sub", says="--out")
    assert_user_error(capsys, "plot", result_file, "--out", blocker / "figs", says="--out")
    assert_user_error(capsys, "animate", result_file, "--out", blocker / "x" / "a.gif",
                      says="--out")


def test_result_file_errors(tmp_path, result_file, capsys):
    for cmd in ("plot", "animate"):
        assert_user_error(capsys, cmd, tmp_path / "missing.nc", says="no such file")
        junk = tmp_path / "junk.nc"
        junk.write_text("this is not NetCDF")
        assert_user_error(capsys, cmd, junk, says="not a readable NetCDF result")
    import xarray as xr

    ds = xr.open_dataset(result_file, engine="h5netcdf").load()
    ds.attrs["format_version"] = 99
    ds.attrs["phalanx_version"] = "9.9.9"
    other = tmp_path / "future.nc"
    ds.to_netcdf(other, engine="h5netcdf")
    line = assert_user_error(capsys, "plot", other, says="result format 99")
    assert "9.9.9" in line and "rerun" in line
    assert_user_error(capsys, "animate", other, says="result format 99")
    foreign = tmp_path / "foreign.nc"
    xr.Dataset({"a": ("x", [1.0, 2.0])}).to_netcdf(foreign, engine="h5netcdf")
    assert_user_error(capsys, "plot", foreign, says="not a phalanx result")


def test_bad_options(tmp_path, result_file, capsys):
    assert_user_error(capsys, "run", says="missing argument")
    assert_user_error(capsys, "run", EXAMPLE1, "--bogus", says="no such option")
    assert_user_error(capsys, "nosuchcommand", says="no such command")
    assert_user_error(capsys, "plot", result_file, "--format", "gif", says="--format")
    assert_user_error(capsys, "plot", result_file, "--figure", "nosuch", says="--figure nosuch")
    assert_user_error(capsys, "animate", result_file, "--out", tmp_path / "a.avi",
                      says=".gif or .mp4")
    assert_user_error(capsys, "animate", result_file, "--out", tmp_path / "a.gif", "--fps", "0",
                      says="fps")
    assert_user_error(capsys, "animate", result_file, "--out", tmp_path / "a.gif", "--fps", "fast",
                      says="--fps")
    assert_user_error(capsys, "animate", result_file, "--out", tmp_path / "a.gif", "--size", "8",
                      says="size")
    assert_user_error(capsys, "animate", result_file, "--out", tmp_path / "a.gif", "--until", "-3",
                      says="until")
    assert_user_error(capsys, "reproduce", "--examples", tmp_path / "none", says="--examples")
    (tmp_path / "empty").mkdir()
    assert_user_error(capsys, "reproduce", "--examples", tmp_path / "empty", says="no .toml")


def test_bare_command_prints_help(capsys):
    code, out, err = cli(capsys)
    assert code == 2 and "Usage" in out and "Traceback" not in out + err


def test_debug_shows_the_traceback(tmp_path, capsys):
    with pytest.raises(phalanx.PhalanxError):
        main(["--debug", "plot", str(tmp_path / "missing.nc")])
    with pytest.raises(phalanx.PhalanxError):  # also after the command
        main(["plot", str(tmp_path / "missing.nc"), "--debug"])


def _script():
    exe = Path(sys.executable).parent / "phalanx"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "phalanx.cli.app"]


def test_installed_script_one_line_and_debug(tmp_path):
    r = subprocess.run([*_script(), "animate", str(tmp_path / "missing.nc")], capture_output=True,
                       text=True, check=False)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().count("\n") == 0 and r.stderr.startswith("error: ")
    r = subprocess.run([*_script(), "--debug", "animate", str(tmp_path / "missing.nc")],
                       capture_output=True, text=True, check=False)
    assert r.returncode != 0 and "Traceback" in r.stderr and "ResultFileError" in r.stderr


def test_every_command_has_help(capsys):
    import typer.main

    from phalanx.cli.app import app

    names = sorted(typer.main.get_command(app).commands)
    assert {"run", "validate", "reproduce", "plot", "animate"} <= set(names)
    for name in names:
        code, out, _ = cli(capsys, name, "--help")
        assert code == 0 and "Usage" in out, name


@pytest.mark.parametrize("command, written", [
    ("compare", "comparison.md"), ("adaptation", "adaptation.md"),
    ("complexity", "complexity.json"), ("animate", None)])
def test_a_users_file_is_never_replaced_without_overwrite(capsys, tmp_path, command, written):
    """compare, adaptation, complexity and animate write into folders they do not own: a file
    of the name they would write that no phalanx command wrote is refused in one line (exit
    2) before anything runs, and left as it was."""
    example2 = Path(__file__).resolve().parent.parent / "examples" / "paper" / "example2.toml"
    out = tmp_path / "out"
    out.mkdir()
    if command == "animate":
        mine = out / "run.gif"
        args = ["animate", tmp_path / "absent.nc", "--out", mine]
    else:
        mine = out / written
        args = {"compare": ["compare", example2, "--controllers", "kinematic"],
                "adaptation": ["adaptation", example2],
                "complexity": ["complexity", "--ns", "2,4"]}[command] + ["--out", out]
    mine.write_text("my own notes")
    code, _, err = cli(capsys, *args)
    assert code == 2, err
    assert mine.name in err and "--overwrite" in err and "no phalanx command wrote" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert mine.read_text() == "my own notes"
