"""The live view in a real browser (Debian's headless Chromium, driven by selenium) during
sim-rig real-clock catches: the traces update and agree with the log; DISARM stops the run
in the period the loop receives it; a gain tuned from the page shows in the log and in the
force; a wrong token changes nothing."""
import time

import pytest

from cartpole.hil.master import read_log
from cartpole.hil.presets import RIG_GAINS
from live_run import NEEDS_CHROMIUM, Run, browser, wait_for  # noqa: F401 (a fixture)

pytestmark = [pytest.mark.realtime, NEEDS_CHROMIUM]


def test_the_traces_update_and_agree_with_the_log(fmus, tmp_path, browser):
    run = Run(fmus, tmp_path, 5.0)
    browser.get(run.url)
    wait_for(browser, "return window.live && window.live.rows.length > 20")
    first = browser.execute_script("return [live.rows.length, live.draws]")
    time.sleep(1.0)
    later = browser.execute_script("return [live.rows.length, live.draws]")
    # While the run goes on: ~50 rows a second, redrawn at ~25 Hz (a busy host: half).
    assert later[0] - first[0] >= 20 and later[1] - first[1] >= 10, (first, later)
    s = run.join()
    wait_for(browser, "return live.end !== null")
    rows, fields, view = browser.execute_script(
        "return [live.rows, live.info.fields, document.getElementById('view').textContent]")
    assert view == "whole run (frozen)"
    assert browser.find_element("id", "stop_reason").text == s["stop_reason"]
    log = read_log(run.cfg.log)
    at = {k: i for i, k in enumerate(log["k"])}
    col = {f: i for i, f in enumerate(fields)}
    assert len(rows) >= 0.9 * len(log["k"]) / 4            # every 4th period at 200 Hz
    for r in rows:
        i = at[r[col["k"]]]
        assert r[col["t"]] == pytest.approx(log["t"][i], abs=1e-6)
        for name in ("theta", "x"):
            assert r[col[name]] == pytest.approx(log[name][i], abs=1e-6)
        for name in ("u", "u_applied"):
            assert r[col[name]] == pytest.approx(log[name][i], abs=1e-4)
        assert r[col["lateness_us"]] == pytest.approx(log["lateness_us"][i], abs=0.1)
        assert r[col["balance"]] == (log["mode"][i] == "balance")


def test_disarm_from_the_page_stops_the_run_within_one_period(fmus, tmp_path, browser):
    run = Run(fmus, tmp_path, 20.0)
    browser.get(run.url)
    wait_for(browser, "return window.live && window.live.rows.length > 20")
    browser.find_element("id", "disarm").click()
    s = run.join()
    assert s["stop_reason"].startswith("operator: DISARM from the live view: obeyed at period")
    assert not s["duration_reached"] and s["duration_s"] < 15.0
    disarm = s["live"]["disarm"]
    log = read_log(run.cfg.log)
    # Obeyed at the start of the first period after the server had it: no period after it
    # ran, and it came within one period (plus that period's lateness on this busy host).
    assert log["k"][-1] < disarm["period"]
    assert disarm["lag_s"] <= 1.0 / run.cfg.rate + 0.05, disarm
    wait_for(browser, "return live.end !== null")
    assert browser.find_element("id", "stop_reason").text == s["stop_reason"]
    assert browser.find_element("id", "disarm").get_attribute("disabled") == "true"


def test_a_gain_tuned_from_the_page_shows_in_the_log_and_in_the_force(fmus, tmp_path, browser):
    run = Run(fmus, tmp_path, 10.0)
    browser.get(run.url)
    wait_for(browser, "return window.live && live.rows.length > 100 && "
                      "document.querySelector('#gain_L1 input')")
    row = browser.find_element("id", "gain_L1")

    def ask(value):      # type into the field and press its button (selenium's keys are slow
        browser.execute_script(          # here: seconds on a busy host)
            "const r = document.getElementById('gain_L1');"
            "r.querySelector('input').value = arguments[0]; r.querySelector('button').click()",
            value)
    ask("-2")                                             # out of range: refused
    wait_for(browser, "return live.events.some(e => e.type === 'tune' && !e.ok)")
    message = browser.find_element("id", "tune_message").text
    assert "L1=-2.0 is not allowed: it must be > 0" in message
    five = 5 * RIG_GAINS["L1"]                            # five times the catch preset's
    ask(f"{five:g}")
    wait_for(browser, "return live.events.some(e => e.type === 'tune' && e.ok)")
    assert row.find_element("css selector", ".runs").text == f"{five:g}"
    s = run.join()
    (tune,) = s["live"]["tunes"]
    (refused,) = s["live"]["refused"]
    old = s["controller_parameters"]["L1"]
    assert (tune["name"], tune["old"], tune["new"]) == ("L1", old, five)
    assert (refused["old"], refused["requested"]) == (old, -2.0)
    notes = [ln.strip() for ln in open(run.cfg.log) if ln.startswith("#,tune")]
    assert notes[0].startswith(f"#,tune refused,{refused['k']},")
    assert notes[1] == f"#,tune,{tune['k']},{tune['t']:.6f},L1,{old!r},{five!r}"
    # The force that follows: L1 multiplies sqrt|S1| in the super-twisting term, five
    # times the catch preset's here: the force's sample-to-sample change grows with it.
    log = read_log(run.cfg.log)
    i = log["k"].index(next(k for k in log["k"] if k >= tune["k"]))
    n = int(run.cfg.rate)                                 # one second either side
    def jitter(u):
        return sum(abs(b - a) for a, b in zip(u, u[1:])) / (len(u) - 1)
    before, after = jitter(log["u"][max(0, i - n):i]), jitter(log["u"][i:i + n])
    assert after > 2 * before, (before, after)


def test_a_wrong_token_changes_nothing(fmus, tmp_path, browser):
    run = Run(fmus, tmp_path, 3.0)
    wrong = run.url.rsplit("=", 1)[0] + "=" + "x" * 24
    browser.get(wrong)
    assert "needs the run's token" in browser.page_source
    assert browser.execute_script("return typeof window.live") == "undefined"
    s = run.join()
    assert s["stop_reason"] == "duration reached"
    assert s["live"]["requests"]["refused_token"] >= 1
    assert s["live"]["tunes"] == s["live"]["refused"] == [] and "disarm" not in s["live"]

