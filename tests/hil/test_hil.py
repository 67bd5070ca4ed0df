"""The HIL master: the same controller FMU against the sim rig and the UDP emulator."""
import dataclasses
import math
import os
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import pytest

from cartpole.hil import protocol as P
from cartpole.hil.master import HilConfig, handover_time, read_log, run_hil
from controller.estimators import FilteredDifference
from cartpole.hil.rig import VirtualClock, open_rig
from cartpole.hil.rigs.sim import SimRig
from cartpole.hil.presets import PRESETS, SWINGUP_GAINS
from plant.rig import RigParams, RigPhysics, dac_code, dac_volts, zero_code

ROOT = Path(__file__).resolve().parents[2]
SUMMARY_KEYS = {"samples", "overruns", "lateness_us", "balanced", "balanced_s",
                "balance_start_s", "max_abs_x_m",
                "max_abs_theta_deg", "iae_theta_deg_s", "stop_reason", "force"}


def config(fmus, tmp_path, **kw):
    kw.setdefault("clock", "virtual")
    kw.setdefault("plots", False)
    kw.setdefault("key_file", str(tmp_path / "rig.key"))     # the emulator fixture's
    return HilConfig(controller=str(fmus[0]), log=str(tmp_path / "log.csv"),
                     summary=str(tmp_path / "summary.json"), **kw)


def log_is_complete(tmp_path, summary):
    cols = read_log(tmp_path / "log.csv")
    last = (tmp_path / "log.csv").read_text().strip().splitlines()[-1]
    assert last == f"#,stop: {summary['stop_reason']}"
    assert len(cols["k"]) == summary["samples"]
    return cols


def test_catch_balances_on_the_sim_rig(fmus, tmp_path):
    s = run_hil(config(fmus, tmp_path, preset="catch", duration=8.0, plots=True))
    assert SUMMARY_KEYS <= set(s) and {"p50", "p99", "max"} <= set(s["lateness_us"])
    assert s["stop_reason"] == "duration reached" and s["balanced"]
    assert s["max_abs_x_m"] < 0.3 and s["max_abs_theta_deg"] < 7.0
    assert s["samples"] == 8000 and s["balanced_s"] > 7.9
    log_is_complete(tmp_path, s)
    for name in ("angle", "position", "control", "lateness"):
        assert (tmp_path / f"log_{name}.png").read_bytes()[:4] == b"\x89PNG"
    # The log's units and the parameters the controller FMU ran (its read-back), beside it.
    import json

    import controller
    meta = json.loads((tmp_path / "log.csv-metadata.json").read_text())
    ran = meta["notes"][-1]["controller parameters that ran"]
    assert ran == s["controller_parameters"]
    want = controller.preset("astdtsmc", Ts=1e-3, **PRESETS["catch"].gains)
    assert {n: ran[n] for n in ("lambda1", "L1", "z_U", "m_p", "Ts")} == {
        n: getattr(want, n) for n in ("lambda1", "L1", "z_U", "m_p", "Ts")}
    assert ran["gains"] == 0 and ran["L2"] == want.L2      # the preset's L2, as given
    assert [c["name"] for c in meta["tableSchema"]["columns"]][:3] == ["k", "t", "t_sample"]


def test_the_summary_reports_the_force_of_the_balanced_stretch(fmus, tmp_path):
    """A 5 s catch: its last 3 s (from SETTLE_S after the catch) are the balanced stretch;
    a swing-up that has not handed over has none."""
    import json

    import numpy as np

    from cartpole.results.balance import FORCE_METRICS, SETTLE_S

    s = run_hil(config(fmus, tmp_path, preset="catch", duration=5.0))
    assert s["stop_reason"] == "duration reached" and set(s["force"]) == set(FORCE_METRICS)
    assert json.loads((tmp_path / "summary.json").read_text())["force"] == s["force"]
    cols = log_is_complete(tmp_path, s)
    t = np.asarray(cols["t_sample"])
    stretch = t >= handover_time(cols) + SETTLE_S        # the log's first sample under the FMU
    assert 2990 <= stretch.sum() <= 3000
    assert s["force"]["u_peak_to_peak_n"] == pytest.approx(np.ptp(np.asarray(cols["u_applied"])[
        stretch]), abs=1e-12)
    assert s["force"]["theta_std_deg"] == pytest.approx(np.degrees(np.std(np.asarray(
        cols["theta"])[stretch])))
    assert 0 < s["force"]["u_rms_above_2hz_n"] <= s["force"]["u_peak_to_peak_n"] / 2
    assert s["force"]["u_dominant_hz"] > 2.0
    hanging = run_hil(config(fmus, tmp_path, preset="swingup", duration=2.0))
    assert hanging["balance_start_s"] is None
    assert hanging["force"] == dict.fromkeys(FORCE_METRICS)


@pytest.mark.parametrize("share", [0.0, 0.75])
def test_the_master_writes_the_laws_force_plus_the_compensation_it_names(fmus, tmp_path, share):
    import numpy as np

    from cartpole.hil.loop import COULOMB_BAND

    p = RigParams()
    kb = p.motor.back_emf_damping + p.B_eq
    for preset, balancing in (("catch", True), ("swingup", False)):
        s = run_hil(config(fmus, tmp_path, preset=preset, duration=3.0,
                           coulomb_compensation=share))
        assert s["coulomb_compensation"] == share
        cols = log_is_complete(tmp_path, s)
        assert set(cols["mode"]) == {"balance" if balancing else "swingup"}
        u, applied, v = (np.asarray(cols[n], float) for n in ("u", "u_applied", "v"))
        coulomb = share * p.F_coulomb * np.tanh(v / COULOMB_BAND) if balancing else 0.0
        # within the DAC's quantum (5 mN) and the log's 4 decimals
        assert np.abs(applied - (u + kb * v + coulomb)).max() < 0.01
        if balancing and share:
            assert np.abs(coulomb).max() > 0.2         # the cart moved: the share was added


@pytest.mark.parametrize("rate", [1000.0, 100.0])
def test_implicit_super_twisting_with_the_rig_force_limit_balances(fmus, tmp_path, rate):
    from cartpole.studies.chattering import rig_force_limit

    u_max = rig_force_limit()
    # The swing-up's gains and filtered differences: a force that reaches the limit (the
    # catch's tuned gains with the Kalman filter's velocities stay well below it).
    chattering = dataclasses.replace(PRESETS["catch"], gains=SWINGUP_GAINS,
                                     estimator="difference")
    s = run_hil(config(fmus, tmp_path, preset=chattering, duration=6.0, rate=rate,
                       discretization=2, u_max=u_max))
    assert s["stop_reason"] == "duration reached" and s["balanced"]
    cols = log_is_complete(tmp_path, s)
    # The FMU applied its limit and reached it (the log keeps 4 decimals).
    assert max(abs(u) for u in cols["u"]) <= u_max + 1e-4
    assert max(abs(u) for u in cols["u"]) == pytest.approx(u_max, abs=1e-4)


def test_swingup_from_hanging_balances_within_the_track(fmus, tmp_path):
    # 35 s: on the calibrated rig the handover window opens on a pass at 16.4 s.
    s = run_hil(config(fmus, tmp_path, preset="swingup", duration=35.0))
    cols = log_is_complete(tmp_path, s)
    assert abs(abs(cols["theta"][0]) - math.pi) < 0.01          # starts hanging
    assert cols["mode"][0] == "swingup" and cols["mode"][-1] == "balance"
    first = cols["mode"].index("balance")                       # the summary says when
    assert s["balance_start_s"] == pytest.approx(cols["t_sample"][first], abs=1e-6)   # log: us
    assert s["balanced"] and s["max_abs_x_m"] < 0.3 and s["balanced_s"] > 5.0


@pytest.mark.parametrize("start_up_s", [0.0, 0.3, 2.0])
def test_the_catch_does_not_depend_on_start_up_time(fmus, tmp_path, start_up_s):
    # Before: the placed pole fell from construction on; 0.19 s of start-up ran the
    # cart into the soft limit, 0.31 s the pole past the angle limit.
    clock = VirtualClock()
    clock.t = start_up_s                  # time spent loading, homing, ... before arming
    rig = SimRig(clock, placed=PRESETS["catch"].placed)
    s = run_hil(config(fmus, tmp_path, preset="catch", duration=3.0), rig=rig)
    assert s["stop_reason"] == "duration reached" and s["balanced"], s["stop_reason"]
    cols = log_is_complete(tmp_path, s)
    # The first sample sees the pole where the operator let go of it, one count at most off.
    assert abs(cols["theta"][0] - PRESETS["catch"].placed[0]) <= rig.params.pole_rad_per_count
    assert cols["t_sample"][0] == pytest.approx(start_up_s, abs=2e-4)


def test_progress_once_per_second_from_the_run(fmus, tmp_path):
    from cartpole.hil.master import progress_line

    seen = []
    s = run_hil(config(fmus, tmp_path, preset="catch", duration=3.5), progress=seen.append)
    cols = log_is_complete(tmp_path, s)
    assert [p["t"] for p in seen] == pytest.approx([1.0, 2.0, 3.0])
    for p in seen:
        k = int(round(p["t"] * 1000)) - 1           # the period that ended at p["t"]
        assert p["theta_deg"] == pytest.approx(math.degrees(cols["theta"][k]), abs=1e-4)
        assert p["x"] == pytest.approx(cols["x"][k], abs=1e-6)
        assert p["mode"] == cols["mode"][k] and p["overruns"] == 0
        assert p["lateness_max_us"] == max(cols["lateness_us"][k - 999:k + 1])
        line = progress_line(p)
        assert f"{p['t']:.1f} s" in line and f"{p['theta_deg']:+7.2f} deg" in line
        assert "overruns 0" in line and "lateness max" in line


def sim_rig(**faults):
    return SimRig(VirtualClock(), placed=PRESETS["catch"].placed, faults=faults)


@pytest.mark.parametrize("faults, reason", [
    # 500 counts of glitch plus the pole's own motion over that period
    ({"glitch_at": 2.0}, "encoder glitch: the pole counter jumped "),
    ({"push_at": 2.0, "push": 3.0}, "soft limit: cart at x="),
    ({"estop_at": 2.0}, "emergency stop at t=2.00"),
    ({"silent_at": 2.0}, "watchdog: no fresh sensor sample for "),
    ({"raise_at": 2.0}, "exception: RuntimeError: injected driver failure at t=2.000 s"),
])
def test_each_fault_ends_in_a_safe_stop(fmus, tmp_path, faults, reason):
    rig = sim_rig(**faults)
    # The shove tips the pole by 3 cos(theta) dv / (4 L) = 6.8 rad/s: the angle bound is
    # opened so that the soft limit, the stop under test, comes first.
    extra = {"angle_limit_deg": 80.0} if "push_at" in faults else {}
    s = run_hil(config(fmus, tmp_path, preset="catch", duration=5.0, **extra), rig=rig)
    assert s["stop_reason"].startswith(reason), s["stop_reason"]
    if "glitch_at" in faults:
        jump = int(s["stop_reason"][len(reason):].split()[0])
        assert abs(jump - 500) <= 2, s["stop_reason"]
    if "silent_at" in faults:
        # the first read at or past the silence bound stops it, the default tau/10
        silence_ms = float(s["stop_reason"][len(reason):].split()[0])
        bound_ms = s["timing"]["max_silence_s"] * 1e3
        assert bound_ms <= silence_ms < bound_ms + 1.0, s["stop_reason"]
        assert s["timing"]["silence_max_s"] * 1e3 == pytest.approx(silence_ms, abs=0.05)
    cols = log_is_complete(tmp_path, s)
    # stopped within one period of the event (the push needs the cart to travel first)
    if "push_at" not in faults:
        assert 2.0 - 0.002 <= cols["t"][-1] <= 2.0 + 0.002
    zero = zero_code(rig.params)
    assert rig._pending == rig._active == zero and not rig.physics.armed


def test_arming_refuses_a_pressed_estop(fmus, tmp_path):
    rig = sim_rig(estop_at=0.0)
    s = run_hil(config(fmus, tmp_path, preset="catch", duration=1.0), rig=rig)
    assert s["stop_reason"] == "arming: the emergency stop is pressed" and s["samples"] == 0


def test_a_rig_that_disarms_itself_is_a_safe_stop_that_says_so(fmus, tmp_path):
    # A node's own watchdog (or the amplifier) switched the output off mid-run: nothing the
    # loop writes acts any more, so it must stop at once, not balance blind until the pole falls.
    rig = sim_rig()
    read = rig.read

    def read_then_drop(*args):
        sample = read(*args)
        if sample is not None and sample.t > 1.0:
            rig.physics.armed = False
        return sample

    rig.read = read_then_drop
    s = run_hil(config(fmus, tmp_path, preset="catch", duration=3.0), rig=rig)
    assert s["stop_reason"].startswith("the rig disarmed itself at t=1.00"), s["stop_reason"]
    assert s["samples"] < 1100


def test_consecutive_overruns_stop_the_run(fmus, tmp_path, monkeypatch):
    clock = VirtualClock()
    rig = SimRig(clock, placed=PRESETS["catch"].placed)
    real_read = rig.read

    def slow_read():
        if clock.now() > 1.0:
            clock.t += 0.0025                    # every period now takes 2.5 periods
        return real_read()

    rig.read = slow_read
    s = run_hil(config(fmus, tmp_path, preset="catch", duration=3.0, max_late_periods=5),
                rig=rig)
    assert s["stop_reason"].startswith("5 consecutive overruns (bound 5;")
    assert s["overruns"] == 5 and not rig.physics.armed


def test_memory_does_not_grow_with_the_run(fmus, tmp_path):
    peaks = []
    for duration in (1.0, 10.0):
        tracemalloc.start()
        run_hil(config(fmus, tmp_path, preset="catch", duration=duration))
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    assert peaks[1] - peaks[0] < 512 * 1024, peaks


# ---- the emulator process over UDP ------------------------------------------

@pytest.fixture
def emulator(tmp_path):
    """Starts ``cartpole rig-emulator`` processes; returns their URL. Their stderr
    (sessions, the node's own watchdog) is printed when a test fails. They create and use
    the key file ``tmp_path / "rig.key"``, which :func:`config` gives the master."""
    procs = []

    def start(*args):
        err = open(tmp_path / f"emulator{len(procs)}.err", "w+")
        p = subprocess.Popen([sys.executable, "-m", "cartpole", "rig-emulator", "--port",
                              "0", "--duration", "60", "--key-file", str(tmp_path / "rig.key"),
                              *args], stdout=subprocess.PIPE,
                             stderr=err, text=True, cwd=ROOT)
        procs.append((p, err))
        line = p.stdout.readline()
        assert line.startswith("rig-emulator listening on udp://127.0.0.1:"), line
        return f"udp://127.0.0.1:{int(line.rsplit(':', 1)[1])}"

    yield start
    for p, err in procs:
        p.terminate()
        p.communicate(timeout=10)
        err.seek(0)
        print(err.read())
        err.close()


# The real-time tests run at 200 Hz (less CPU beside other work) with the default
# timing bounds, which are in time: the same at every rate. They run apart from the
# parallel suite (pytest -m realtime): a third busy process on two cores stalls them.
REALTIME = dict(clock="real", rate=200.0)


@pytest.mark.realtime
def test_realtime_catch_against_the_emulator_process(fmus, tmp_path, emulator):
    url = emulator("--place-deg", "6")
    s = run_hil(config(fmus, tmp_path, rig=url, preset="catch", duration=3.0, **REALTIME))
    assert s["stop_reason"] == "duration reached", s
    assert s["balanced"] and s["max_abs_x_m"] < 0.3
    assert s["samples"] >= 0.9 * 600 and s["lateness_us"]["max"] > 0
    assert set(s["packets"]) == {"master_rejected", "node_rejected"}
    # No attack, no fault: nothing rejected, but samples that came after their read had
    # timed out (stalls of this shared VM, more of them beside busy processes), counted
    # stale: each answers one of the reads the run counted as left without a sample.
    master, node = s["packets"]["master_rejected"], s["packets"]["node_rejected"]
    assert node == dict.fromkeys(P.REASONS, 0), s["packets"]
    assert {**master, "stale": 0} == dict.fromkeys(P.REASONS, 0), s["packets"]
    assert master["stale"] <= s["stale_samples"], (s["packets"], s["stale_samples"])
    log_is_complete(tmp_path, s)


@pytest.mark.realtime
@pytest.mark.parametrize("fault, check", [
    # silence is no attack: nothing arrives, so nothing fails authentication or its format
    # (a reply late under load may still be stale), the stop names no rejection, and the
    # watchdog counted the periods without a sample
    (["--silent-after", "0.5"],
     lambda s: s["packets"]["master_rejected"]["unauthenticated"] == 0
     and s["packets"]["master_rejected"]["malformed"] == 0
     and "rejected" not in s["stop_reason"]
     and s["timing"]["silence_max_s"] >= s["timing"]["max_silence_s"]
     and s["stale_samples"] >= 1),
    # a corrupted reply fails its MAC: the master cannot tell corruption from forgery
    (["--corrupt-after", "0.5"],
     lambda s: s["packets"]["master_rejected"]["unauthenticated"] > 0
     and "the master rejected" in s["stop_reason"]),
    (["--delay-after", "0.5", "--delay-ms", "20"],
     lambda s: s["packets"]["master_rejected"]["stale"] > 0),
])
def test_emulator_faults_trip_the_watchdog(fmus, tmp_path, emulator, fault, check):
    url = emulator("--place-deg", "6", *fault)
    s = run_hil(config(fmus, tmp_path, rig=url, preset="catch", duration=5.0, **REALTIME))
    assert s["stop_reason"].startswith("watchdog: no fresh sensor sample"), s["stop_reason"]
    assert not s["duration_reached"]
    assert check(s), s["packets"]
    cols = log_is_complete(tmp_path, s)
    assert 0.45 <= cols["t_sample"][-1] <= 1.5      # the node clock: the fault begins at 0.5 s


@pytest.mark.realtime
def test_emulator_silence_stops_a_default_run_within_one_period_after_the_bound(
        fmus, tmp_path, emulator):
    """At the defaults (1 kHz, the bounds derived from the pole's time constant): an
    emulator that falls silent stops the run at the first read past the silence bound,
    ~20 ms after the last sample, so 20 ms of silence never go unanswered."""
    url = emulator("--place-deg", "6", "--silent-after", "1.0")
    cfg = config(fmus, tmp_path, rig=url, preset="catch", duration=5.0, clock="real")
    s = run_hil(cfg)
    bound, period = s["timing"]["max_silence_s"], 1.0 / cfg.rate
    assert bound < 0.02 and cfg.rate == 1000.0
    reason = s["stop_reason"]
    assert reason.startswith("watchdog: no fresh sensor sample for "), reason
    silence = float(reason.split(" for ")[1].split()[0]) * 1e-3
    # the read before this one was still inside the bound: the stop came at the first
    # period past it (reads one period apart, give or take this read's lateness)
    assert bound <= silence < bound + period + 0.5e-3, reason
    cols = log_is_complete(tmp_path, s)
    # the node's fault clock starts at the session's first READ (arming, just before the
    # first sample); the master's clock at its start-up, which beside busy processes
    # takes 0.5 s and more
    assert 0.9 <= cols["t_sample"][-1] - cols["t_sample"][0] <= 1.05


@pytest.mark.realtime
def test_duplicated_replies_are_rejected_and_counted(fmus, tmp_path, emulator):
    url = emulator("--place-deg", "6", "--duplicate-every", "5")
    s = run_hil(config(fmus, tmp_path, rig=url, preset="catch", duration=2.0, **REALTIME))
    assert s["stop_reason"] == "duration reached", s
    assert s["packets"]["master_rejected"]["duplicate"] > 0


def _hil_command(fmus, log, *args):
    return [sys.executable, "-m", "cartpole", "hil", "--controller-fmu", str(fmus[0]),
            "--log", str(log), "--no-plots", "--rate", "200",
            "--key-file", str(log.parent / "rig.key"), *args]


@pytest.mark.realtime
def test_two_consecutive_hil_runs_against_one_emulator_both_balance(fmus, tmp_path, emulator):
    import json

    url = emulator("--place-deg", "6")
    for run in (1, 2):
        log = tmp_path / f"run{run}.csv"
        p = subprocess.run(_hil_command(fmus, log, "--rig", url, "--stop-time", "3"),
                           capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert p.returncode == 0, p.stderr
        s = json.loads((tmp_path / f"run{run}_summary.json").read_text())
        assert s["stop_reason"] == "duration reached" and s["balanced"], (run, s)
        # each session starts afresh: the node's counters, the cart at the centre
        assert s["packets"]["node_rejected"] == dict.fromkeys(P.REASONS, 0)
        assert abs(read_log(log)["x"][0]) < 1e-3
        assert [line for line in p.stderr.splitlines() if line.startswith("hil ")], p.stderr


@pytest.mark.realtime
def test_sigint_and_sigterm_end_with_zero_output_and_a_readable_log(fmus, tmp_path):
    import json

    for sig in (signal.SIGINT, signal.SIGTERM):
        log = tmp_path / f"{sig.name}.csv"
        summary = tmp_path / f"{sig.name}.json"
        # This checks the signals, not the timing: a stall of this VM beside busy processes
        # (83 ms once, under SCHED_FIFO) must not stop the run before the signal does.
        p = subprocess.Popen(_hil_command(fmus, log, "--rig", "sim", "--stop-time", "60",
                                          "--summary", str(summary), "--max-lateness", "1"),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        # Signal once the loop runs (its first progress line), however long start-up took.
        seen = []
        while not (line := p.stderr.readline()).startswith("hil ") and line:
            seen.append(line)
        assert line, "".join(seen) + p.stderr.read()
        p.send_signal(sig)
        out, err = p.communicate(timeout=30)
        assert p.returncode == 3, err
        s = json.loads(summary.read_text())
        assert s["stop_reason"] == f"signal {sig.name}", s["stop_reason"]
        rows = read_log(log)["k"]
        assert len(rows) == s["samples"] >= 100          # one second at 200 Hz, less overruns
        assert log.read_text().rstrip().endswith(f"stop: signal {sig.name}")


# ---- the pieces ---------------------------------------------------------------

def test_rig_write_converts_quantizes_saturates_and_zeroes():
    rig = SimRig(VirtualClock())
    p = rig.params
    step = p.motor.force_per_volt * 20.0 / p.dac_levels
    applied = rig.write(1.0)
    assert abs(applied - 1.0) <= step / 2 and abs(applied / step - round(applied / step)) > 0
    assert rig.write(100.0) == pytest.approx(10.0 * p.motor.force_per_volt, rel=1e-12)
    with pytest.raises(ValueError, match="force=nan is not allowed"):
        rig.write(math.nan)
    assert rig._pending == zero_code(p)
    rig.zero_output()
    rig.zero_output()                                     # idempotent
    assert dac_volts(dac_code(0.0, p), p) == pytest.approx(0.0, abs=2.5e-3)


@pytest.mark.parametrize("kw, message", [
    ({"rig": "foo"}, "rig='foo' is not allowed: no backend 'foo'"),
    ({"rig": "udp://127.0.0.1"}, "rig='udp://127.0.0.1' is not allowed: write udp://HOST:PORT"),
    ({"rig": "udp://h:99999"}, "rig='udp://h:99999' is not allowed"),
    ({"faults": {"bogus": 1.0}}, "fault 'bogus' is not allowed: choose one of estop_at, "),
    ({"faults": {"push_at": 0.5}}, "fault push_at=0.5 needs push too"),
    ({"faults": {"push": 2.0}}, "fault push=2 needs push_at too"),
    ({"faults": {"estop_at": -1.0}}, "fault estop_at=-1.0 is not allowed: it must be a time"),
    ({"faults": {"glitch_at": math.nan}}, "fault glitch_at=nan is not allowed"),
    ({"rig": "udp://127.0.0.1:9", "faults": {"estop_at": 1.0}},
     "faults estop_at are not allowed with rig='udp://127.0.0.1:9'"),
    ({"u_max": -1.0}, "u_max=-1.0 is not allowed: it must be >= 0 (0: no limit)"),
    ({"u_max": math.nan}, "u_max=nan is not allowed: it must be a finite number"),
    ({"discretization": 3}, "discretization=3 is not allowed: use 1 (explicit), 2 (implicit)"),
    ({"method": 7}, "method=7 is not allowed: use 1 (DSMC), 2 (DTSMC), 3 (ADTSMC), 4"),
    ({"method": "dsmc"}, "method='dsmc' is not allowed: give its integer code"),
    ({"seed": -1}, "seed=-1 is not allowed: it must be an integer >= 0"),
    ({"duration": math.inf}, "duration=inf is not allowed"),
    ({"max_late_periods": 0}, "max_late_periods=0 is not allowed: it must be an integer >= 1"),
    ({"max_silence": 0.0}, "max_silence=0.0 is not allowed: it must be a finite number > 0"),
    ({"max_lateness": math.nan}, "max_lateness=nan is not allowed"),
    ({"preset": "hop"}, "preset='hop' is not allowed: choose one of catch, swingup"),
])
def test_hil_config_refuses_bad_values_naming_them(kw, message):
    with pytest.raises(ValueError) as err:
        HilConfig(**kw)
    assert str(err.value).startswith(message), str(err.value)


def test_hil_config_refuses_a_folder_as_log(tmp_path):
    with pytest.raises(ValueError, match="log=.* is not allowed: it must be a file path"):
        HilConfig(log=str(tmp_path))


def test_open_rig_names_what_is_allowed():
    with pytest.raises(ValueError, match="no backend 'pci1751'"):
        open_rig("pci1751:0")
    with pytest.raises(ValueError, match="write udp://HOST:PORT"):
        open_rig("udp://nohost")
    with pytest.raises(ValueError, match="clock='virtual' is allowed with the sim rig only"):
        HilConfig(rig="udp://127.0.0.1:1", clock="virtual")
    with pytest.raises(ValueError, match="rate=-5 is not allowed"):
        HilConfig(rate=-5)


def test_rig_physics_reduces_to_eq29_without_motor_and_friction():
    from plant import rhs

    p = RigParams(B_eq=0.0, F_coulomb=0.0, B_p=0.0)
    ph = RigPhysics(p, x0=(0.3, -0.5, 0.1, 0.2))
    a1, a2 = ph.accelerations(*ph.x)
    ref = rhs(0.0, ph.x, 0.0, p.cart_pole)
    assert (a1, a2) == pytest.approx((ref[1], ref[3]), rel=1e-12)
    ph.armed, ph.volts = True, 5.0
    a1, a2 = ph.accelerations(*ph.x)
    ref = rhs(0.0, ph.x, p.motor.force(5.0, 0.2), p.cart_pole)
    assert (a1, a2) == pytest.approx((ref[1], ref[3]), rel=1e-12)


def test_hard_stop_and_limit_switches():
    ph = RigPhysics(RigParams(), x0=(-math.pi, 0.0, 0.35, 1.0))
    ph.advance(0.2)
    assert ph.x[2] == pytest.approx(0.40) and ph.end_stop_hits == 1
    assert ph.limit_switches() == (False, True)


def test_filtered_difference_tracks_a_ramp_through_quantization():
    est = FilteredDifference(40.0)
    res = 2 * math.pi / 4096
    for k in range(500):
        t = k * 1e-3
        v = est.update(round(2.0 * t / res) * res, t)
    assert v == pytest.approx(2.0, abs=0.3)
