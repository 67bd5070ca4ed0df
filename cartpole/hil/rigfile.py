"""The rig file: one TOML description of a cart-pole bench that every backend reads.

Which channel is the pole encoder and which the cart encoder (resolution, direction), the
actuator (an analog output with the amplifier's gain, or PWM duty plus a direction line where
the card has no DAC), the limit switches, the emergency stop and the amplifier enable (lines
and their active level), the motor's force per volt and back-EMF damping, the safe output,
the track, and the pole and cart the controller's nominal model is built from. The sim rig,
the UDP node and the DAQ backends (NI-DAQmx, Comedi) take their calibration from it, so one
description serves all of them; ``examples/rigs/`` has one per backend.

Channel names are the backend's own (NI-DAQmx: ``"Dev1/ctr0"``, ``"Dev1/port0/line3"``;
Comedi: ``"SUBDEVICE/CHANNEL"``, e.g. ``"2/0"``); this module checks that they are non-empty
strings, the backend checks their syntax (:func:`require_channels`).

Every refusal names the file, the key, the bad value and what is allowed.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from cartpole.errors import InvalidValueError
from plant.model import CartPoleParams
from plant.rig import CalibratedMotor, MotorParams, RigParams

__all__ = ["Encoder", "Line", "Actuator", "RigFile", "load_rig_file", "parse_rig_file",
           "read_toml", "MAX_TOML_DEPTH", "MAX_TOML_BYTES",
           "update_rig_file", "require_channels", "ACTIVE_LEVELS",
           "ACTUATOR_KINDS", "ENCODER_KINDS"]

ACTIVE_LEVELS = ("high", "low")
ACTUATOR_KINDS = ("analog", "pwm")

_DEFAULT = RigParams()


class _Where:
    """Names a key in a file for error messages: ``rig.toml: [actuator] volts``."""

    def __init__(self, source: str, section: str):
        self.source, self.section = source, section

    def fail(self, key: str, value, allowed: str):
        raise InvalidValueError(f"{self.source}: [{self.section}] {key} = {value!r} is not "
                                f"allowed: {allowed}")

    def table(self, data: dict, keys: dict, required=()) -> dict:
        """``data`` checked against ``keys`` ({name: checker}); unknown keys refused."""
        if not isinstance(data, dict):
            raise InvalidValueError(f"{self.source}: [{self.section}] must be a table, "
                                    f"not {data!r}")
        unknown = sorted(set(data) - set(keys))
        if unknown:
            raise InvalidValueError(f"{self.source}: [{self.section}] has unknown key "
                                    f"{unknown[0]!r}: allowed are {', '.join(keys)}")
        missing = [k for k in required if k not in data]
        if missing:
            raise InvalidValueError(f"{self.source}: [{self.section}] needs {missing[0]!r}")
        return {k: keys[k](self, k, v) for k, v in data.items()}


def _finite(where, key, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        where.fail(key, v, "a finite number")
    return float(v)


def _within(lo: float, hi: float, unit: str, open_low: bool = False):
    """A checker of a finite number in [lo, hi] ((lo, hi] with ``open_low``): a bench's
    figures are bounded, so a typo of many orders of magnitude is refused here, not met as
    an overflow in the physics or the controller's model."""
    low = "(" if open_low else "["

    def check(where, key, v):
        if (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                or v > hi or v < lo or (open_low and v == lo)):
            where.fail(key, v, f"a number in {low}{lo:g}, {hi:g}]{unit}")
        return float(v)
    return check


def _counts(where, key, v):
    if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 2 ** 31:
        where.fail(key, v, "an integer from 1 to 2**31")
    return v


def _bits(where, key, v):
    if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 24:
        where.fail(key, v, "an integer from 1 to 24")
    return v


def _direction(where, key, v):
    if isinstance(v, bool) or v not in (1, -1):
        where.fail(key, v, "1 (counts rise with the angle or position) or -1")
    return int(v)


def _channel(where, key, v):
    if not isinstance(v, str) or not v.strip():
        where.fail(key, v, "the backend's channel name, a non-empty string")
    return v.strip()


def _text(where, key, v):
    if not isinstance(v, str):
        where.fail(key, v, "a string")
    return v


def _level(where, key, v):
    if v not in ACTIVE_LEVELS:
        where.fail(key, v, "high or low")
    return v


@dataclass(frozen=True)
class Encoder:
    """An incremental encoder: on a counter channel of the card, or behind an external
    quadrature decoder whose count the card reads as a parallel word on digital lines.

    Attributes
    ----------
    channel : str
        ``kind = "counter"``: the backend's counter (NI ``"Dev1/ctr0"``, Comedi
        ``"SUBDEVICE/CHANNEL"``); ``"decoder"``: a name for the decoder (its lines are in
        ``lines``).
    kind : str
        ``counter`` or ``decoder``.
    lines : tuple of str
        ``decoder`` only: the digital lines of its count, least significant bit first; the
        count wraps at ``2**len(lines)`` and the backend unwraps it (it must not move by
        half of that between two samples).
    direction : int
        1 when the counts rise with the pole angle (counter-clockwise seen from the front)
        or the cart position (to the right); -1 otherwise.
    counts_per_rev : int or None
        Pole encoder: counts per revolution after quadrature decoding.
    m_per_count : float or None
        Cart encoder: metres of cart travel per count.
    """

    channel: str
    kind: str = "counter"
    lines: tuple = ()
    direction: int = 1
    counts_per_rev: int | None = None
    m_per_count: float | None = None


@dataclass(frozen=True)
class Line:
    """A digital line and the level at which it means "on" (switch hit, stop pressed,
    amplifier enabled, force positive)."""

    line: str
    active: str = "high"

    def is_on(self, level: bool) -> bool:
        """Whether a read ``level`` (True: high) means on."""
        return bool(level) == (self.active == "high")

    def level(self, on: bool) -> bool:
        """The level to write for ``on``."""
        return bool(on) == (self.active == "high")


@dataclass(frozen=True)
class Actuator:
    """What drives the amplifier.

    Attributes
    ----------
    kind : str
        ``analog``: an analog output of ``-volts..+volts`` in ``bits`` bits;
        ``pwm``: a counter putting out PWM at ``pwm_frequency`` [Hz] whose duty 0..1 is
        ``|volts wanted| / volts`` (duty quantized to ``bits`` bits), and ``direction``
        giving the sign (on: positive force).
    channel : str
        The analog output or the PWM counter.
    volts : float
        Full scale [V]: the analog output's range, or the motor supply a duty of 1 gives.
    bits : int
        Resolution of the output.
    amp_gain : float
        Amplifier gain [V/V] between the output and the motor.
    safe_volts : float
        What the output is set to when the rig stops (normally 0).
    enable : Line or None
        The amplifier's enable line, if the card switches it.
    direction : Line or None
        PWM only: the direction line.
    pwm_frequency : float or None
        PWM only [Hz].
    pwm_period_channel : str or None
        PWM from two counters of an 8254 (Comedi, e.g. the PCI-1751): the counter whose
        rate sets the period; ``channel`` is then the pulse counter, gated by it.
    pwm_clock : float or None
        With ``pwm_period_channel``: the counters' input clock [Hz].
    """

    kind: str
    channel: str
    volts: float = _DEFAULT.dac_range
    bits: int = _DEFAULT.dac_bits
    amp_gain: float = _DEFAULT.motor.amp_gain
    safe_volts: float = 0.0
    enable: Line | None = None
    direction: Line | None = None
    pwm_frequency: float | None = None
    pwm_period_channel: str | None = None
    pwm_clock: float | None = None


@dataclass(frozen=True)
class RigFile:
    """A validated rig file (:func:`load_rig_file`).

    Attributes
    ----------
    name : str
    source : str
        The file it came from (for messages).
    pole_encoder, cart_encoder : Encoder
    actuator : Actuator
    limit_left, limit_right, estop : Line or None
    params : plant.rig.RigParams
        The calibration every backend uses: resolutions, output, motor, track, pole and
        cart (the controller's nominal model), friction (the sim rig's physics, and on every
        backend what the master compensates: :class:`cartpole.hil.loop.Compensation`).
    device : str
        The backend's device (NI: ``"Dev1"``; Comedi: ``"/dev/comedi0"``), empty if none.
    """

    name: str
    source: str
    pole_encoder: Encoder
    cart_encoder: Encoder
    actuator: Actuator
    params: RigParams = field(default_factory=RigParams)
    limit_left: Line | None = None
    limit_right: Line | None = None
    estop: Line | None = None
    device: str = ""

    @property
    def lines(self) -> dict:
        """Every digital line the file names: ``{role: Line}``."""
        roles = {**{f"pole_encoder.lines[{i}]": Line(x)
                    for i, x in enumerate(self.pole_encoder.lines)},
                 **{f"cart_encoder.lines[{i}]": Line(x)
                    for i, x in enumerate(self.cart_encoder.lines)},
                 "limit_left": self.limit_left, "limit_right": self.limit_right,
                 "estop": self.estop, "enable": self.actuator.enable,
                 "direction": self.actuator.direction}
        return {k: v for k, v in roles.items() if v is not None}


def _line(where, key, v):
    sub = _Where(where.source, f"{where.section}.{key}")
    got = sub.table(v, {"line": _channel, "active": _level}, required=("line",))
    return Line(**got)


ENCODER_KINDS = ("counter", "decoder")


def _lines(where, key, v):
    if (not isinstance(v, list) or not 2 <= len(v) <= 32
            or not all(isinstance(x, str) and x.strip() for x in v)):
        where.fail(key, v, "a list of 2 to 32 line names, least significant bit first")
    if len(set(v)) != len(v):
        where.fail(key, v, "each line once")
    return tuple(x.strip() for x in v)


def _encoder(source, section, data, resolution):
    where = _Where(source, section)
    checks = {"channel": _channel, "kind": _text, "lines": _lines, "direction": _direction,
              resolution: _counts if resolution == "counts_per_rev"
              else _within(1e-9, 1e-2, " m")}
    got = where.table(data, checks, required=("channel", resolution))
    kind = got.get("kind", "counter")
    if kind not in ENCODER_KINDS:
        where.fail("kind", kind, "counter or decoder")
    if (kind == "decoder") != ("lines" in got):
        raise InvalidValueError(f"{source}: [{section}] kind = {kind!r} "
                                + ("needs 'lines'" if kind == "decoder"
                                   else "takes no 'lines' (they belong to kind = 'decoder')"))
    return Encoder(**got)


def _actuator(source, data):
    where = _Where(source, "actuator")
    got = where.table(data, {"kind": _text, "channel": _channel,
                             "volts": _within(0, 1000, " V", open_low=True),
                             "bits": _bits, "amp_gain": _within(0, 1000, "", open_low=True),
                             "safe_volts": _finite,
                             "enable": _line, "direction": _line,
                             "pwm_frequency": _within(0, 1e7, " Hz", open_low=True),
                             "pwm_period_channel": _channel,
                             "pwm_clock": _within(0, 1e10, " Hz", open_low=True)},
                      required=("kind", "channel"))
    kind = got["kind"]
    if kind not in ACTUATOR_KINDS:
        where.fail("kind", kind, "analog or pwm")
    if kind == "pwm":
        for key in ("direction", "pwm_frequency"):
            if key not in got:
                raise InvalidValueError(f"{source}: [actuator] kind = 'pwm' needs {key!r}")
        if ("pwm_period_channel" in got) != ("pwm_clock" in got):
            raise InvalidValueError(f"{source}: [actuator] pwm_period_channel and pwm_clock "
                                    "go together (PWM from two counters of an 8254)")
    else:
        for key in ("direction", "pwm_frequency", "pwm_period_channel", "pwm_clock"):
            if key in got:
                where.fail(key, data[key], "only with kind = 'pwm'")
    act = Actuator(**got)
    if abs(act.safe_volts) > act.volts:
        where.fail("safe_volts", act.safe_volts, f"within +-volts = {act.volts:g}")
    return act


def _motor(source, data):
    """``force_per_volt`` and ``back_emf_damping`` (calibrated), or the IP02's constants."""
    where = _Where(source, "motor")
    calibrated = {"force_per_volt": _within(0, 1e4, " N/V", open_low=True),
                  "back_emf_damping": _within(0, 1e4, " N s/m")}
    constants = {"Kt": _within(0, 10, " N m/A", open_low=True),
                 "Km": _within(0, 10, " V s/rad", open_low=True),
                 "Rm": _within(1e-3, 1e3, " ohm"), "Kg": _within(0, 1e3, "", open_low=True),
                 "r": _within(1e-4, 1, " m"), "eta_g": _within(0, 1, "", open_low=True),
                 "eta_m": _within(0, 1, "", open_low=True)}
    assert set(constants) == {f.name for f in fields(MotorParams)} - {"amp_gain"}
    got = where.table(data, {**calibrated, **constants})
    if set(got) & set(calibrated):
        if set(got) - set(calibrated) or len(got) != 2:
            raise InvalidValueError(
                f"{source}: [motor] gives either force_per_volt and back_emf_damping (measured: "
                f"cartpole rig-check writes them) or the motor constants "
                f"{', '.join(constants)}, not a mix: got {', '.join(sorted(got))}")
        return CalibratedMotor(**got)
    return replace(MotorParams(), **got)


def parse_rig_file(data: dict, source: str = "<rig file>") -> RigFile:
    """A :class:`RigFile` from parsed TOML ``data``; raises InvalidValueError naming what is
    wrong (``source`` names the file in the message)."""
    top = _Where(source, "top level")
    sections = ("name", "device", "pole_encoder", "cart_encoder", "actuator", "motor",
                "switches", "track", "cart_pole", "friction")
    top.table(data, {k: (lambda w, key, v: v) for k in sections},
              required=("pole_encoder", "cart_encoder", "actuator", "motor"))
    name = _text(top, "name", data.get("name", Path(source).stem))
    device = _text(top, "device", data.get("device", ""))
    pole = _encoder(source, "pole_encoder", data["pole_encoder"], "counts_per_rev")
    cart = _encoder(source, "cart_encoder", data["cart_encoder"], "m_per_count")
    act = _actuator(source, data["actuator"])
    motor = _motor(source, data["motor"])
    motor = replace(motor, amp_gain=act.amp_gain)
    switches = _Where(source, "switches").table(
        data.get("switches", {}), {"limit_left": _line, "limit_right": _line, "estop": _line})
    track = _Where(source, "track").table(
        data.get("track", {}), {"limit_switch": _within(0, 100, " m", open_low=True),
                                "track_end": _within(0, 100, " m", open_low=True)})
    cp = _Where(source, "cart_pole").table(
        data.get("cart_pole", {}), {"m_p": _within(1e-3, 1e3, " kg"),
                                    "m_c": _within(1e-3, 1e3, " kg"),
                                    "L": _within(1e-2, 10, " m"),
                                    "g": _within(0.1, 100, " m/s^2")})
    friction = _Where(source, "friction").table(
        data.get("friction", {}), {"B_eq": _within(0, 1e3, " N s/m"),
                                   "F_coulomb": _within(0, 1e3, " N"),
                                   "B_p": _within(0, 10, " N m s/rad")})
    params = replace(_DEFAULT, motor=motor, cart_pole=replace(_DEFAULT.cart_pole, **cp),
                     pole_counts_per_rev=pole.counts_per_rev,
                     cart_m_per_count=cart.m_per_count, dac_bits=act.bits,
                     dac_range=act.volts, **track, **friction)
    if params.limit_switch >= params.track_end:
        raise InvalidValueError(
            f"{source}: [track] limit_switch = {params.limit_switch:g} m must lie inside "
            f"track_end = {params.track_end:g} m (the switches trip before the hard stops)")
    rig = RigFile(name=name, source=source, pole_encoder=pole, cart_encoder=cart,
                  actuator=act, params=params, device=device, **switches)
    used = {}
    for role, line in rig.lines.items():
        if line.line in used:
            raise InvalidValueError(f"{source}: {role} and {used[line.line]} both use line "
                                    f"{line.line!r}: every role needs its own line")
        used[line.line] = role
    channels = [pole.channel, cart.channel, act.channel] + (
        [act.pwm_period_channel] if act.pwm_period_channel else [])
    if len(set(channels)) != len(channels):
        raise InvalidValueError(f"{source}: the pole encoder, the cart encoder and the "
                                f"actuator need {('three', 'four')[len(channels) - 3]} "
                                f"different channels, got {channels}")
    return rig


# The deepest nesting of tables and arrays a TOML file of ours may have (a rig file needs 2,
# a study 3): deeper is refused by name, never a "maximum recursion depth exceeded".
MAX_TOML_DEPTH = 32
# The largest TOML file of ours read (a study of a thousand grid values is some 20 kB).
MAX_TOML_BYTES = 1 << 20


def _kind(mode: int) -> str:
    """What a path that is not a regular file is, in words."""
    import stat

    for test, words in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                        (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                        (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return words
    return "not a file"


def _depth(value) -> int:
    """The nesting depth of parsed TOML: 0 for a scalar."""
    children = value.values() if isinstance(value, dict) else \
        value if isinstance(value, list) else ()
    return 1 + max(map(_depth, children), default=0) if isinstance(value, (dict, list)) else 0


def read_toml(path, what: str) -> dict:
    """The TOML file at ``path`` parsed; raises InvalidValueError naming ``what`` (``"rig
    file"``, ``"--study"``) and the path when it is missing, not a regular file (a folder, a
    FIFO, a device: never opened, so a FIFO cannot hang us), unreadable, larger than
    :data:`MAX_TOML_BYTES`, not UTF-8 TOML, or nested deeper than :data:`MAX_TOML_DEPTH`."""
    import os
    import stat

    path = Path(path)
    where = f"{what} {str(path)!r}"
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise InvalidValueError(f"{where} not found") from None
    except OSError as exc:
        raise InvalidValueError(f"{where} cannot be read: {exc.strerror or exc}") from None
    if not stat.S_ISREG(mode):
        raise InvalidValueError(f"{where} is not allowed: it is not a regular file but "
                                f"{_kind(mode)}: give a TOML file")
    try:
        with open(path, "rb") as f:
            text = f.read(MAX_TOML_BYTES + 1)
    except OSError as exc:
        raise InvalidValueError(f"{where} cannot be read: {exc.strerror or exc}") from None
    if len(text) > MAX_TOML_BYTES:
        raise InvalidValueError(f"{where} is not allowed: it is larger than "
                                f"{MAX_TOML_BYTES} bytes")
    deep = (f"{where} is not allowed: its tables or arrays are nested too deeply (more than "
            f"{MAX_TOML_DEPTH} levels)")
    try:
        data = tomllib.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InvalidValueError(f"{where} is not valid TOML: {exc}") from None
    except RecursionError:
        raise InvalidValueError(deep) from None
    if _depth(data) > MAX_TOML_DEPTH:
        raise InvalidValueError(deep)
    return data


def load_rig_file(path) -> RigFile:
    """Read and validate the rig file at ``path``; raises InvalidValueError naming the file
    and what is wrong (a missing file or one that is no regular file, a TOML syntax error,
    a bad key or value): :func:`read_toml`."""
    return parse_rig_file(read_toml(path, "rig file"), str(path))


def update_rig_file(path, updates: dict) -> RigFile:
    """Write ``updates`` (``{"section.key": value}``, e.g. ``{"motor.force_per_volt": 1.1}``)
    into the rig file at ``path``, keeping its comments and layout; the result is validated
    before anything is written, and written atomically (``cartpole rig-check``)."""
    import os
    import tempfile

    import tomlkit

    from cartpole.results import outputs

    path = Path(path)
    load_rig_file(path)                       # a bad file is refused before any change
    doc = tomlkit.parse(path.read_text(encoding="utf-8"))
    for dotted, value in updates.items():
        *tables, key = dotted.split(".")
        node = doc
        for t in tables:
            if t not in node:
                node[t] = tomlkit.table()
            node = node[t]
        node[key] = value
    text = tomlkit.dumps(doc)
    rig = parse_rig_file(tomllib.loads(text), str(path))
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        outputs.replace(tmp, path, "rig file")   # a link or device there is refused
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return rig


def require_channels(rig: RigFile, backend: str, check) -> None:
    """Apply a backend's channel-syntax ``check(name) -> error text or None`` to every
    channel and line of ``rig``; raises InvalidValueError naming the first bad one."""
    named = {"pole_encoder.channel": rig.pole_encoder.channel,
             "cart_encoder.channel": rig.cart_encoder.channel,
             "actuator.channel": rig.actuator.channel,
             **({"actuator.pwm_period_channel": rig.actuator.pwm_period_channel}
                if rig.actuator.pwm_period_channel else {}),
             **{f"{role}.line": line.line for role, line in rig.lines.items()}}
    for key, name in named.items():
        problem = check(name)
        if problem:
            raise InvalidValueError(f"{rig.source}: {key} = {name!r} is not a {backend} "
                                    f"channel: {problem}")
