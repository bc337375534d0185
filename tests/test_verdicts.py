"""Verdicts on the paper's claims: each criterion compares a measured value with a limit,
reproduced beyond a 10 % band on the claim's side, borderline within it, not reproduced
beyond it on the other side; a claim's verdict is its worst criterion's. Checked on
made-up runs whose numbers are known, and on the summary.md and report that show them."""

import json

import numpy as np
import pytest
import xarray as xr

from phalanx.io.report import (
    CLAIM_TOLERANCE,
    Criterion,
    compare_with_paper,
    report_html,
    worst_outcome,
)


def test_criterion_bands_upper_and_lower_limits():
    c = lambda v, side="max": Criterion("x", v, 20.0, "s", side).outcome  # noqa: E731
    assert CLAIM_TOLERANCE == 0.10
    assert c(17.9) == "reproduced" and c(18.0) == "borderline" and c(22.0) == "borderline"
    assert c(22.01) == "not reproduced" and c(None) == "not reproduced"
    assert c(float("nan")) == "not reproduced"
    assert c(22.01, "min") == "reproduced" and c(19.0, "min") == "borderline"
    assert c(17.9, "min") == "not reproduced"
    assert Criterion("x", 1.0, 20.0, "s").rule() == "reproduced below 18 s, borderline up to 22 s"
    assert worst_outcome(["reproduced", "borderline"]) == "borderline"
    assert worst_outcome(["borderline", "not reproduced", "reproduced"]) == "not reproduced"
    assert worst_outcome([]) == "reproduced"


def _run(name, t_end=90.0, tau=3.0, settled=20.0, err_tail=0.022, snr=20.0, fail3=0.0,
         n_t=901, potential=None):
    """A made-up run: F = 50 exp(-t/tau) (or potential(t)), shape error err_tail."""
    t = np.linspace(0, t_end, n_t)
    f = 50 * np.exp(-t / tau) if potential is None else potential(t)
    err = np.full_like(t, err_tail)
    n = 6
    fail = np.full(n, np.inf)
    fail[2] = fail3
    return xr.Dataset(
        {"potential": (("time",), f), "shape_error": (("time",), err),
         "x": (("time", "robot"), np.zeros((len(t), n))),
         "y": (("time", "robot"), np.zeros((len(t), n))),
         "fail_time": (("robot",), fail)},
        coords={"time": t, "robot": np.arange(1, n + 1)},
        attrs={"title": name,
               "scenario": json.dumps({"name": name, "sensing": {"snr_db": snr}}),
               "metrics": json.dumps({"diverged": False, "settling_threshold_m": 0.04,
                                      "settling_time_s": settled})},
    )


def test_example3_settling_at_the_end_of_the_run_is_borderline():
    """The issue's case: settled at 88.3 s of 90 s (the last 10 % starts at 81 s; 88.3 is
    inside 81 ± 8.1), mean end error 0.022 m under the 0.04 m threshold."""
    c = compare_with_paper(_run("example3", settled=88.3))
    assert c["verdict"] == "borderline" and c["reproduced"] is False
    by = {k["what"].split(",")[0]: k for k in c["criteria"]}
    settle = next(k for w, k in by.items() if w.startswith("time after which"))
    assert settle["limit"] == pytest.approx(81.0) and settle["outcome"] == "borderline"
    assert settle["measured"] == 88.3  # full precision in the dict (and in JSON)
    err = next(k for w, k in by.items() if w.startswith("mean shape error"))
    assert err["outcome"] == "reproduced" and err["measured"] == pytest.approx(0.022)
    assert all(p["met"] for p in c["preconditions"])


def test_example3_verdicts_around_the_rule():
    assert compare_with_paper(_run("example3", settled=40.0))["verdict"] == "reproduced"
    assert compare_with_paper(_run("example3", settled=None))["verdict"] == "not reproduced"
    assert compare_with_paper(_run("example3", settled=89.5))["verdict"] == "not reproduced"
    # end error at the threshold: borderline; above the band: not reproduced
    assert compare_with_paper(_run("example3", err_tail=0.041))["verdict"] == "borderline"
    assert compare_with_paper(_run("example3", err_tail=0.05))["verdict"] == "not reproduced"
    # not the paper's setup: not reproduced whatever the numbers
    c = compare_with_paper(_run("example3", snr=30.0))
    assert c["verdict"] == "not reproduced"
    assert [p["what"] for p in c["preconditions"] if not p["met"]] == ["20 dB measurement noise"]
    assert compare_with_paper(_run("example3", fail3=5.0))["verdict"] == "not reproduced"


@pytest.mark.parametrize(
    ("tau", "verdict"),
    [(3.0, "reproduced"),       # stabilised at 13.8 s < 18 s
     (4.2, "borderline"),       # 19.1 s, within 20 s ± 2 s
     (5.5, "not reproduced")],  # 23.4 s > 22 s
)
def test_example1_stabilised_in_20_s(tau, verdict):
    c = compare_with_paper(_run("example1", t_end=30.0, tau=tau, n_t=3001))
    assert c["figure"] == "Fig. 3"
    assert c["verdict"] == verdict, c["criteria"]
    # F - F(T) = 1 % of F(0) - F(T): exp(-t/tau) = e + 0.01 (1 - e), e = exp(-T/tau)
    e = np.exp(-30.0 / tau)
    ts = c["criteria"][0]["measured"]
    assert ts == pytest.approx(-tau * np.log(e + 0.01 * (1 - e)), abs=0.011)


def test_stabilised_at_the_end_of_the_run_is_not_seen():
    """Example II's limit is 30 s, the run 30 s: F stabilising at 25.75 s passes the 30 s
    limit (below 27 s) but leaves less than the last 10 % of the run to show it."""
    def ramp(t):  # falls linearly to 1e-3 at 26 s, flat after: within 1 % from 25.74 s
        return np.maximum(50 * (1 - t / 26.0), 0.0) + 1e-3

    c = compare_with_paper(_run("example2", t_end=30.0, potential=ramp, n_t=3001))
    assert c["criteria"][0]["measured"] == pytest.approx(25.75, abs=0.011)
    outcomes = [k["outcome"] for k in c["criteria"]]
    assert outcomes[0] == "reproduced"  # 25.75 s against 30 s: below 27 s
    assert outcomes[1] == "borderline"  # 25.75 s against 27 s +- 2.7 s
    assert c["verdict"] == "borderline"


def test_summary_and_report_state_the_rules(tmp_path):
    from phalanx.cli.app import SUMMARY_KEYS, write_summary

    c = compare_with_paper(_run("example3", settled=88.29000000000826))
    row = {k: None for k in SUMMARY_KEYS} | {
        "paper_figure": "Fig. 5", "paper_claim": c["claim"],
        "paper_claim_reproduced": c["reproduced"], "paper_claim_verdict": c["verdict"],
        "paper_claim_criteria": c["criteria"], "paper_claim_preconditions": c["preconditions"],
    }
    write_summary({"example3": row}, tmp_path)
    md = (tmp_path / "summary.md").read_text()
    assert "| borderline |" in md.splitlines()[2]
    assert "within ±10% of the limit borderline" in md
    assert ("| 88.29 s | 81 s | reproduced below 72.9 s, borderline up to 89.1 s | "
            "borderline |") in md
    js = json.loads((tmp_path / "summary.json").read_text())
    assert js["example3"]["paper_claim_criteria"][1]["measured"] == 88.29000000000826
    html = report_html(_run("example3", settled=88.3), figures={}, animation=False)
    assert "~ borderline" in html and "what is compared" in html
    assert "borderline up to 89.1 s" in html
