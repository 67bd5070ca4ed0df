"""The NI-DAQmx backend through run_hil, against a simulated card with the nidaqmx API's shape
(sim_nidaqmx.SimulatedCard, monkeypatched in place of nidaqmx.Task): the backend's own tasks,
channels, timing and waits run; the card's sample clock paces the loop in virtual time."""
import copy
import math
import sys
import tomllib
from pathlib import Path

import nidaqmx
import nidaqmx.errors
import pytest
import tomlkit
from nidaqmx.constants import AcquisitionType, AngleUnits, EncoderType, LengthUnits

from cartpole.errors import RunError
from cartpole.hil.master import HilConfig, read_log, run_hil
from cartpole.hil.presets import PRESETS
from cartpole.hil.rig import SampleClock, VirtualClock
from cartpole.hil.rigfile import load_rig_file
from cartpole.hil.rigs import nidaqmx as ni
from sim_nidaqmx import SimulatedCard

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "rigs"
NI_FILE = EXAMPLES / "ni_pcie6321.toml"


@pytest.fixture
def card(monkeypatch):
    """A simulated PCIe-6321 wired as examples/rigs/ni_pcie6321.toml says, as nidaqmx.Task."""
    def make(path=NI_FILE, placed=PRESETS["catch"].placed):
        c = SimulatedCard(load_rig_file(path), VirtualClock(), placed)
        monkeypatch.setattr(nidaqmx, "Task", c.Task)
        return c
    return make


def run(fmus, tmp_path, card, preset="catch", duration=3.0, rate=1000.0, **kw):
    url = f"nidaqmx:{card.rig.source}"
    cfg = HilConfig(rig=url, controller=str(fmus[0]), preset=preset, duration=duration,
                    rate=rate, log=str(tmp_path / "log.csv"),
                    summary=str(tmp_path / "summary.json"), plots=False, priority="normal",
                    **kw)
    return run_hil(cfg, rig=ni.open_rig(url, clock=card.clock, period=1.0 / rate))


def left_safe(card):
    """Everything closed, the output at the safe value, the amplifier disabled."""
    enable = card.rig.actuator.enable
    assert card.open_tasks == [] and card.reserved == {}
    assert card.volts == card.rig.actuator.safe_volts == 0.0
    assert card.lines_out[enable.line] == enable.level(False) and not card.physics.armed


def test_a_catch_balances_paced_by_the_cards_sample_clock(fmus, tmp_path, card):
    c = card()
    at_tick = {}
    c.hand = lambda card, physics: at_tick.setdefault(card.ticks, physics.x[2])
    s = run(fmus, tmp_path, c, duration=3.0)
    assert s["stop_reason"] == "duration reached" and s["balanced"], s["stop_reason"]
    assert s["samples"] == 3000 and s["overruns"] == 0 and s["max_abs_theta_deg"] < 7.0
    # One wait for the sample clock a period (and one before the first), in virtual time.
    assert c.ticks == 3001 and c.clock.now() == pytest.approx(3.001)
    assert all(late is False for _, _, late in c.waits)
    cols = read_log(tmp_path / "log.csv")
    assert cols["t_sample"][:3] == pytest.approx([0.001, 0.002, 0.003])
    assert abs(cols["theta"][0] - PRESETS["catch"].placed[0]) < 0.01
    # Period k reads the counts latched at tick k + 1. The cart encoder counts down to the
    # right on this bench (direction -1): x is still the physics' x, to a count.
    assert [at_tick[k + 1] for k in cols["k"]] == pytest.approx(cols["x"], abs=23e-6)
    assert max(abs(x) for x in cols["x"]) > 1e-3
    left_safe(c)


def test_the_backend_sets_up_x4_counters_on_the_outputs_sample_clock(fmus, tmp_path, card):
    c = card()
    with ni.open_rig(f"nidaqmx:{NI_FILE}", clock=c.clock, period=1e-3):
        pole, cart, ao = (c.task_of(ch) for ch in ("Dev1/ctr0", "Dev1/ctr1", "Dev1/ao0"))
        _, _, pole_cfg = pole.channels[0]
        _, _, cart_cfg = cart.channels[0]
        assert pole_cfg["encoder"] == "angular" and pole_cfg["pulses_per_rev"] == 1024
        assert cart_cfg["encoder"] == "linear"
        assert cart_cfg["dist_per_pulse"] == pytest.approx(4 * 22.75e-6)
        for cfg in (pole_cfg, cart_cfg):
            assert cfg["decoding_type"] == EncoderType.X_4
        assert pole_cfg["units"] == AngleUnits.TICKS and cart_cfg["units"] == LengthUnits.TICKS
        for task in (pole, cart):
            assert task.timing.config == {"rate": 1000.0, "source": "/Dev1/ao/SampleClock",
                                          "sample_mode": AcquisitionType.HW_TIMED_SINGLE_POINT}
        assert ao.timing.config["source"] == "" and ao.hw_timed
        assert ao.channels[0][2]["min_val"] == -10.0 and ao.channels[0][2]["max_val"] == 10.0
        assert c.ao_written == [0.0, 0.0]          # the safe value at start, then zeroed
    left_safe(c)


def test_a_swing_up_from_hanging_on_the_card(fmus, tmp_path, card):
    c = card(placed=None)
    s = run(fmus, tmp_path, c, preset="swingup", duration=30.0, rate=500.0)
    cols = read_log(tmp_path / "log.csv")
    assert abs(abs(cols["theta"][0]) - math.pi) < 0.02
    assert cols["mode"][0] == "swingup" and cols["mode"][-1] == "balance"
    assert s["stop_reason"] == "duration reached" and s["balanced"], s["stop_reason"]
    assert s["max_abs_x_m"] < 0.3 and s["balanced_s"] > 3.0
    left_safe(c)


def test_a_card_whose_sample_clock_stops_trips_the_watchdog(fmus, tmp_path, card):
    c = card()
    c.silent_from = 2001                       # from t = 2.001 s every wait times out
    s = run(fmus, tmp_path, c, duration=5.0)
    assert s["stop_reason"].startswith("watchdog: no fresh sensor sample for "), s["stop_reason"]
    silence_ms = float(s["stop_reason"].split(" for ")[1].split()[0])
    bound_ms = s["timing"]["max_silence_s"] * 1e3
    # The wait times out after 2 periods: the stop comes within one more wait.
    assert bound_ms <= silence_ms < bound_ms + 2.0 + 1e-6, s["stop_reason"]
    assert [w for w in c.waits if w[2] is None][0] == (2000, 2e-3, None)
    assert s["stale_samples"] >= 9
    left_safe(c)


def test_the_emergency_stop_line_stops_the_run(fmus, tmp_path, card):
    c = card()
    c.estop_at = 2.0
    s = run(fmus, tmp_path, c, duration=5.0)
    assert s["stop_reason"] == "emergency stop at t=2.000 s", s["stop_reason"]
    left_safe(c)


def test_a_pressed_emergency_stop_refuses_to_arm(fmus, tmp_path, card):
    c = card()
    c.estop_at = 0.0
    s = run(fmus, tmp_path, c, duration=1.0)
    assert s["stop_reason"] == "arming: the emergency stop is pressed" and s["samples"] == 0
    enable = c.rig.actuator.enable
    assert enable.level(True) not in [c.lines_out.get(enable.line)]
    left_safe(c)


def test_a_limit_switch_stops_the_run(fmus, tmp_path, card):
    c = card()

    def hand(card, physics):                   # shoves the cart onto the right switch
        if card.clock.now() >= 2.0 and physics.x[2] < 0.385:
            physics.x[2] = 0.385

    c.hand = hand
    s = run(fmus, tmp_path, c, duration=5.0, soft_limit_x=0.39)
    assert s["stop_reason"].startswith("limit switch right at t=2.000 s (x=0.38"), \
        s["stop_reason"]
    left_safe(c)


def test_a_late_tick_reported_by_the_card_is_an_overrun(fmus, tmp_path, card):
    c = card()
    c.late_ticks = {1500}
    s = run(fmus, tmp_path, c, duration=3.0)
    assert s["stop_reason"] == "duration reached" and s["balanced"], s["stop_reason"]
    assert s["overruns"] == 1 and s["samples"] == 2999
    assert s["timing"]["late_periods_max"] == 1
    cols = read_log(tmp_path / "log.csv")
    # Period k reads tick k + 1: the wait after period 1498 came at tick 1501, a tick late.
    k = list(cols["k"])
    assert 1499 not in k and {1498, 1500} <= set(k)


def test_late_ticks_in_a_row_stop_the_run_at_the_bound(fmus, tmp_path, card):
    c = card()
    c.late_ticks = set(range(1000, 1200, 2))   # every wait from t = 1 s comes a tick late
    s = run(fmus, tmp_path, c, duration=3.0)
    bound = s["timing"]["max_late_periods"]
    assert bound == 20
    assert s["stop_reason"].startswith(
        f"20 consecutive overruns (bound 20; the card's sample clock reported 1 missed "
        "tick(s) after period"), s["stop_reason"]
    assert s["overruns"] == 20
    left_safe(c)


def test_a_card_that_vanishes_mid_run_stops_safely(fmus, tmp_path, card):
    c = card()

    def unplug(card, physics):
        if card.clock.now() >= 1.0:
            card.gone = True

    c.hand = unplug
    s = run(fmus, tmp_path, c, duration=3.0)
    assert s["stop_reason"].startswith("exception: DaqError: Device cannot be accessed"), \
        s["stop_reason"]
    assert c.open_tasks == []


def test_without_the_driver_the_backend_says_to_install_ni_daqmx(fmus, tmp_path):
    try:
        nidaqmx.Task().close()
    except nidaqmx.errors.DaqNotFoundError:
        pass
    else:
        pytest.skip("NI-DAQmx is installed here: the refusal cannot happen")
    url = f"nidaqmx:{NI_FILE}"
    rig = ni.open_rig(url, period=1e-3)
    with pytest.raises(RunError, match="install NI-DAQmx from ni.com"):
        with rig:
            pass
    cfg = HilConfig(rig=url, controller=str(fmus[0]), duration=1.0, plots=False,
                    log=str(tmp_path / "log.csv"), summary=None, priority="normal")
    # a rig that never opened: a start-up failure, and nothing written
    from cartpole.errors import StartupError

    with pytest.raises(StartupError, match="install NI-DAQmx from ni.com"):
        run_hil(cfg)
    assert not (tmp_path / "log.csv").exists()


def test_without_the_package_the_backend_says_how_to_get_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "nidaqmx", None)          # import nidaqmx fails
    rig = ni.open_rig(f"nidaqmx:{NI_FILE}", period=1e-3)
    with pytest.raises(RunError, match=r"pip install 'cartpole-smc\[nidaqmx\]'"):
        rig.open()


def variant(tmp_path, edit, base=NI_FILE):
    data = tomllib.loads(base.read_text())
    edit(data)
    path = tmp_path / "bench.toml"
    path.write_text(tomlkit.dumps(data))
    return f"nidaqmx:{path}"


BAD = [
    (lambda d: d["actuator"].update(channel="Dev1/ai0"),
     "[actuator] channel = 'Dev1/ai0' is not an analog output"),
    (lambda d: d["pole_encoder"].update(counts_per_rev=4002),
     "counts_per_rev = 4002 is not allowed with X4 decoding"),
    (lambda d: d["cart_encoder"].update(channel="Dev2/ctr1"),
     "device = 'Dev1', but a channel is on 'Dev2'"),
    (lambda d: d["switches"]["estop"].update(line="Dev1/pfi2"),
     "estop line = 'Dev1/pfi2' is not a digital line"),
    (lambda d: d["cart_encoder"].update(channel="Dev1/port1/line0"),
     "[cart_encoder] channel = 'Dev1/port1/line0' is not a counter"),
]


@pytest.mark.parametrize("edit, named", BAD, ids=[b[1] for b in BAD])
def test_a_rig_file_the_card_cannot_drive_is_refused_by_name(tmp_path, edit, named):
    url = variant(tmp_path, edit)
    with pytest.raises(ValueError) as err:
        HilConfig(rig=url)
    assert "bench.toml" in str(err.value) and named in str(err.value)


def test_the_pwm_and_decoder_bench_is_refused_with_the_backend_that_drives_it():
    with pytest.raises(ValueError, match=r"\[pole_encoder\] kind = 'decoder' is not allowed "
                                         r"with nidaqmx.*comedi"):
        ni.check_url(f"nidaqmx:{EXAMPLES / 'pci1751_comedi.toml'}")
    with pytest.raises(ValueError, match="write nidaqmx:RIGFILE"):
        ni.check_url("nidaqmx:")
    with pytest.raises(ValueError, match="period=None is not allowed"):
        ni.open_rig(f"nidaqmx:{NI_FILE}")


def test_the_clock_counts_missed_ticks_from_its_time_base():
    base = VirtualClock()
    answers = iter([False, True, None, False])
    steps = iter([0.001, 0.003, 0.002, 0.001])        # when each wait returns

    def wait():
        base.t += next(steps)
        return next(answers)

    clock = SampleClock(base, 1e-3, wait)
    assert [clock.next_tick() for _ in range(4)] == [0, 2, 0, 0]
    assert clock.tick == pytest.approx(0.007) and not clock.silent
    with pytest.raises(ValueError, match="period=0 is not allowed"):
        SampleClock(base, 0, wait)


def test_without_a_task_method_the_wait_calls_the_drivers_c_function(monkeypatch):
    # nidaqmx 1.x has no Task.wait_for_next_sample_clock: the backend calls the driver's
    # DAQmxWaitForNextSampleClock through the package's own loader. Here that function is a
    # C-callable stand-in, so the ctypes call itself runs.
    import ctypes
    from types import SimpleNamespace

    from nidaqmx import _lib

    answers = iter([(0, 0), (0, 1), (-209802, 0), (-200474, 0)])
    calls = []

    def c_wait(handle, timeout, late):
        code, value = next(answers)
        calls.append((handle, timeout))
        late[0] = value
        return code

    proto = ctypes.CFUNCTYPE(ctypes.c_int32, ctypes.c_void_p, ctypes.c_double,
                             ctypes.POINTER(_lib.c_bool32))
    func = proto(c_wait)
    monkeypatch.setattr(_lib, "lib_importer", SimpleNamespace(
        windll=SimpleNamespace(DAQmxWaitForNextSampleClock=func), task_handle=ctypes.c_void_p))

    def check_for_error(code):
        if code < 0:
            raise nidaqmx.errors.DaqError("timed out", code)

    task = SimpleNamespace(_handle=ctypes.c_void_p(1234),
                           _interpreter=SimpleNamespace(check_for_error=check_for_error))
    io = ni.NidaqmxIO(1000.0, 8e-4, wait_timeout=2e-3)
    io._ao = task
    assert [io.wait() for _ in range(4)] == [False, True, True, None]
    assert io.silent and io.read_counters() is None
    assert calls == [(1234, 2e-3)] * 4
