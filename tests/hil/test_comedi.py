"""The Comedi backend (cartpole.hil.rigs.comedi) through its real ctypes path, against the
simulated libcomedi (tests/hil/comedi_sim/comedi_sim.c) played by the rig physics, through
run_hil with the real safety logic, on a virtual clock (the card advances the physics to the
clock's time at every read)."""
import dataclasses
import math

import pytest

from cartpole.errors import InvalidValueError, RunError
from cartpole.hil.master import HilConfig, read_log, run_hil
from cartpole.hil.presets import PRESETS
from cartpole.hil.rig import VirtualClock
from cartpole.hil.rigfile import load_rig_file
from cartpole.hil.rigs import comedi

import comedi_rigs
from comedi_card import COUNTERS_AO, PCI1751_PWM, SimCard

pytestmark = pytest.mark.gcc


@pytest.fixture
def bench(libcomedi, tmp_path, monkeypatch):
    """``make(text, layout, **card)`` -> (rig file path, SimCard, unopened rig), the
    backend finding the simulated library through its environment variable."""
    monkeypatch.setenv(comedi.LIBRARY_ENV, str(libcomedi))

    def make(text=comedi_rigs.PCI1751_8254, layout=PCI1751_PWM, placed=None, **card):
        path = comedi_rigs.write(tmp_path, text)
        clock = VirtualClock()
        sim = SimCard(libcomedi, load_rig_file(path), clock, layout=layout, placed=placed,
                      **card)
        return path, sim, comedi.open_rig(f"comedi:{path}", clock=clock)
    return make


def hil(fmus, tmp_path, path, rig, **kw):
    cfg = HilConfig(rig=f"comedi:{path}", controller=str(fmus[0]),
                    log=str(tmp_path / "log.csv"), summary=str(tmp_path / "summary.json"),
                    plots=False, **kw)
    return run_hil(cfg, rig=rig)


def assert_safe(sim):
    """Zero output (the card's code nearest 0 V), amplifier disabled, device closed."""
    assert abs(sim.volts()) <= 10.0 / 65535 and not sim.enabled and not sim.is_open()
    assert sim.errors == []


CATCH = PRESETS["catch"].placed


@pytest.mark.parametrize("text, layout, card", [
    (comedi_rigs.PCI1751_8254, PCI1751_PWM, {}),
    (comedi_rigs.COUNTERS_AO, COUNTERS_AO, {"cart_sign": -1}),     # the file says -1
])
def test_catch_balances_through_the_ctypes_path(fmus, tmp_path, bench, text, layout, card):
    path, sim, rig = bench(text, layout, placed=CATCH, **card)
    s = hil(fmus, tmp_path, path, rig, preset="catch", duration=4.0)
    assert s["stop_reason"] == "duration reached" and s["balanced"], s["stop_reason"]
    assert s["clock"] == "virtual" and s["samples"] == 4000
    assert s["max_abs_x_m"] < 0.3 and s["max_abs_theta_deg"] < 7.0
    cols = read_log(tmp_path / "log.csv")
    # What the loop saw is the card's physics, through the decoders or counters.
    assert abs(cols["theta"][0] - CATCH[0]) <= 2 * rig.params.pole_rad_per_count
    assert abs(cols["x"][-1] - sim.physics.x[2]) < 0.01
    if text is comedi_rigs.PCI1751_8254:
        # 10 MHz / 20 kHz: the period counter a rate generator of 500 counts
        assert sim.modes[(2, 0)] == 4 and sim.loaded[(2, 0)] == 500
    assert_safe(sim)


def test_swingup_from_hanging_balances(fmus, tmp_path, bench):
    path, sim, rig = bench(comedi_rigs.COUNTERS_AO, COUNTERS_AO, cart_sign=-1)
    s = hil(fmus, tmp_path, path, rig, preset="swingup", duration=30.0)
    cols = read_log(tmp_path / "log.csv")
    assert abs(abs(cols["theta"][0]) - math.pi) < 0.01
    assert cols["mode"][0] == "swingup" and cols["mode"][-1] == "balance"
    assert s["balanced"] and s["max_abs_x_m"] < 0.3, s["stop_reason"]
    assert_safe(sim)


def test_a_failing_read_stops_the_run_with_the_drivers_error(fmus, tmp_path, bench):
    path, sim, rig = bench(placed=CATCH)
    sim.fail_at = 1.5
    s = hil(fmus, tmp_path, path, rig, preset="catch", duration=4.0)
    assert s["stop_reason"].startswith("exception: RunError: comedi: comedi_dio_bitfield2("
                                       "/dev/comedi0, 0, 0, 0) failed: Input/output error"), \
        s["stop_reason"]
    assert 1.49 < read_log(tmp_path / "log.csv")["t"][-1] < 1.5
    assert abs(sim.volts()) <= 10.0 / 65535 and not sim.enabled and not sim.is_open()


def test_a_driver_that_stops_answering_trips_the_timing_stop(fmus, tmp_path, bench):
    # A synchronous read that hangs for 0.1 s (half the pole's time constant: the pole does
    # not fall meanwhile): the run stops at the first read after it.
    path, sim, rig = bench(placed=CATCH)
    sim.stall_at, sim.stall_s = 2.0, 0.1
    s = hil(fmus, tmp_path, path, rig, preset="catch", duration=4.0)
    assert s["stop_reason"].startswith("accumulated lateness: the loop lost 99"), \
        s["stop_reason"]
    assert read_log(tmp_path / "log.csv")["t"][-1] == pytest.approx(2.0, abs=2e-3)
    assert_safe(sim)


def test_a_late_period_counts_as_an_overrun_and_the_run_goes_on(fmus, tmp_path, bench):
    path, sim, rig = bench(placed=CATCH)
    sim.stall_at, sim.stall_s = 2.0, 0.0015          # one read 1.5 periods long
    s = hil(fmus, tmp_path, path, rig, preset="catch", duration=3.0)
    assert s["stop_reason"] == "duration reached" and s["balanced"]
    assert s["overruns"] == 1 and s["timing"]["late_periods_max"] == 1
    # the loop re-aligned to the next deadline: one period lost, none late
    assert s["timing"]["lateness_max_s"] == pytest.approx(1e-3, abs=1e-5)
    assert_safe(sim)


def test_the_estop_line_stops_the_run(fmus, tmp_path, bench):
    path, sim, rig = bench(placed=CATCH)
    sim.estop_at = 2.0
    s = hil(fmus, tmp_path, path, rig, preset="catch", duration=4.0)
    assert s["stop_reason"].startswith("emergency stop at t=2.00"), s["stop_reason"]
    assert_safe(sim)


def test_a_pressed_estop_refuses_to_arm(fmus, tmp_path, bench):
    path, sim, rig = bench(placed=CATCH)
    sim.estop = True
    s = hil(fmus, tmp_path, path, rig, preset="catch", duration=1.0)
    assert s["stop_reason"] == "arming: the emergency stop is pressed" and s["samples"] == 0
    assert ("dio", "enable", True) not in sim.writes
    assert_safe(sim)


def test_the_limit_switch_line_stops_the_run(fmus, tmp_path, bench):
    path, sim, rig = bench(placed=CATCH)
    # Shove the cart to the right at 2 s; the soft limit beyond the switch lets it reach it.
    real = sim.advance

    def push():
        real()
        if sim.physics.t >= 2.0 and not getattr(sim, "pushed", False):
            sim.pushed = True
            sim.physics.x[3] += 3.0
    sim.advance = push
    # The shove tips the pole at 6.8 rad/s: the angle bound opened, the switch comes first.
    s = hil(fmus, tmp_path, path, rig, preset="catch", duration=4.0, soft_limit_x=0.39,
            angle_limit_deg=80.0)
    assert s["stop_reason"].startswith("limit switch right at t=2."), s["stop_reason"]
    assert 0.38 <= read_log(tmp_path / "log.csv")["x"][-1] + 0.01
    assert_safe(sim)


def test_8254_pwm_writes_the_pulse_after_the_direction_and_is_off_unarmed(bench):
    path, sim, rig = bench()
    with rig:
        assert sim.writes[-1] == ("dio", "enable", False) and sim.volts() == 0.0
        rig.arm()
        sim.writes.clear()
        applied = rig.write(-2.0)                  # N
        volts = applied / rig.params.motor.force_per_volt       # after the 12-bit step
        assert volts == pytest.approx(-1.87, abs=0.01)
        assert sim.writes[0] == ("dio", "direction", False)
        counts = round(-volts / 10.0 * 500)        # of the 500 a period (10 MHz, 20 kHz)
        assert sim.writes[1] == ("data", comedi.SUBD_COUNTER, counts)
        assert sim.volts() == pytest.approx(-counts / 50, abs=1e-12)
        rig.zero_output()                          # the one-shot's mode again, no count
        assert sim.writes[-1] == ("mode", (2, 1), 2) and sim.volts() == 0.0
    assert_safe(sim)


def test_the_pwm_subdevice_gets_its_period_and_a_share_of_maxdata(bench):
    path, sim, rig = bench(comedi_rigs.PWM_DECODERS)
    with rig:
        rig.arm()
        volts = rig.write(2.0) / rig.params.motor.force_per_volt
        assert sim.pwm_period_ns == 50_000 and sim.writes[-1] == ("data", comedi.SUBD_PWM,
                                                                   round(volts / 10 * 4095))
        assert sim.volts() == pytest.approx(round(volts / 10 * 4095) / 4095 * 10)
    assert_safe(sim)


def test_a_16_bit_counter_is_unwrapped_past_its_width(bench):
    layout = {**COUNTERS_AO, 1: (comedi.SUBD_COUNTER, 2, 0xFFFF, (0.0, 0.0), False)}
    path, sim, rig = bench(comedi_rigs.COUNTERS_AO, layout, cart_sign=-1)
    with rig:
        rig.home()
        for turn in range(20):                      # 81920 counts: past 2**15 and 2**16
            sim.move(dtheta=2 * math.pi)
            assert rig.read().pole_counts == 4096 * (turn + 1)
        sim.move(dtheta=-5 * math.pi)               # back by 2.5 turns at once
        assert rig.read().pole_counts == 4096 * 20 - 10240
    assert_safe(sim)


# -- opening: every refusal names what is wrong ---------------------------------------------
def test_a_missing_library_is_refused_naming_the_package(tmp_path, monkeypatch):
    monkeypatch.setenv(comedi.LIBRARY_ENV, str(tmp_path / "nothing.so"))
    with pytest.raises(RunError, match="libcomedi not found: install comedilib / libcomedi0"):
        comedi.load_library()
    monkeypatch.delenv(comedi.LIBRARY_ENV)
    monkeypatch.setattr(comedi.ctypes.util, "find_library", lambda name: None)
    with pytest.raises(RunError, match="^libcomedi not found: install comedilib / libcomedi0$"):
        comedi.load_library()


def test_a_wrong_device_file_is_refused_with_strerror(bench):
    path, sim, rig = bench()
    sim.rig = dataclasses.replace(sim.rig, device="/dev/comedi9")    # the card is there
    with pytest.raises(RunError, match=r"comedi_open\(/dev/comedi0\) failed: No such file"):
        rig.open()
    assert not sim.is_open()


@pytest.mark.parametrize("edit, message", [
    # an output on port C high, where the switches are inputs: the 8255 sets the port at once
    (('enable = { line = "0/17"', 'enable = { line = "0/23"'),
     "limit_left = '0/20' should be an input but the card made it an output: .* give inputs "
     "and outputs separate ports"),
    (('channel = "3/0"', 'channel = "2/0"'), "is a counter subdevice \\(an 8254.*give "
     "\\[actuator\\] pwm_period_channel and pwm_clock"),
    (('channel = "3/0"', 'channel = "2/1"\npwm_period_channel = "2/0"\npwm_clock = 1e10'),
     "= 500000 counts a period: an 8254 counter takes 2 to 65535"),
    (('channel = "3/0"', 'channel = "2/1"\npwm_period_channel = "0/5"\npwm_clock = 1e7'),
     "actuator.pwm_period_channel = '0/5' is a digital I/O subdevice; it needs counter"),
    (('channel = "3/0"', 'channel = "0/5"'), "actuator.channel = '0/5' is a digital I/O "
     "subdevice; it needs PWM"),
    (('"0/15"]', '"0/24"]'), "subdevice 0 of /dev/comedi0 has channels 0 to 23"),
    (('channel = "3/0"', 'channel = "7/0"'), "has subdevices 0 to 3"),
])
def test_a_rig_file_the_card_cannot_serve_is_refused_closed(bench, edit, message):
    path, sim, rig = bench(comedi_rigs.PWM_DECODERS.replace(*edit))
    with pytest.raises(RunError, match=message):
        rig.open()
    assert not sim.is_open()


@pytest.mark.parametrize("url, message", [
    ("comedi:", "write comedi:RIGFILE"),
    ("comedi:/no/such.toml", "not found"),
])
def test_bad_urls_are_refused_before_anything_opens(url, message):
    with pytest.raises(InvalidValueError, match=message):
        HilConfig(rig=url)


def test_channels_must_be_subdevice_slash_channel(tmp_path):
    path = comedi_rigs.write(tmp_path, comedi_rigs.COUNTERS_AO.replace('"1/1"', '"ctr1"'))
    with pytest.raises(InvalidValueError, match="cart_encoder.channel = 'ctr1' is not a comedi "
                                                "channel: write SUBDEVICE/CHANNEL"):
        HilConfig(rig=f"comedi:{path}")


def test_the_example_pci1751_file_is_a_valid_comedi_rig_file():
    comedi.check_url(f"comedi:{comedi_rigs.EXAMPLES / 'pci1751_comedi.toml'}")


def test_the_options_the_hil_master_gives_every_card_open_a_comedi_rig(libcomedi, tmp_path,
                                                                       monkeypatch):
    """``cartpole hil --rig comedi:FILE`` opens the rig with the master's own options (the
    tests above pass an opened rig; this is the command's path)."""
    from cartpole.hil.master import _rig_options
    from cartpole.hil.rig import open_rig

    monkeypatch.setenv(comedi.LIBRARY_ENV, str(libcomedi))
    path = comedi_rigs.write(tmp_path, comedi_rigs.PCI1751_8254)
    cfg = HilConfig(rig=f"comedi:{path}", log=str(tmp_path / "log.csv"), plots=False)
    clock = VirtualClock()
    rig = open_rig(cfg.rig, **_rig_options(cfg, PRESETS["catch"], clock, 1e-3))
    assert rig.rig_file.source == str(path) and rig.clock is clock
