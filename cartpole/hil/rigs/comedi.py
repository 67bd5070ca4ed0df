"""``comedi:RIGFILE``: a rig behind a Linux Comedi card, through libcomedi and ctypes.

The rig file (:mod:`cartpole.hil.rigfile`) names the device (``device = "/dev/comedi0"``)
and every channel as ``SUBDEVICE/CHANNEL``. What this backend drives:

- encoders on a counter subdevice (``kind = "counter"``: ``comedi_data_read``, unwrapped
  at the counter's width, its first value taken as signed), or an external quadrature decoder read as a
  parallel word on digital lines (``kind = "decoder"``: ``comedi_dio_bitfield2``, 32
  lines a call);
- the actuator on an analog output (``comedi_find_range`` for a range covering
  ``+-volts``, ``comedi_from_phys``, ``comedi_data_write``), or PWM plus the direction
  line: on a PWM subdevice (``INSN_CONFIG_PWM_SET_PERIOD`` at ``pwm_frequency``, the duty
  written as a share of the channel's maxdata), or from two counters of an 8254 (the
  PCI-1751's: :meth:`ComediIO._setup_8254`);
- the switches, the e-stop (inputs) and the enable and direction lines (outputs) on
  digital lines, each configured with ``comedi_dio_config`` and read back with
  ``comedi_dio_get_config``: a card that configures lines by port (an 8255 sets 8 or 4
  lines at once, as on the PCI-1751) and so turned an input into an output is refused.

No hardware clock is assumed: the loop paces itself (``RealClock``). Every libcomedi call
goes through :meth:`ComediIO._call`, which turns a failure into a RunError with
``comedi_strerror``'s text; the master then stops the run with zero output.

The library: ``$CARTPOLE_LIBCOMEDI`` (a path; the tests point it at their simulated
libcomedi) or ``ctypes.util.find_library("comedi")``.

Comedi's 8254 (``comedi_8254.c``, used by ``adv_pci_dio``) takes only
``INSN_CONFIG_SET_COUNTER_MODE``, ``INSN_CONFIG_RESET`` and ``INSN_CONFIG_8254_READ_STATUS``
and a count: no duty cycle. So PWM on it takes two counters, the period counter's output
wired to the pulse counter's gate on the card's connector (``pwm_period_channel``,
``pwm_clock`` in the rig file).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os

from cartpole.errors import InvalidValueError, RunError
from cartpole.hil.daq import DaqIO, DaqRig, unwrap
from cartpole.hil.rigfile import RigFile, load_rig_file, require_channels

__all__ = ["ComediIO", "open_rig", "check_url", "load_library", "parse_channel",
           "LIBRARY_ENV", "SUBDEVICE_TYPES"]

LIBRARY_ENV = "CARTPOLE_LIBCOMEDI"

# comedi.h
SUBDEVICE_TYPES = {0: "unused", 1: "analog input", 2: "analog output", 3: "digital input",
                   4: "digital output", 5: "digital I/O", 6: "counter", 7: "timer",
                   8: "memory", 9: "calibration", 10: "processor", 11: "serial", 12: "PWM"}
SUBD_AO, SUBD_DI, SUBD_DO, SUBD_DIO, SUBD_COUNTER, SUBD_PWM = 2, 3, 4, 5, 6, 12
COMEDI_INPUT, COMEDI_OUTPUT = 0, 1
AREF_GROUND = 0
UNIT_VOLT = 0
INSN_CONFIG = 3 | 0x8000000 | 0x4000000          # INSN_MASK_WRITE | INSN_MASK_READ
INSN_CONFIG_PWM_SET_PERIOD = 5000
INSN_CONFIG_SET_COUNTER_MODE = 4097
I8254_MODE1, I8254_MODE2, I8254_BINARY = 1 << 1, 2 << 1, 0     # comedi_8254.h

lsampl_t = ctypes.c_uint


class ComediRange(ctypes.Structure):
    """``comedi_range``."""
    _fields_ = [("min", ctypes.c_double), ("max", ctypes.c_double), ("unit", ctypes.c_uint)]


class ComediInsn(ctypes.Structure):
    """``comedi_insn``."""
    _fields_ = [("insn", ctypes.c_uint), ("n", ctypes.c_uint),
                ("data", ctypes.POINTER(lsampl_t)), ("subdev", ctypes.c_uint),
                ("chanspec", ctypes.c_uint), ("unused", ctypes.c_uint * 3)]


def cr_pack(chan: int, rng: int = 0, aref: int = AREF_GROUND) -> int:
    """comedi.h's ``CR_PACK``."""
    return ((aref & 0x3) << 24) | ((rng & 0xff) << 16) | chan


_u = ctypes.c_uint
_dev = ctypes.c_void_p
# name: (restype, argtypes), as comedilib.h declares them
_PROTOTYPES = {
    "comedi_open": (_dev, [ctypes.c_char_p]),
    "comedi_close": (ctypes.c_int, [_dev]),
    "comedi_errno": (ctypes.c_int, []),
    "comedi_strerror": (ctypes.c_char_p, [ctypes.c_int]),
    "comedi_get_n_subdevices": (ctypes.c_int, [_dev]),
    "comedi_get_subdevice_type": (ctypes.c_int, [_dev, _u]),
    "comedi_get_n_channels": (ctypes.c_int, [_dev, _u]),
    "comedi_get_maxdata": (lsampl_t, [_dev, _u, _u]),
    "comedi_find_range": (ctypes.c_int, [_dev, _u, _u, _u, ctypes.c_double, ctypes.c_double]),
    "comedi_get_range": (ctypes.POINTER(ComediRange), [_dev, _u, _u, _u]),
    "comedi_from_phys": (lsampl_t, [ctypes.c_double, ctypes.POINTER(ComediRange), lsampl_t]),
    "comedi_data_read": (ctypes.c_int, [_dev, _u, _u, _u, _u, ctypes.POINTER(lsampl_t)]),
    "comedi_data_write": (ctypes.c_int, [_dev, _u, _u, _u, _u, lsampl_t]),
    "comedi_dio_config": (ctypes.c_int, [_dev, _u, _u, _u]),
    "comedi_dio_get_config": (ctypes.c_int, [_dev, _u, _u, ctypes.POINTER(_u)]),
    "comedi_dio_write": (ctypes.c_int, [_dev, _u, _u, _u]),
    "comedi_dio_bitfield2": (ctypes.c_int, [_dev, _u, _u, ctypes.POINTER(_u), _u]),
    "comedi_do_insn": (ctypes.c_int, [_dev, ctypes.POINTER(ComediInsn)]),
}

MISSING = "libcomedi not found: install comedilib / libcomedi0"


def load_library(path: str | None = None):
    """libcomedi with its prototypes set: ``path``, else ``$CARTPOLE_LIBCOMEDI``, else the
    system's; raises RunError when there is none or it lacks a function."""
    path = path or os.environ.get(LIBRARY_ENV) or ctypes.util.find_library("comedi")
    if not path:
        raise RunError(MISSING)
    try:
        lib = ctypes.CDLL(path)
    except OSError as exc:
        raise RunError(f"{MISSING} ({path!r} cannot be loaded: {exc})") from None
    for name, (restype, argtypes) in _PROTOTYPES.items():
        try:
            fn = getattr(lib, name)
        except AttributeError:
            raise RunError(f"{path!r} is not a usable libcomedi: it has no {name}") from None
        fn.restype, fn.argtypes = restype, argtypes
    return lib


def parse_channel(name: str) -> tuple[int, int]:
    """``"SUBDEVICE/CHANNEL"`` as two integers; raises InvalidValueError."""
    problem = _channel_problem(name)
    if problem:
        raise InvalidValueError(f"channel {name!r} is not allowed: {problem}")
    s, c = name.split("/")
    return int(s), int(c)


def _channel_problem(name: str) -> str | None:
    parts = name.split("/")
    if len(parts) != 2 or not all(p.isdigit() for p in parts):
        return "write SUBDEVICE/CHANNEL, two whole numbers, e.g. 0/3"
    return None


def _check_rig(rig: RigFile) -> None:
    """The Comedi syntax of every channel the file names (a decoder's ``channel`` is only a
    name: its lines carry the bits)."""
    def check(name):
        if name in (rig.pole_encoder.channel, rig.cart_encoder.channel):
            enc = rig.pole_encoder if name == rig.pole_encoder.channel else rig.cart_encoder
            if enc.kind == "decoder":
                return None
        return _channel_problem(name)
    require_channels(rig, "comedi", check)
    if not rig.device:
        raise InvalidValueError(f"{rig.source}: device = '' is not allowed: the comedi "
                                "backend needs the device file, e.g. device = '/dev/comedi0'")


_INPUTS = ("limit_left", "limit_right", "estop")
_OUTPUTS = ("enable", "direction")


class ComediIO(DaqIO):
    """The channel layer of a Comedi card (:class:`~cartpole.hil.daq.DaqIO`).

    Parameters
    ----------
    library : str, optional
        libcomedi's path (default: :func:`load_library`'s search).
    """

    def __init__(self, library: str | None = None):
        self._library = library
        self.lib = None
        self.dev = None
        self._bits = _u()

    # -- every call checked in one place ---------------------------------------------------
    def _call(self, name: str, *args, fail=lambda r: r < 0, what: str = ""):
        """``lib.name(dev, *args)``; a failure (``fail(result)``) raises RunError with
        ``comedi_strerror``'s text and the call's arguments."""
        result = getattr(self.lib, name)(self.dev, *args)
        if fail(result):
            raise RunError(self._error(name, args, what))
        return result

    def _error(self, name, args, what="") -> str:
        errno = self.lib.comedi_errno()
        text = (self.lib.comedi_strerror(errno) or b"unknown error").decode(errors="replace")
        shown = ", ".join([self.device] + [str(a) for a in args if isinstance(a, (int, float))])
        return f"comedi: {name}({shown}) failed{what}: {text} (errno {errno})"

    # -- DaqIO -----------------------------------------------------------------------------
    def open(self, rig: RigFile) -> None:
        _check_rig(rig)
        self.rig = rig
        self.device = rig.device
        self.lib = load_library(self._library)
        dev = self.lib.comedi_open(rig.device.encode())
        if not dev:
            self.dev = None
            raise RunError(self._error("comedi_open", ()))
        self.dev = dev
        try:
            self._n_subdevices = self._call("comedi_get_n_subdevices")
            self._setup_lines()
            self._setup_encoders()
            self._setup_actuator()
        except BaseException:
            self.close()
            raise

    def _subdevice(self, role: str, name: str, kinds: tuple) -> tuple[int, int, int]:
        """``(subdevice, channel, type)`` of ``name``, its type one of ``kinds``."""
        s, c = parse_channel(name)
        if s >= self._n_subdevices:
            raise RunError(f"{self.rig.source}: {role} = {name!r}: {self.device} has "
                           f"subdevices 0 to {self._n_subdevices - 1}")
        kind = self._call("comedi_get_subdevice_type", s)
        n = self._call("comedi_get_n_channels", s)
        if c >= n:
            raise RunError(f"{self.rig.source}: {role} = {name!r}: subdevice {s} of "
                           f"{self.device} has channels 0 to {n - 1}")
        if kind not in kinds:
            raise RunError(f"{self.rig.source}: {role} = {name!r} is a "
                           f"{SUBDEVICE_TYPES.get(kind, kind)} subdevice; it needs "
                           + " or ".join(SUBDEVICE_TYPES[k] for k in kinds))
        return s, c, kind

    def _setup_lines(self) -> None:
        """Configure every digital line, read the directions back, plan the word reads."""
        rig = self.rig
        want = {}                                   # (s, c): (role, direction)
        for role, line in rig.lines.items():
            out = role in _OUTPUTS
            kinds = (SUBD_DIO, SUBD_DO) if out else (SUBD_DIO, SUBD_DI)
            s, c, kind = self._subdevice(f"{role}.line", line.line, kinds)
            want[(s, c)] = (role, COMEDI_OUTPUT if out else COMEDI_INPUT, kind)
        for (s, c), (role, direction, kind) in want.items():
            if kind == SUBD_DIO:
                self._call("comedi_dio_config", s, c, direction, what=f" ({role})")
        got = _u()
        for (s, c), (role, direction, kind) in want.items():
            if kind != SUBD_DIO:
                continue
            self._call("comedi_dio_get_config", s, c, ctypes.byref(got), what=f" ({role})")
            if got.value != direction:
                raise RunError(
                    f"{rig.source}: {role} = '{s}/{c}' should be an "
                    f"{'output' if direction else 'input'} but the card made it an "
                    f"{'output' if got.value else 'input'}: it sets directions by port "
                    "(an 8255's lines 0-7, 8-15, 16-19, 20-23) and a line of the other "
                    "direction shares this one's; give inputs and outputs separate ports")
        # A word read per (subdevice, base channel): 32 lines a call.
        self._words = sorted({(s, c - c % 32) for (s, c) in want})
        self._where = {role: (s, c) for (s, c), (role, _, _) in want.items()}
        self._outputs = {role: self._where[role] for role in _OUTPUTS if role in self._where}

    def _setup_encoders(self) -> None:
        self._encoders = []
        self._last, self._count = [None, None], [0, 0]      # counters: raw, unwrapped
        for role, enc in (("pole_encoder", self.rig.pole_encoder),
                          ("cart_encoder", self.rig.cart_encoder)):
            if enc.kind == "decoder":
                bits = [self._where[f"{role}.lines[{i}]"] for i in range(len(enc.lines))]
                self._encoders.append(("decoder", bits, None))
            else:
                s, c, _ = self._subdevice(f"{role}.channel", enc.channel, (SUBD_COUNTER,))
                maxdata = self._call("comedi_get_maxdata", s, c, fail=lambda r: r == 0)
                self._encoders.append(("counter", (s, c), maxdata))

    def _setup_actuator(self) -> None:
        act = self.rig.actuator
        if act.kind == "analog":
            s, c, _ = self._subdevice("actuator.channel", act.channel, (SUBD_AO,))
            rng = self._call("comedi_find_range", s, c, UNIT_VOLT, -act.volts, act.volts,
                             what=f": no range of the output covers +-{act.volts:g} V")
            self._range = self._call("comedi_get_range", s, c, rng, fail=lambda r: not r)
        else:
            s, c = parse_channel(act.channel)
            counter = (s < self._n_subdevices
                       and self._call("comedi_get_subdevice_type", s) == SUBD_COUNTER)
            if counter:
                self._setup_8254(act)
                return
            s, c, _ = self._subdevice("actuator.channel", act.channel, (SUBD_PWM,))
            period_ns = int(round(1e9 / act.pwm_frequency))
            self._insn_config(s, c, [INSN_CONFIG_PWM_SET_PERIOD, period_ns],
                              f"INSN_CONFIG_PWM_SET_PERIOD {period_ns} ns")
            self._period_counts = None
        self._out = (s, c)
        self._maxdata = self._call("comedi_get_maxdata", s, c, fail=lambda r: r == 0)

    def _setup_8254(self, act) -> None:
        """PWM from two 8254 counters: the period counter as a rate generator (mode 2) at
        ``pwm_frequency``, its output wired to the pulse counter's gate; the pulse counter
        (``channel``) a retriggerable one-shot (mode 1) whose count is the pulse's length.
        Its output is low during the pulse (the 8254's mode 1). Off: the mode written again
        with no count, which leaves the one-shot unarmed and its output high."""
        where = self.rig.source
        if act.pwm_period_channel is None:
            raise RunError(
                f"{where}: actuator.channel = {act.channel!r} is a counter subdevice (an "
                "8254, as on adv_pci_dio's cards): its PWM needs a second counter for the "
                "period, its output wired to this one's gate: give [actuator] "
                "pwm_period_channel and pwm_clock (the counters' input clock [Hz])")
        s, c, _ = self._subdevice("actuator.channel", act.channel, (SUBD_COUNTER,))
        ps, pc, _ = self._subdevice("actuator.pwm_period_channel", act.pwm_period_channel,
                                    (SUBD_COUNTER,))
        n = int(round(act.pwm_clock / act.pwm_frequency))
        if not 2 <= n <= 0xFFFF:
            raise RunError(f"{where}: pwm_clock / pwm_frequency = {act.pwm_clock:g} / "
                           f"{act.pwm_frequency:g} = {n} counts a period: an 8254 counter "
                           "takes 2 to 65535")
        self._mode(s, c, I8254_MODE1)          # unarmed: output high, no pulse
        self._mode(ps, pc, I8254_MODE2)
        self._call("comedi_data_write", ps, pc, 0, AREF_GROUND, n,
                   what=" (the PWM period counter's count)")
        self._out = (s, c)
        self._period_counts = n

    def _mode(self, s: int, c: int, mode: int) -> None:
        self._insn_config(s, c, [INSN_CONFIG_SET_COUNTER_MODE, mode | I8254_BINARY],
                          f"INSN_CONFIG_SET_COUNTER_MODE {mode}")

    def _insn_config(self, s: int, c: int, words: list, what: str) -> None:
        data = (lsampl_t * len(words))(*words)
        insn = ComediInsn(insn=INSN_CONFIG, n=len(words), data=data, subdev=s,
                          chanspec=cr_pack(c))
        self._call("comedi_do_insn", ctypes.byref(insn), what=f" ({what} on {s}/{c})")

    def close(self) -> None:
        dev, self.dev = self.dev, None
        if dev and self.lib is not None:
            self.lib.comedi_close(dev)              # nothing left to do if it fails

    def _read_words(self) -> dict:
        """``{(s, base): bits}`` of every digital word the rig file uses."""
        out = {}
        bits = self._bits
        for s, base in self._words:
            bits.value = 0
            self._call("comedi_dio_bitfield2", s, 0, ctypes.byref(bits), base)
            out[(s, base)] = bits.value
        return out

    @staticmethod
    def _level(words: dict, where) -> bool:
        s, c = where
        return bool(words[(s, c - c % 32)] >> (c % 32) & 1)

    def read_counters(self) -> tuple[int, int]:
        words = None
        out = []
        data = lsampl_t()
        for i, (kind, where, maxdata) in enumerate(self._encoders):
            if kind == "decoder":
                if words is None:
                    words = self._read_words()
                out.append(sum(self._level(words, w) << b for b, w in enumerate(where)))
                continue
            s, c = where
            self._call("comedi_data_read", s, c, 0, AREF_GROUND, ctypes.byref(data))
            raw, last = data.value, self._last[i]
            # A counter wraps at its width (an 8254's 16 bits: 0.75 m of an IP02 cart):
            # unwrapped here, its first value taken as signed.
            self._count[i] = (unwrap(self._count[i], last, raw, maxdata.bit_length())
                              if last is not None
                              else raw - (maxdata + 1) if raw > maxdata // 2 else raw)
            self._last[i] = raw
            out.append(self._count[i])
        return out[0], out[1]

    def read_lines(self) -> dict:
        words = self._read_words()
        return {role: self._level(words, self._where[role]) for role in _INPUTS
                if role in self._where}

    def write_line(self, role: str, level: bool) -> None:
        s, c = self._outputs[role]
        self._call("comedi_dio_write", s, c, int(bool(level)), what=f" ({role})")

    def write_analog(self, volts: float) -> None:
        s, c = self._out
        code = self.lib.comedi_from_phys(float(volts), self._range, self._maxdata)
        self._call("comedi_data_write", s, c, 0, AREF_GROUND, code)

    def write_pwm(self, duty: float) -> None:
        s, c = self._out
        duty = min(1.0, max(0.0, float(duty)))
        n = self._period_counts
        if n is None:                           # a PWM subdevice
            self._call("comedi_data_write", s, c, 0, AREF_GROUND,
                       int(round(duty * self._maxdata)))
            return
        counts = int(round(duty * n))
        if counts == 0:
            self._mode(s, c, I8254_MODE1)       # unarmed: no pulse at all
        else:
            self._call("comedi_data_write", s, c, 0, AREF_GROUND, counts,
                       what=" (the PWM pulse counter's count)")


def check_url(url: str) -> None:
    """Raise InvalidValueError unless ``url`` is ``comedi:RIGFILE`` with a valid rig file
    whose channels are Comedi's (opens no device)."""
    _check_rig(_rig_file(url))


def _rig_file(url: str) -> RigFile:
    scheme, sep, path = url.partition(":")
    if scheme != "comedi" or not sep or not path:
        raise InvalidValueError(f"rig={url!r} is not allowed: write comedi:RIGFILE, e.g. "
                                "comedi:examples/rigs/pci1751_comedi.toml")
    return load_rig_file(path)


def open_rig(url: str, clock=None, timeout: float | None = None, period: float | None = None,
             library: str | None = None, **options) -> DaqRig:
    """The rig of ``comedi:RIGFILE`` (unopened; ``with`` opens it).

    ``timeout`` and ``period`` (what the HIL master gives every card) are not used: Comedi's
    reads are synchronous, a slow one shows as lateness, and the loop paces itself.
    """
    if clock is None:
        raise InvalidValueError("the comedi rig needs the run's clock")
    if options:
        raise InvalidValueError(f"option {next(iter(options))!r} is not allowed with the "
                                "comedi rig")
    rig = _rig_file(url)
    _check_rig(rig)
    return DaqRig(rig, ComediIO(library), clock)
