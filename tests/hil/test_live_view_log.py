"""``cartpole view LOG`` in a real browser (headless Chromium): a finished run's log in the
live view's page, frozen on the whole run, its tunes and its stop reason shown."""
from cartpole.hil.live import LiveView, view_log
from cartpole.hil.live.feed import Tune
from cartpole.hil.presets import RIG_GAINS
from cartpole.hil.master import HilConfig, read_log, run_hil
from live_run import NEEDS_CHROMIUM, browser, wait_for  # noqa: F401 (a fixture)

pytestmark = NEEDS_CHROMIUM


def test_a_finished_runs_log_opens_in_the_same_page(fmus, tmp_path, browser):
    cfg = HilConfig(controller=str(fmus[0]), log=str(tmp_path / "run.csv"), clock="virtual",
                    plots=False, preset="catch", duration=2.0,
                    summary=str(tmp_path / "run_summary.json"))
    view = LiveView(cfg)
    view.start()
    view.feed.inject(Tune("L1", 20.0, 0.0))
    view.feed.inject(Tune("L1", -1.0, 0.0))
    try:
        s = run_hil(cfg, live=view)
    finally:
        view.close(0.0)
    server = view_log(cfg.log)
    try:
        browser.get(server.url)
        wait_for(browser, "return window.live && live.end !== null")
        rows, fields, mode = browser.execute_script(
            "return [live.rows, live.info.fields, document.getElementById('mode').textContent]")
        assert browser.find_element("id", "view").text == "whole run (frozen)"
        assert browser.find_element("id", "stop_reason").text == s["stop_reason"]
        changes = browser.find_element("id", "changes").text.splitlines()
        assert changes[0] == f"t=0.000 s: L1 {RIG_GAINS['L1']:g} -> 20"
        assert changes[1].startswith("t=0.001 s: L1 = -1 refused: ") and \
            "L1=-1.0 is not allowed" in changes[1]
        assert browser.execute_script("return document.title") == "cartpole live view"
        assert browser.find_element("id", "title").text.startswith("run.csv: catch on sim")
        assert mode == "balance"
    finally:
        server.close(0.0)
    log = read_log(cfg.log)
    col = {f: i for i, f in enumerate(fields)}
    assert [r[col["k"]] for r in rows] == [k for k in log["k"] if k % 20 == 0]
    at = {k: i for i, k in enumerate(log["k"])}
    for r in rows:
        assert r[col["u"]] == log["u"][at[r[col["k"]]]]
