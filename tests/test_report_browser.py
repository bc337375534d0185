"""report.html, opened in a real headless Chromium: no console errors, every image loaded.

The browser is driven through the DevTools protocol over a pipe (``--remote-debugging-pipe``:
JSON messages ending in a NUL byte on file descriptors 3 and 4), so no extra package is
needed. Console errors, uncaught exceptions and failed loads are collected from
``Runtime.consoleAPICalled``, ``Runtime.exceptionThrown`` and ``Log.entryAdded``; the
images' load state is read with ``Runtime.evaluate`` after the page's load event.
Chromium is Debian's ``chromium`` package, which ``.ci/run`` installs when missing.
"""

import json
import os
import select
import shutil
import subprocess
import tempfile
import time
import tomllib
import warnings
from importlib.resources import files

import jax
import pytest

import phalanx
from phalanx.cli.app import main, run_to_folder
from phalanx.config.scenario import load_scenario_dict

jax.config.update("jax_enable_x64", True)

EXAMPLE1 = files("phalanx") / "paper_examples" / "example1.toml"
FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--disable-extensions", "--disable-dev-shm-usage", "--mute-audio", "--hide-scrollbars",
]
HOSTILE_NAME = "<img src=x onerror=console.error('name')> & \"q\" 'a'"
HOSTILE_TEXT = "<script>console.error('injected')</script> a < b > c &amp;"


def find_chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    return None


def _high_fd(fd: int) -> int:
    """fd moved to a descriptor number >= 10."""
    import fcntl

    high = fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10)
    os.close(fd)
    return high


class Chromium:
    """A tiny DevTools client: ``with Chromium() as b: b.open(url, js)``."""

    def __init__(self, binary: str, timeout: float = 60.0):
        self.binary, self.timeout = binary, timeout
        self._id, self._buf, self.events = 0, b"", []

    def __enter__(self):
        self.profile = tempfile.mkdtemp(prefix="phalanx-chromium-")
        r_in, self._w = os.pipe()  # we write, chromium reads on fd 3
        self._r, w_out = os.pipe()  # chromium writes on fd 4, we read
        r_in, w_out = (_high_fd(fd) for fd in (r_in, w_out))  # never 3 or 4 themselves
        # bash moves the two pipe ends onto 3 and 4 (no preexec_fn in a threaded process)
        cmd = " ".join([
            'exec "$0"', *(f"'{a}'" for a in FLAGS), f"'--user-data-dir={self.profile}'",
            "--remote-debugging-pipe", "about:blank", f"3<&{r_in} 4>&{w_out} {r_in}<&- {w_out}>&-",
        ])
        with warnings.catch_warnings():  # JAX warns on any fork; this is fork + exec
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called",
                                    category=RuntimeWarning)
            self.proc = self._spawn(cmd, r_in, w_out)
        os.close(r_in)
        os.close(w_out)
        return self

    def _spawn(self, cmd, r_in, w_out):
        return subprocess.Popen(
            # bash, not sh: dash takes only one-digit descriptors in redirections
            [shutil.which("bash") or "/bin/bash", "-c", cmd, self.binary],
            pass_fds=(r_in, w_out), stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )

    def __exit__(self, *exc):
        try:
            self.call("Browser.close")
        except (OSError, EOFError, TimeoutError, RuntimeError):
            pass  # already gone
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(15)
        for fd in (self._w, self._r):
            try:
                os.close(fd)
            except OSError:
                pass
        shutil.rmtree(self.profile, ignore_errors=True)

    def _recv(self, deadline):
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("chromium did not answer")
            if select.select([self._r], [], [], left)[0]:
                chunk = os.read(self._r, 1 << 16)
                if not chunk:
                    raise EOFError("chromium closed the pipe")
                self._buf += chunk
        msg, self._buf = self._buf.split(b"\0", 1)
        return json.loads(msg)

    def call(self, method, params=None, session=None):
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + self.timeout
        while True:
            m = self._recv(deadline)
            if m.get("id") == self._id:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m.get("result", {})
            self.events.append(m)

    def _wait_event(self, method, session):
        deadline = time.monotonic() + self.timeout
        while not any(e.get("method") == method and e.get("sessionId") == session
                      for e in self.events):
            self.events.append(self._recv(deadline))

    def open(self, url, expression):
        """Load url, wait for its load event, evaluate expression (returning JSON-able data);
        returns (value, errors) with errors as one string each."""
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        s = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for m in ("Runtime.enable", "Log.enable", "Page.enable"):
            self.call(m, session=s)
        nav = self.call("Page.navigate", {"url": url}, s)
        assert not nav.get("errorText"), nav
        self._wait_event("Page.loadEventFired", s)
        r = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                           "awaitPromise": True}, s)
        assert "exceptionDetails" not in r, r
        errors = []
        for e in self.events:
            p = e.get("params", {})
            if e.get("sessionId") != s:
                continue
            if (e.get("method") == "Runtime.consoleAPICalled"
                    and p.get("type") in ("error", "assert")):
                errors.append("console: " + " ".join(str(a.get("value", a.get("description")))
                                                     for a in p["args"]))
            elif e.get("method") == "Runtime.exceptionThrown":
                errors.append("exception: " + json.dumps(p.get("exceptionDetails", {}))[:300])
            elif e.get("method") == "Log.entryAdded" and p["entry"].get("level") == "error":
                errors.append(f"log: {p['entry'].get('text')} {p['entry'].get('url', '')}")
        self.call("Target.closeTarget", {"targetId": target})
        return r["result"].get("value"), errors


PAGE_STATE = """(async () => {
  const imgs = Array.from(document.images);
  await Promise.all(imgs.map(i => i.decode().catch(() => null)));
  return {
    images: imgs.map(i => ({alt: i.alt, complete: i.complete, w: i.naturalWidth, h: i.naturalHeight,
                            src: i.src.slice(0, 22)})),
    title: document.title, h1: document.querySelector('h1').textContent,
    scripts: document.querySelectorAll('script').length,
    external: Array.from(document.querySelectorAll('[src],[href]'))
      .map(e => e.getAttribute('src') || e.getAttribute('href'))
      .filter(u => !u.startsWith('data:') && !u.startsWith('#')),
    text: document.body.innerText,
  };
})()"""


@pytest.fixture(scope="module")
def chromium():
    binary = find_chromium()
    if binary is None:
        pytest.skip("chromium is not installed and could not be installed "
                    "(.ci/run runs: apt-get install -y chromium)")
    with Chromium(binary) as b:
        yield b


def short_scenario(**over):
    d = load_scenario_dict(EXAMPLE1)
    d["simulation"]["duration"] = 2.0
    d.update(over)
    return phalanx.scenario_from_dict(d, "short")


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    s = short_scenario(name=HOSTILE_NAME, description=HOSTILE_TEXT, paper_figure="Fig. 3")
    run_to_folder(s, out, source="folder with <b>tags</b>/scenario.toml")
    return out


def test_report_renders_in_chromium(run_folder, chromium):
    page = run_folder / "report.html"
    size = page.stat().st_size
    assert 50_000 < size < 8_000_000, size
    value, errors = chromium.open(page.as_uri(), PAGE_STATE)
    assert errors == [], errors
    imgs = value["images"]
    assert len(imgs) == 8  # the animation and the seven figures
    for im in imgs:
        assert im["complete"] and im["w"] > 100 and im["h"] > 100, im
        assert im["src"].startswith("data:image/"), im
    assert imgs[0]["src"].startswith("data:image/gif")
    assert value["scripts"] == 0 and value["external"] == []
    # scenario text is shown as text, not markup
    assert HOSTILE_NAME in value["h1"] and HOSTILE_NAME in value["title"]
    assert "console.error('injected')" in value["text"]
    assert "folder with <b>tags</b>/scenario.toml" in value["text"]
    for words in ("Metrics", "final potential F", "Scenario as run", "Versions", "Fig. 3",
                  "the potential is stabilised in less than 20 s", "reproduced",
                  phalanx.__version__):
        assert words in value["text"], words


def test_report_escapes_everything_from_the_scenario(run_folder):
    text = (run_folder / "report.html").read_text()
    assert "<script" not in text and "<img src=x" not in text and "<b>tags" not in text
    assert "&lt;script&gt;console.error(&#x27;injected&#x27;)&lt;/script&gt;" in text


def test_scenario_as_run_loads_back(run_folder):
    from phalanx.io.report import scenario_toml

    res = phalanx.load_result(run_folder / "result.nc")
    text = scenario_toml(res.scenario)
    again = phalanx.scenario_from_dict(tomllib.loads(text))
    assert again == phalanx.Scenario.model_validate(res.scenario)


def test_reproduce_writes_one_report_with_the_paper_claims(tmp_path, chromium, capsys):
    ex = tmp_path / "examples"
    ex.mkdir()
    (ex / "example1.toml").write_text(
        EXAMPLE1.read_text().replace("duration = 30.0", "duration = 2.0"))
    out = tmp_path / "rep"
    try:
        main(["reproduce", "--examples", str(ex), "--out", str(out), "--json"])
        code = 0
    except SystemExit as e:
        code = e.code
    stdout, stderr = capsys.readouterr()
    assert code == 0, stderr
    summary = json.loads(stdout)
    assert summary == json.loads((out / "summary.json").read_text())
    row = summary["example1"]
    assert row["paper_figure"] == "Fig. 3" and row["paper_claim_reproduced"] is True
    assert "reproduced" in (out / "summary.md").read_text()
    assert (out / "example1" / "report.html").exists()
    value, errors = chromium.open((out / "report.html").as_uri(), PAGE_STATE)
    assert errors == []
    assert len(value["images"]) == 8 and all(i["complete"] and i["w"] > 0 for i in value["images"])
    assert "phalanx reproduce" in value["h1"]
    assert "Fig. 3" in value["text"] and "✓ reproduced" in value["text"]


def test_browser_check_catches_errors(chromium, tmp_path):
    """The check itself: a page with a broken image and a console error fails it."""
    bad = tmp_path / "bad.html"
    bad.write_text("<html><body><img src='missing.png'>"
                   "<script>console.error('boom')</script></body></html>")
    value, errors = chromium.open(
        bad.as_uri(), PAGE_STATE.replace("document.querySelector('h1').textContent", "''"))
    assert any("boom" in e for e in errors) and any("missing.png" in e for e in errors)
    assert value["images"][0]["w"] == 0


def test_paper_claims_of_the_three_examples():
    """Which figure each example reproduces, and what the check says on made-up runs."""
    import numpy as np
    import xarray as xr

    from phalanx.io.report import compare_with_paper, paper_claim_for, potential_settling_time

    assert paper_claim_for({"paper_figure": "Fig. 3"}).example == "Example I"
    assert paper_claim_for({"paper_figure": "Figs. 4a, b"}).figure == "Fig. 4"
    assert paper_claim_for({"name": "example3"}).figure == "Fig. 5"
    assert paper_claim_for({"name": "mine"}) is None
    t = np.linspace(0, 40, 401)
    f = 50 * np.exp(-t / 3)
    # 1 % of the range: 3 ln 100 = 13.8
    assert potential_settling_time(t, f) == pytest.approx(13.9, abs=0.11)
    n = 6
    ds = xr.Dataset(
        {"potential": (("time",), f), "shape_error": (("time",), f / 1e3),
         "x": (("time", "robot"), np.zeros((len(t), n))),
         "y": (("time", "robot"), np.zeros((len(t), n))),
         "fail_time": (("robot",), np.array([np.inf, np.inf, 0.0, np.inf, np.inf, np.inf]))},
        coords={"time": t, "robot": np.arange(1, n + 1)},
        attrs={"scenario": json.dumps({"name": "example3", "sensing": {"snr_db": 20.0}}),
               "metrics": json.dumps({"diverged": False, "settling_threshold_m": 0.04,
                                      "settling_time_s": 20.0})},
    )
    c = compare_with_paper(ds)
    assert c["figure"] == "Fig. 5" and c["reproduced"] is True, c
    ds.attrs["scenario"] = json.dumps({"name": "example2"})
    c = compare_with_paper(ds)
    assert c["figure"] == "Fig. 4" and c["reproduced"] is True and "13.9 s" in c["measured"]
    ds["potential"] = ("time", 50 * np.exp(-t / 10))  # settles at about 46 s: too slow
    c = compare_with_paper(ds)
    assert c["reproduced"] is False and c["verdict"] == "not reproduced"
