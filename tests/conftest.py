import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    """Both FMUs, built once per test session into a private folder."""
    import build

    out = build.build(tmp_path_factory.mktemp("dist"))
    return out["CartPoleController"], out["CartPolePlant"]


# The wall-clock tests check behaviour (the watchdog, counted duplicates, signals, a catch
# over UDP), not the machine: a run that a stall of this shared 2-core VM stopped on one of
# the loop's own timing bounds (accumulated lateness, overruns in a row, sensor silence, the
# node's own watchdog) gets up to two more attempts; any other failure fails at once.
# pytest prints each rerun ("R"), so none is hidden.
TIMING_STOP = (r"accumulated lateness|consecutive overruns|watchdog: no fresh sensor sample|"
               r"disarmed itself")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("realtime") is not None:
            item.add_marker(pytest.mark.flaky(reruns=2, only_rerun=[TIMING_STOP]))
