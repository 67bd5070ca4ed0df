"""Rig files of the comedi tests: the IP02 the presets were tuned on (examples/rigs/ip02_sim.toml's
figures), wired to a simulated Comedi card two ways."""
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "rigs"

_IP02 = (EXAMPLES / "ip02_sim.toml").read_text()
_COMMON = _IP02[_IP02.index("[motor]"):]          # motor, track, nominal pole, friction


def _decoder(base):
    return "[" + ", ".join(f'"{base}/{i}"' for i in range(16)) + "]"


# PCI-1751-like: decoders over two 8255s' lines, PWM + direction, switches on port C high.
PWM_DECODERS = f'''name = "IP02 on a simulated PCI-1751 with a PWM subdevice"
device = "/dev/comedi0"

[pole_encoder]
kind = "decoder"
channel = "pole decoder"
lines = {_decoder(0)}
counts_per_rev = 4096
direction = 1

[cart_encoder]
kind = "decoder"
channel = "cart decoder"
lines = {_decoder(1)}
m_per_count = 22.75e-6
direction = 1

[actuator]
kind = "pwm"
channel = "3/0"
pwm_frequency = 20000.0
volts = 10.0
bits = 12
amp_gain = 1.0
safe_volts = 0.0
direction = {{ line = "0/16", active = "high" }}
enable = {{ line = "0/17", active = "high" }}

[switches]
limit_left = {{ line = "0/20", active = "low" }}
limit_right = {{ line = "0/21", active = "low" }}
estop = {{ line = "0/22", active = "low" }}

{_COMMON}'''

# The paper's PCI-1751 as far as the card goes: PWM from two 8254 counters.
PCI1751_8254 = PWM_DECODERS.replace(
    'channel = "3/0"', 'channel = "2/1"\npwm_period_channel = "2/0"\npwm_clock = 10.0e6').replace(
    "with a PWM subdevice", "PWM from its 8254")

# Counters for the encoders, an analog output, the lines on a plain DIO subdevice.
COUNTERS_AO = f'''name = "IP02 on a simulated card with counters and a DAC"
device = "/dev/comedi1"

[pole_encoder]
channel = "1/0"
counts_per_rev = 4096
direction = 1

[cart_encoder]
channel = "1/1"
m_per_count = 22.75e-6
direction = -1

[actuator]
kind = "analog"
channel = "0/0"
volts = 10.0
bits = 12
amp_gain = 1.0
safe_volts = 0.0
enable = {{ line = "2/3", active = "high" }}

[switches]
limit_left = {{ line = "2/0", active = "high" }}
limit_right = {{ line = "2/1", active = "high" }}
estop = {{ line = "2/2", active = "low" }}

{_COMMON}'''


def write(tmp_path, text, name="rig.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path
