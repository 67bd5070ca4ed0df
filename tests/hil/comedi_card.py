"""The simulated Comedi card of the tests: tests/hil/comedi_sim/comedi_sim.c, built with gcc
and loaded through ctypes, its channels played by the rig physics (plant.rig.RigPhysics and
Encoders) through the callback table the C library calls.

The backend (cartpole.hil.rigs.comedi) loads the same shared library by its path, so its
real ctypes path runs. Faults and the operator's hand act on :class:`SimCard`.
"""
from __future__ import annotations

import ctypes
import errno
import math
import shutil
import subprocess
from pathlib import Path

from plant.rig import Encoders, RigPhysics

from cartpole.hil.rigs.comedi import (SUBD_AO, SUBD_COUNTER, SUBD_DIO, SUBD_PWM,
                                      I8254_MODE1, I8254_MODE2, INSN_CONFIG_PWM_SET_PERIOD,
                                      INSN_CONFIG_SET_COUNTER_MODE, parse_channel)

SOURCE = Path(__file__).parent / "comedi_sim" / "comedi_sim.c"

lsampl_t = ctypes.c_uint
_U = ctypes.c_uint
OPEN = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_char_p)
DATA_READ = ctypes.CFUNCTYPE(ctypes.c_int, _U, _U, ctypes.POINTER(lsampl_t))
DATA_WRITE = ctypes.CFUNCTYPE(ctypes.c_int, _U, _U, lsampl_t)
DIO_READ = ctypes.CFUNCTYPE(ctypes.c_int, _U, _U, ctypes.POINTER(_U))
DIO_WRITE = ctypes.CFUNCTYPE(ctypes.c_int, _U, _U, _U)
INSN_CONFIG = ctypes.CFUNCTYPE(ctypes.c_int, _U, _U, _U, ctypes.POINTER(lsampl_t))


class Callbacks(ctypes.Structure):
    _fields_ = [("open", OPEN), ("data_read", DATA_READ), ("data_write", DATA_WRITE),
                ("dio_read", DIO_READ), ("dio_write", DIO_WRITE),
                ("insn_config", INSN_CONFIG)]


def build(out_dir: Path) -> Path:
    """Compile the simulated libcomedi into ``out_dir``; its path."""
    cc = shutil.which("gcc") or shutil.which("cc")
    assert cc, "the comedi tests need gcc (listed in the quick start's requirements)"
    out = out_dir / "libcomedi_sim.so"
    subprocess.run([cc, "-shared", "-fPIC", "-O1", "-Wall", "-Werror", "-o", str(out),
                    str(SOURCE), "-lm"], check=True)
    return out


# Card layouts: subdevice: (type, channels, maxdata, range, directions by port)
PCI1751_PWM = {0: (SUBD_DIO, 24, 1, (0.0, 5.0), True), 1: (SUBD_DIO, 24, 1, (0.0, 5.0), True),
               2: (SUBD_COUNTER, 3, 0xFFFF, (0.0, 0.0), False),
               3: (SUBD_PWM, 1, 4095, (0.0, 0.0), False)}
COUNTERS_AO = {0: (SUBD_AO, 2, 0xFFFF, (-10.0, 10.0), False),
               1: (SUBD_COUNTER, 2, 0xFFFFFFFF, (0.0, 0.0), False),
               2: (SUBD_DIO, 8, 1, (0.0, 5.0), False)}


class SimCard:
    """One simulated card: the library's layout and callbacks, and the rig behind it.

    Parameters
    ----------
    lib_path : Path
        The built simulated libcomedi.
    rig_file : cartpole.hil.rigfile.RigFile
        How the bench is wired (the same file the backend reads).
    clock : VirtualClock or RealClock
    layout : dict
        Subdevices (:data:`PCI1751_PWM`, :data:`COUNTERS_AO`).
    physics_params : plant.rig.RigParams, optional
        The rig as it is (default: the file's).
    placed : tuple, optional
        Where the operator holds the pole and cart when the amplifier is enabled.
    pole_sign, cart_sign, motor_sign : int
        -1: that encoder counts the other way, the motor is wired reversed.
    """

    def __init__(self, lib_path, rig_file, clock, layout=PCI1751_PWM, physics_params=None,
                 placed=None, pole_sign=1, cart_sign=1, motor_sign=1):
        self.lib = ctypes.CDLL(str(lib_path))
        self.rig = rig_file
        self.clock = clock
        self.layout = layout
        self.physics = RigPhysics(physics_params or rig_file.params)
        self.encoders = Encoders(self.physics.p)
        self.placed = placed
        self.signs = (pole_sign, cart_sign)
        self.motor_sign = motor_sign
        self.latch = {}                       # (s, c): level of the output lines
        self.ao = {}                          # (s, c): code
        self.pwm_period_ns = None
        self.modes, self.loaded = {}, {}      # 8254 counters: mode, count written since
        self.duty_code = 0
        self.estop = False
        self.stuck = {}                       # role: level held whatever happens
        self.fail_at = None                   # reads fail (EIO) from then on
        self.stall_at = None                  # one read then takes stall_s
        self.stall_s = 0.0
        self.estop_at = None
        self.errors = []                      # exceptions inside the callbacks
        self.writes = []                      # ("dio"|"data", s, c, value) in order
        self.opened = 0
        self._roles = {parse_channel(line.line): role
                       for role, line in rig_file.lines.items()}
        self._install()

    # -- the C library's side ----------------------------------------------------------
    def _install(self):
        self.lib.sim_reset()
        self.lib.sim_set_subdevice.argtypes = [_U, ctypes.c_int, _U, lsampl_t, ctypes.c_double,
                                               ctypes.c_double, ctypes.c_int]
        for s, (kind, n, maxdata, (lo, hi), by_port) in self.layout.items():
            assert self.lib.sim_set_subdevice(s, kind, n, maxdata, lo, hi, by_port) == 0

        def guard(fn):
            def wrapped(*args):
                try:
                    return fn(*args)
                except Exception as exc:           # never into C: report it as EIO
                    self.errors.append(exc)
                    return -errno.EIO
            return wrapped

        self._table = Callbacks(OPEN(guard(self._open)), DATA_READ(guard(self._data_read)),
                                DATA_WRITE(guard(self._data_write)),
                                DIO_READ(guard(self._dio_read)),
                                DIO_WRITE(guard(self._dio_write)),
                                INSN_CONFIG(guard(self._insn_config)))
        self.lib.sim_set_callbacks(ctypes.byref(self._table))

    def is_open(self) -> bool:
        return bool(self.lib.sim_is_open())

    def _open(self, filename):
        if filename.decode() != self.rig.device:
            return -errno.ENOENT
        self.opened += 1
        return 0

    def _read_fault(self) -> int:
        now = self.clock.now()
        if self.fail_at is not None and now >= self.fail_at:
            return -errno.EIO
        if self.stall_at is not None and now >= self.stall_at:
            self.stall_at = None
            self.clock.t += self.stall_s           # the driver held this read
        if self.estop_at is not None and now >= self.estop_at:
            self.estop = True
        self.advance()
        return 0

    def _data_read(self, s, c, data):
        if (r := self._read_fault()) < 0:
            return r
        kind, _, maxdata, _, _ = self.layout[s]
        assert kind == SUBD_COUNTER
        which = [parse_channel(e.channel) for e in (self.rig.pole_encoder,
                                                    self.rig.cart_encoder)
                 if e.kind == "counter"].index((s, c))
        data[0] = self.counts()[which] % (maxdata + 1)
        return 0

    def _dio_read(self, s, base, bits):
        if (r := self._read_fault()) < 0:
            return r
        lines = [(c, role) for (s2, c), role in self._roles.items()
                 if s2 == s and base <= c < base + 32]
        levels = self.levels({role for _, role in lines})
        word = 0
        for c, role in lines:
            if levels[role]:
                word |= 1 << (c - base)
        bits[0] = word
        return 0

    def _dio_write(self, s, c, bit):
        self.advance()
        self.latch[(s, c)] = bool(bit)
        self.writes.append(("dio", self._roles.get((s, c)), bool(bit)))
        if self._roles.get((s, c)) == "enable" and self.enabled and self.placed is not None:
            ph = self.physics                  # the operator lets go now
            ph.x = list(self.placed)
            ph.t = max(ph.t, self.clock.now())
        return 0

    def _data_write(self, s, c, data):
        self.advance()
        kind = self.layout[s][0]
        if kind == SUBD_PWM:
            self.duty_code = data
        elif kind == SUBD_COUNTER:
            self.loaded[(s, c)] = data
        else:
            self.ao[(s, c)] = data
        self.writes.append(("data", kind, data))
        return 0

    def _insn_config(self, s, c, n, data):
        kind = self.layout[s][0]
        if kind == SUBD_PWM and data[0] == INSN_CONFIG_PWM_SET_PERIOD and n == 2:
            self.pwm_period_ns = data[1]
            return 0
        if kind == SUBD_COUNTER and data[0] == INSN_CONFIG_SET_COUNTER_MODE and n == 2 \
                and data[1] <= 11:                # comedi_8254_set_mode's check
            self.advance()
            self.modes[(s, c)] = data[1]
            self.loaded[(s, c)] = None            # a control word: unarmed until a count
            self.writes.append(("mode", (s, c), data[1]))
            return 0
        return -errno.EINVAL

    # -- the rig behind the card ---------------------------------------------------------
    def on(self, role) -> bool:
        line = self.rig.lines.get(role)
        s_c = parse_channel(line.line)
        return line.is_on(self.latch.get(s_c, False))

    @property
    def enabled(self) -> bool:
        return "enable" not in self.rig.lines or self.on("enable")

    def volts(self) -> float:
        """The amplifier input now [V], the motor's wiring applied."""
        act = self.rig.actuator
        if act.kind == "pwm":
            sign = 1.0 if self.on("direction") else -1.0
            s, c = parse_channel(act.channel)
            if self.layout[s][0] == SUBD_COUNTER:
                # the period counter's rate gates the pulse counter's one-shot
                period = parse_channel(act.pwm_period_channel)
                n = self.loaded.get(period) if self.modes.get(period) == I8254_MODE2 else None
                m = self.loaded.get((s, c)) if self.modes.get((s, c)) == I8254_MODE1 else None
                duty = min(m, n) / n if n and m else 0.0
            else:
                duty = self.duty_code / self.layout[s][2]
            v = sign * duty * act.volts
        else:
            s, c = parse_channel(act.channel)
            _, _, maxdata, (lo, hi), _ = self.layout[s]
            v = lo + (hi - lo) * self.ao.get((s, c), maxdata // 2) / maxdata
        return self.motor_sign * v

    def advance(self):
        ph = self.physics
        now = self.clock.now()
        if now > ph.t:
            ph.volts = self.volts()
            ph.armed = self.enabled
            ph.advance(now - ph.t)

    def counts(self):
        pole, cart = self.encoders.counts(self.physics.x)
        return pole * self.signs[0], cart * self.signs[1]

    def levels(self, roles=None) -> dict:
        """``{role: level}`` (True: high) of the lines ``roles`` (default all) now."""
        counts = self.counts()
        left, right = self.physics.limit_switches()
        on = {"limit_left": left, "limit_right": right, "estop": self.estop}
        out = {}
        for role, line in self.rig.lines.items():
            if roles is not None and role not in roles:
                continue
            if role in self.stuck:
                out[role] = self.stuck[role]
            elif role in on:
                out[role] = line.level(on[role])
            elif role in ("enable", "direction"):
                out[role] = self.latch.get(parse_channel(line.line), False)
            else:                                   # a decoder's bit: two's complement
                bit = int(role.split("[")[1].rstrip("]"))
                out[role] = bool(counts[0 if role[0] == "p" else 1] >> bit & 1)
        return out

    # -- the operator's hand -------------------------------------------------------------
    def move(self, dtheta=0.0, dx=0.0):
        """Turn the pole by ``dtheta`` [rad] and move the cart by ``dx`` [m], leaving both
        at rest."""
        self.advance()
        x = self.physics.x
        self.physics.x = [x[0] + dtheta, 0.0, x[2] + dx, 0.0]

    def centre(self):
        """The cart at the centre of the track, the pole hanging at rest."""
        self.advance()
        self.physics.x = [-math.pi, 0.0, 0.0, 0.0]
