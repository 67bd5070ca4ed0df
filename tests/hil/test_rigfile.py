"""The rig file: the examples load, every bad key or value is refused by name, and a
calibration written back keeps the file's comments."""
import copy
import tomllib
from pathlib import Path

import pytest

from cartpole.hil.rigfile import load_rig_file, parse_rig_file, update_rig_file
from plant.rig import CalibratedMotor, RigParams

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "rigs"


def example(name):
    return tomllib.loads((EXAMPLES / f"{name}.toml").read_text())


@pytest.mark.parametrize("name", ["ip02_sim", "ni_pcie6321", "pci1751_comedi"])
def test_every_example_rig_file_loads(name):
    rig = load_rig_file(EXAMPLES / f"{name}.toml")
    assert rig.params.max_force > 0
    assert rig.pole_encoder.counts_per_rev == rig.params.pole_counts_per_rev


def test_the_sim_rig_file_is_the_calibrated_rig_the_presets_were_tuned_on():
    assert load_rig_file(EXAMPLES / "ip02_sim.toml").params == RigParams()


def test_the_pci1751_file_reads_its_encoders_through_decoders_and_drives_pwm():
    rig = load_rig_file(EXAMPLES / "pci1751_comedi.toml")
    assert rig.pole_encoder.kind == "decoder" and len(rig.pole_encoder.lines) == 16
    assert rig.actuator.kind == "pwm" and rig.actuator.direction.line == "0/16"
    assert rig.params.dac_bits == 10 and rig.params.dac_range == 24.0
    assert isinstance(rig.params.motor, CalibratedMotor)
    assert rig.params.max_force == pytest.approx(24.0 * 0.45)


def test_lines_read_and_write_by_their_active_level():
    rig = load_rig_file(EXAMPLES / "ni_pcie6321.toml")
    assert rig.limit_left.is_on(False) and not rig.limit_left.is_on(True)     # active low
    assert rig.actuator.enable.level(True) is True                            # active high


BAD = [
    (("pole_encoder", "counts_per_rev"), 0, "[pole_encoder] counts_per_rev = 0"),
    (("pole_encoder", "counts_per_rev"), 40.5, "counts_per_rev = 40.5"),
    (("cart_encoder", "m_per_count"), -1e-6, "[cart_encoder] m_per_count = -1e-06"),
    (("cart_encoder", "direction"), 0, "direction = 0"),
    (("actuator", "kind"), "servo", "kind = 'servo'"),
    (("actuator", "volts"), float("nan"), "volts = nan"),
    (("actuator", "bits"), 40, "bits = 40"),
    (("actuator", "safe_volts"), 12.0, "safe_volts = 12.0"),
    (("actuator", "pwm_frequency"), 1000.0, "only with kind = 'pwm'"),
    (("motor", "force_per_volt"), "1.07", "force_per_volt = '1.07'"),
    (("motor", "Kt"), 1.0, "not a mix"),
    (("switches", "estop"), {"line": "Dev1/port0/line2", "active": "closed"},
     "active = 'closed'"),
    (("switches", "estop"), {"line": "Dev1/port0/line0"}, "estop and limit_left"),
    (("track", "limit_switch"), 0.5, "limit_switch = 0.5 m must lie inside"),
    (("track", "length"), 1.0, "unknown key 'length'"),
    (("cart_encoder", "channel"), "Dev1/ctr0", "three different channels"),
    (("pole_encoder", "lines"), ["a", "b"], "takes no 'lines'"),
    # Bounded: a typo of many orders of magnitude is refused, not met in the physics.
    (("actuator", "volts"), 1e308, "volts = 1e+308 is not allowed: a number in (0, 1000] V"),
    (("actuator", "amp_gain"), 1e300, "amp_gain = 1e+300"),
    (("cart_pole", "L"), 1e-300, "[cart_pole] L = 1e-300"),
    (("cart_pole", "g"), 1e-300, "[cart_pole] g = 1e-300"),
    (("cart_pole", "m_c"), 1e300, "[cart_pole] m_c = 1e+300"),
    (("friction", "B_eq"), 1e300, "[friction] B_eq = 1e+300"),
    (("cart_encoder", "m_per_count"), 1e300, "m_per_count = 1e+300"),
]


@pytest.mark.parametrize("keys, value, named", BAD, ids=[b[2] for b in BAD])
def test_a_bad_value_is_refused_naming_the_file_the_key_and_the_value(keys, value, named):
    data = copy.deepcopy(example("ni_pcie6321"))
    data.setdefault(keys[0], {})[keys[1]] = value
    with pytest.raises(ValueError) as err:
        parse_rig_file(data, "bench.toml")
    assert "bench.toml" in str(err.value) and named in str(err.value)


@pytest.mark.parametrize("section", ["pole_encoder", "cart_encoder", "actuator", "motor"])
def test_a_missing_section_is_named(section):
    data = example("ip02_sim")
    del data[section]
    with pytest.raises(ValueError, match=f"needs {section!r}"):
        parse_rig_file(data, "bench.toml")


def test_a_missing_or_broken_file_is_named(tmp_path):
    with pytest.raises(ValueError, match="none.toml' not found"):
        load_rig_file(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[actuator\nkind = 'analog'\n")
    with pytest.raises(ValueError, match="bad.toml' is not valid TOML"):
        load_rig_file(bad)


def test_a_calibration_written_back_keeps_the_comments_and_is_validated_first(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text((EXAMPLES / "ni_pcie6321.toml").read_text())
    rig = update_rig_file(path, {"motor.force_per_volt": 1.125, "cart_encoder.direction": 1})
    assert rig.params.motor.force_per_volt == 1.125 and rig.cart_encoder.direction == 1
    text = path.read_text()
    assert "# measured by cartpole rig-check" in text and "normally closed" in text
    assert load_rig_file(path) == rig
    before = path.read_text()
    with pytest.raises(ValueError, match="force_per_volt = -2"):
        update_rig_file(path, {"motor.force_per_volt": -2.0})
    assert path.read_text() == before                   # nothing written
    assert [p.name for p in tmp_path.iterdir()] == ["rig.toml"]


def test_pwm_from_two_8254_counters_takes_the_period_counter_and_the_clock_together():
    rig = load_rig_file(EXAMPLES / "pci1751_comedi.toml")
    assert (rig.actuator.channel, rig.actuator.pwm_period_channel) == ("2/1", "2/0")
    assert rig.actuator.pwm_clock == 10.0e6
    data = example("pci1751_comedi")
    del data["actuator"]["pwm_clock"]
    with pytest.raises(ValueError, match="pwm_period_channel and pwm_clock go together"):
        parse_rig_file(data, "bench.toml")
    data = example("pci1751_comedi")
    data["actuator"]["pwm_period_channel"] = "2/1"
    with pytest.raises(ValueError, match="need four different channels"):
        parse_rig_file(data, "bench.toml")
    data = example("ni_pcie6321")
    data["actuator"]["pwm_clock"] = 1e7
    with pytest.raises(ValueError, match="pwm_clock = 10000000.0 is not allowed: only with "
                                         "kind = 'pwm'"):
        parse_rig_file(data, "bench.toml")


def test_a_motor_constant_out_of_range_and_a_missing_motor_are_refused():
    data = example("ip02_sim")
    data["motor"]["Rm"] = 1e-300
    with pytest.raises(ValueError, match=r"\[motor\] Rm = 1e-300 is not allowed"):
        parse_rig_file(data, "bench.toml")


def test_a_fifo_or_a_folder_is_refused_at_once_and_deep_nesting_is_named(tmp_path):
    import os
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)                                   # reading it would block for ever
    with pytest.raises(ValueError, match="fifo.toml' is not allowed: it is not a regular file"):
        load_rig_file(fifo)
    with pytest.raises(ValueError, match="is not a regular file"):
        load_rig_file(tmp_path)
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 100000 + "]" * 100000 + "\n")
    with pytest.raises(ValueError, match="deep.toml' is not allowed: .* nested too deeply"):
        load_rig_file(deep)
