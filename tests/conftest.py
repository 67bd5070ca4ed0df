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


# The host itself: a machine whose hypervisor stalls every process (a bare paced loop with no
# work, under the loop's SCHED_FIFO, missing its 1 kHz deadlines) cannot run any real-time
# test, whatever the code does. Two CPU-bound processes beside it do not do that (SCHED_FIFO
# runs first); on 2026-12-21 from 15:20 this VM's host did (4.4 % of the bare loop's periods
# more than a period late, up to 12.5 ms). Then the wall-clock tests are skipped, each
# naming what was measured; on any other machine they run.
HOST_MISSED_MAX = 0.01          # share of a bare 1 kHz loop's periods more than 1 ms late


@pytest.fixture(scope="session")
def host_timing():
    """A bare 1 kHz loop paced like the HIL master's, 2 s under its scheduling."""
    from cartpole.hil.rig import scheduling
    from cartpole.studies.hil_bench import bare_loop

    with scheduling("realtime") as got:
        bare = bare_loop(2.0, 1000.0)
    return {**bare, "scheduling": got}


@pytest.fixture(autouse=True)
def _a_host_that_holds_real_time(request):
    if request.node.get_closest_marker("realtime") is None:
        return
    bare = request.getfixturevalue("host_timing")
    if bare["missed"] > HOST_MISSED_MAX * bare["periods"]:
        pytest.skip(f"this machine cannot hold a 1 kHz loop with no work: a bare paced loop "
                    f"({bare['scheduling']}) missed {bare['missed']} of {bare['periods']} "
                    f"deadlines by more than a period (p99 lateness {bare['p99_us']:.0f} us, "
                    f"max {bare['max_us']:.0f} us); allowed: {HOST_MISSED_MAX:.0%}")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("realtime") is not None:
            item.add_marker(pytest.mark.flaky(reruns=2, only_rerun=[TIMING_STOP]))
