"""The live view's tests' helpers: a sim-rig real-clock run with its live view in a thread,
headless Chromium driven by selenium."""
import shutil
import threading
import time

import pytest

from cartpole.hil.live import LiveView
from cartpole.hil.live.browser import chromium_flags, find_chromium
from cartpole.hil.master import HilConfig, run_hil

CHROMEDRIVER = shutil.which("chromedriver")
NEEDS_CHROMIUM = pytest.mark.skipif(
    find_chromium() is None or CHROMEDRIVER is None,
    reason="needs Debian's chromium and chromium-driver (.ci/run installs them)")

# Short runs at 200 Hz with generous timing stops: the host is shared and busy; what is
# tested is the page, not the host's real time.
REALTIME = dict(clock="real", rate=200.0, max_lateness=0.5, max_late_periods=50,
                max_silence=0.2, plots=False, preset="catch")


class Run:
    """A real-clock run with its live view, in a thread; the page's URL at once."""

    def __init__(self, fmus, tmp_path, duration):
        self.cfg = HilConfig(controller=str(fmus[0]), log=str(tmp_path / "log.csv"),
                             summary=str(tmp_path / "summary.json"), duration=duration,
                             **REALTIME)
        self.view = LiveView(self.cfg)
        self.url = self.view.start()
        self.summary = None
        self.thread = threading.Thread(target=self._run)
        self.thread.start()

    def _run(self):
        try:
            self.summary = run_hil(self.cfg, live=self.view)
        finally:
            self.view.close(1.0)

    def join(self):
        self.thread.join(120)
        assert self.summary is not None
        return self.summary


@pytest.fixture
def browser(tmp_path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = find_chromium()
    for flag in chromium_flags(tmp_path / "profile"):
        opts.add_argument(flag)
    opts.add_argument("--window-size=1400,1000")
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(30)
    yield driver
    driver.quit()


def wait_for(driver, script, timeout=20.0):
    until = time.monotonic() + timeout
    while time.monotonic() < until:
        value = driver.execute_script(script)
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"the page never had {script}: " + str(driver.execute_script(
        "return window.live && [live.events, live.refused, live.end, live.rows.length]")))
