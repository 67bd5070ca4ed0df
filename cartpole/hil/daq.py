"""A rig behind a DAQ card, whatever the driver: the logic every card backend shares.

A card backend (``cartpole.hil.rigs.nidaqmx``, ``cartpole.hil.rigs.comedi``) supplies only
its channel layer, a :class:`DaqIO`: raw counter values, raw line levels, a voltage or a PWM
duty out. :class:`DaqRig` turns that into the :class:`~cartpole.hil.rig.Rig` the HIL master
drives, from the rig file (:mod:`cartpole.hil.rigfile`): encoder direction and homing, an
external decoder's wrapping count, the lines' active levels, the amplifier enable, the
emergency stop checked before arming, the DAC code to volts or to PWM duty and direction,
and the safe output on every way out.
"""
from __future__ import annotations

import abc

from plant.rig import Encoders, dac_volts, zero_code

from cartpole.errors import RunError
from cartpole.hil.rig import Rig, RigSample
from cartpole.hil.rigfile import RigFile

__all__ = ["DaqIO", "DaqRig", "unwrap"]


class DaqIO(abc.ABC):
    """A card's channels as the rig file names them. Raise on a driver failure; the
    :class:`DaqRig` and the master turn that into a safe stop."""

    @abc.abstractmethod
    def open(self, rig: RigFile) -> None:
        """Create the channels the rig file names (and start the sample clock, if any)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release every channel. Idempotent."""

    @abc.abstractmethod
    def read_counters(self) -> tuple[int, int] | None:
        """The raw pole and cart values: a counter's count, or a decoder's word as read on
        its lines (least significant line first), direction not applied; None when the card
        brought no fresh sample (its sample clock did not come: the loop's silence bound
        counts it)."""

    @abc.abstractmethod
    def read_lines(self) -> dict:
        """``{role: level}`` (True: high) of the input lines the rig file names, by the roles
        of :attr:`RigFile.lines`: ``limit_left``, ``limit_right``, ``estop``."""

    @abc.abstractmethod
    def write_line(self, role: str, level: bool) -> None:
        """Drive an output line (``enable``, ``direction``) to ``level``."""

    @abc.abstractmethod
    def write_analog(self, volts: float) -> None:
        """Put ``volts`` on the analog output (``actuator.kind = "analog"``)."""

    @abc.abstractmethod
    def write_pwm(self, duty: float) -> None:
        """Set the PWM duty, 0 to 1 (``actuator.kind = "pwm"``)."""


def unwrap(previous_count: int, previous_word: int, word: int, bits: int) -> int:
    """The count after a decoder's ``bits``-bit ``word`` follows ``previous_word``: the
    shortest way round (a decoder must not move by half its range between two reads)."""
    span = 1 << bits
    step = (word - previous_word + span // 2) % span - span // 2
    return previous_count + step


class DaqRig(Rig):
    """A :class:`~cartpole.hil.rig.Rig` from a rig file and a card's :class:`DaqIO`.

    Parameters
    ----------
    rig_file : cartpole.hil.rigfile.RigFile
    io : DaqIO
    clock : object with ``now()``
        The run's clock: a sample's time is when it was read.
    """

    def __init__(self, rig_file: RigFile, io: DaqIO, clock):
        self.rig_file = rig_file
        self.params = rig_file.params
        self.io = io
        self.clock = clock
        self.encoders = Encoders(self.params)
        self._zero = zero_code(self.params)
        self._armed = False
        self._opened = False
        self._words = None            # the decoders' last words: (pole, cart)
        self._counts = [0, 0]         # unwrapped raw counts
        self._home = (0, 0)

    # -- the channel values, direction and homing applied --------------------------------
    def _raw_counts(self):
        got = self.io.read_counters()
        if got is None:
            return None
        pole_raw, cart_raw = got
        encs = (self.rig_file.pole_encoder, self.rig_file.cart_encoder)
        words = (pole_raw, cart_raw)
        for i, (enc, word) in enumerate(zip(encs, words)):
            if enc.kind == "decoder":
                if self._words is None:
                    self._counts[i] = word
                else:
                    self._counts[i] = unwrap(self._counts[i], self._words[i], word,
                                             len(enc.lines))
            else:
                self._counts[i] = word
        self._words = words
        return self._counts[0], self._counts[1]

    def _lines_on(self) -> dict:
        levels = self.io.read_lines()
        out = {}
        for role in ("limit_left", "limit_right", "estop"):
            line = getattr(self.rig_file, role)
            out[role] = line is not None and line.is_on(levels[role])
        return out

    def _set(self, role: str, on: bool) -> None:
        line = self.rig_file.lines.get(role)
        if line is not None:
            self.io.write_line(role, line.level(on))

    # -- Rig -------------------------------------------------------------------------------
    def open(self):
        self.io.open(self.rig_file)
        self._opened = True
        self.zero_output()
        self._set("enable", False)

    def close(self):
        if self._opened:
            self._opened = False
            self.io.close()

    def home(self):
        counts = self._raw_counts()
        if counts is None:
            raise RunError("cannot home: the card brought no sample (is its sample clock "
                           "running?)")
        self._home = counts

    def arm(self):
        if self._lines_on()["estop"]:
            raise RunError("cannot arm: the emergency stop is pressed "
                           f"({self.rig_file.estop.line}, active {self.rig_file.estop.active})")
        self.zero_output()
        self._set("enable", True)
        self._armed = True

    def disarm(self):
        self._armed = False
        self._set("enable", False)

    def read(self):
        counts = self._raw_counts()
        if counts is None:
            return None
        pole_raw, cart_raw = counts
        encs = (self.rig_file.pole_encoder, self.rig_file.cart_encoder)
        pole = encs[0].direction * (pole_raw - self._home[0])
        cart = encs[1].direction * (cart_raw - self._home[1])
        on = self._lines_on()
        theta, x = self.encoders.si(pole, cart)
        # A card's sample clock latched the counters at its tick; otherwise: read now.
        t = getattr(self.clock, "tick", None)
        return RigSample(self.clock.now() if t is None else t, pole, cart, theta, x,
                         on["limit_left"],
                         on["limit_right"], on["estop"], self._armed)

    def write_code(self, code: int):
        self._put(dac_volts(int(code), self.params))

    def _put(self, volts: float):
        act = self.rig_file.actuator
        if act.kind == "analog":
            self.io.write_analog(volts)
        else:
            # Direction first: a duty never drives the wrong way for a moment.
            self._set("direction", volts >= 0.0)
            self.io.write_pwm(min(1.0, abs(volts) / act.volts))

    def zero_output(self):
        try:
            if self._opened:
                self._put(self.rig_file.actuator.safe_volts)
        except Exception:
            pass           # never raising (Rig.zero_output); the enable line and the node's
            # own watchdog stay the second line of defence
