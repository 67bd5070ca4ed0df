"""What every DAQ backend shares (cartpole.hil.daq.DaqRig) over a scripted channel layer."""
import math
from pathlib import Path

import pytest
from hypothesis import given, strategies as st

from cartpole.hil.daq import DaqIO, DaqRig, unwrap
from cartpole.hil.rig import VirtualClock
from cartpole.hil.rigfile import load_rig_file

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "rigs"


class ScriptedIO(DaqIO):
    """Channels whose inputs the test sets and whose outputs it records."""

    def __init__(self):
        self.counters = (0, 0)
        self.levels = {"limit_left": True, "limit_right": True, "estop": True}  # active low
        self.written = []
        self.closed = 0
        self.fail_writes = False

    def open(self, rig):
        self.rig = rig

    def close(self):
        self.closed += 1

    def read_counters(self):
        return self.counters

    def read_lines(self):
        return dict(self.levels)

    def write_line(self, role, level):
        self.written.append((role, level))

    def write_analog(self, volts):
        if self.fail_writes:
            raise OSError("driver gone")
        self.written.append(("ao", volts))

    def write_pwm(self, duty):
        self.written.append(("pwm", duty))


def rig(name):
    io = ScriptedIO()
    return DaqRig(load_rig_file(EXAMPLES / f"{name}.toml"), io, VirtualClock()), io


@given(start=st.integers(0, 2 ** 16 - 1), steps=st.lists(st.integers(-32767, 32767),
                                                          max_size=20))
def test_a_decoders_wrapping_word_unwraps_to_the_true_count(start, steps):
    count, word = start, start
    for s in steps:
        new_word = (word + s) % 2 ** 16
        count = unwrap(count, word, new_word, 16)
        word = new_word
    assert count == start + sum(steps)


def test_direction_and_homing_give_counts_from_home_in_the_rig_files_sense():
    r, io = rig("ni_pcie6321")          # cart direction -1
    with r:
        io.counters = (100, 500)
        r.home()
        io.counters = (100 + 1024, 500 - 2000)
        s = r.read()
    assert s.pole_counts == 1024 and s.cart_counts == 2000
    assert s.theta == pytest.approx(-math.pi / 2)          # a quarter turn from hanging
    assert s.x == pytest.approx(2000 * 22.75e-6)


def test_lines_are_read_by_their_active_level_and_a_pressed_stop_refuses_to_arm():
    r, io = rig("ni_pcie6321")
    with r:
        io.levels["limit_right"] = False                    # active low: hit
        s = r.read()
        assert s.limit_right and not s.limit_left and not s.estop
        io.levels["estop"] = False
        with pytest.raises(RuntimeError, match="emergency stop is pressed"):
            r.arm()
        assert ("enable", True) not in io.written
        io.levels["estop"] = True
        r.arm()
        assert io.written[-1] == ("enable", True)
    assert io.written[-1] == ("enable", False) and io.closed == 1


def test_pwm_sets_the_direction_before_the_duty_and_stops_at_the_safe_value():
    r, io = rig("pci1751_comedi")
    with r:
        r.arm()
        io.written.clear()
        applied = r.write(-5.0)
        assert io.written[0] == ("direction", False)
        assert io.written[1][0] == "pwm"
        assert io.written[1][1] == pytest.approx(abs(applied) / (24.0 * 0.45), abs=1e-12)
    assert ("pwm", 0.0) in io.written[2:] and io.written[-1] == ("enable", False)


def test_zero_output_never_raises_and_a_non_finite_force_is_refused_at_zero():
    r, io = rig("ni_pcie6321")
    with r:
        r.arm()
        with pytest.raises(ValueError, match="force=nan"):
            r.write(float("nan"))
        assert io.written[-1] == ("ao", 0.0)
        io.fail_writes = True
        r.zero_output()                                     # swallowed
