"""A simulated NI card with the ``nidaqmx`` API's shape, driven by the rig physics.

``SimulatedCard(rig_file, clock).Task`` stands in for ``nidaqmx.Task`` (the tests monkeypatch
it), so :mod:`cartpole.hil.rigs.nidaqmx` runs its own code: its tasks, channels, timing, reads
and writes, and its waits for the sample clock. The card knows only what a bench knows: the
rig physics (``plant.rig.RigPhysics``) and how the rig file says it is wired (the encoders'
resolution and direction, the lines' active levels). A wait for the next sample clock of the
hardware-timed analog output advances the test's VirtualClock and the physics by one period:
the card's sample clock paces the run in virtual time.

The bench, for the tests to play with: ``placed`` (the operator lets go of the pole there when
the amplifier is enabled), ``estop_at`` [s], ``late_ticks`` (ticks the software is too slow
for: the wait comes a tick late and says so), ``silent_from`` (the tick from which the sample
clock stops: waits time out), ``hand`` (called with the physics at every tick: moves the
pole and the cart as a hand would).
"""
from __future__ import annotations

import math

from nidaqmx.constants import AcquisitionType, LineGrouping
from nidaqmx.errors import DaqError

from plant.rig import Encoders, RigPhysics

TIMED_OUT = -200474
NO_SUCH_CHANNEL = -200170
RESERVED = -50103
BAD_AO_DATA = -200561


class _Collection:
    """``task.xx_channels``: the add_* calls a task gets, recorded."""

    def __init__(self, task, kind):
        self.task, self.kind = task, kind

    def _add(self, physical, **config):
        self.task.card.reserve(physical, self.task)
        self.task.channels.append((self.kind, physical, config))

    def add_ci_ang_encoder_chan(self, counter, name_to_assign_to_channel="", **config):
        self._add(counter, encoder="angular", **config)

    def add_ci_lin_encoder_chan(self, counter, name_to_assign_to_channel="", **config):
        self._add(counter, encoder="linear", **config)

    def add_ao_voltage_chan(self, physical_channel, name_to_assign_to_channel="",
                            min_val=-10.0, max_val=10.0, **config):
        self._add(physical_channel, min_val=min_val, max_val=max_val, **config)

    def add_di_chan(self, lines, name_to_assign_to_lines="",
                    line_grouping=LineGrouping.CHAN_FOR_ALL_LINES):
        self._add(lines, line_grouping=line_grouping)

    add_do_chan = add_di_chan


class _Timing:
    def __init__(self, task):
        self.task = task
        self.config = None

    def cfg_samp_clk_timing(self, rate, source="", active_edge=None,
                            sample_mode=AcquisitionType.FINITE, samps_per_chan=1000):
        self.config = {"rate": rate, "source": source, "sample_mode": sample_mode}


class FakeTask:
    """One ``nidaqmx.Task`` on the simulated card."""

    def __init__(self, card, name=""):
        self.card, self.name = card, name
        self.channels = []
        self.started = self.closed = False
        self.ci_channels = _Collection(self, "ci")
        self.ao_channels = _Collection(self, "ao")
        self.di_channels = _Collection(self, "di")
        self.do_channels = _Collection(self, "do")
        self.timing = _Timing(self)
        card.tasks.append(self)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def hw_timed(self):
        c = self.timing.config
        return c is not None and c["sample_mode"] == AcquisitionType.HW_TIMED_SINGLE_POINT

    def start(self):
        self.card.check_alive()
        self.started = True
        if self.channels and self.channels[0][0] == "ci":
            self.card.start_counter(self)
        if self.hw_timed and self.channels[0][0] == "ao":
            self.card.start_clock(self)

    def stop(self):
        self.started = False

    def close(self):
        if not self.closed:
            self.closed = True
            self.started = False
            self.card.release(self)

    def read(self, number_of_samples_per_channel=None, timeout=10.0):
        self.card.check_alive()
        kind = self.channels[0][0]
        if kind == "ci":
            return float(self.card.counts[self.channels[0][1]])
        if kind == "di":
            levels = [self.card.level(physical) for _, physical, _ in self.channels]
            return levels[0] if len(levels) == 1 else levels
        raise AssertionError(f"read on a {kind} task")

    def write(self, data, auto_start=None, timeout=10.0):
        self.card.check_alive()
        kind, physical, config = self.channels[0]
        if kind == "ao":
            if not config["min_val"] <= data <= config["max_val"]:
                raise DaqError(f"{data} V is outside the range of {physical}", BAD_AO_DATA)
            self.card.ao_written.append(float(data))
            if self.hw_timed:
                self.card.pending = float(data)       # out at the next sample clock
            else:
                self.card.set_volts(float(data))
        elif kind == "do":
            self.card.write_line(physical, bool(data))
        else:
            raise AssertionError(f"write on a {kind} task")
        return 1

    def wait_for_next_sample_clock(self, timeout=10.0):
        return self.card.wait(self, timeout)


class SimulatedCard:
    """The bench behind an NI card, as a rig file describes it.

    Parameters
    ----------
    rig : cartpole.hil.rigfile.RigFile
        How the card is wired (channels, directions, active levels) and calibrated.
    clock : cartpole.hil.rig.VirtualClock
        Advanced by the sample clock.
    placed : tuple, optional
        Where the operator holds the pole after homing and lets go when the amplifier is
        enabled (default: it hangs).
    """

    def __init__(self, rig, clock, placed=None):
        self.rig, self.clock, self.placed = rig, clock, placed
        self.physics = RigPhysics(rig.params)
        self.encoders = Encoders(rig.params)
        self.tasks = []
        self.reserved = {}
        self.counts = {}
        self.lines_out = {}
        self.ao_written = []
        self.volts = self.pending = 0.0
        self.period = None
        self.ticks = 0
        self.t_start = None
        self.estop_at = math.inf
        self.late_ticks = set()
        self.silent_from = math.inf
        self.gone = False                # the card vanished: every call fails
        self.hand = None
        self.waits = []                  # (tick, timeout, late)

    # -- what the tests use ---------------------------------------------------------------
    def Task(self, new_task_name=""):
        self.check_alive()
        return FakeTask(self, new_task_name)

    @property
    def open_tasks(self):
        return [t for t in self.tasks if not t.closed]

    def task_of(self, physical):
        return next(t for t in self.tasks if any(c[1] == physical for c in t.channels))

    # -- the card's resources --------------------------------------------------------------
    def check_alive(self):
        if self.gone:
            raise DaqError("Device cannot be accessed.", -201003)

    def reserve(self, physical, task):
        device = self.rig.actuator.channel.split("/")[0]
        if not physical.startswith(device + "/"):
            raise DaqError(f"Physical channel {physical} does not exist.", NO_SUCH_CHANNEL)
        owner = self.reserved.get(physical)
        if owner is not None and not owner.closed:
            raise DaqError(f"{physical} is reserved by task {owner.name}.", RESERVED)
        self.reserved[physical] = task

    def release(self, task):
        for physical, owner in list(self.reserved.items()):
            if owner is task:
                del self.reserved[physical]

    def _raw(self, physical):
        """What a counter counts, the rig file's direction applied by the wiring."""
        pole, cart = self.encoders.counts(self.physics.x)
        rig = self.rig
        if physical == rig.pole_encoder.channel:
            return rig.pole_encoder.direction * pole
        if physical == rig.cart_encoder.channel:
            return rig.cart_encoder.direction * cart
        raise DaqError(f"nothing is wired to {physical}", NO_SUCH_CHANNEL)

    def start_counter(self, task):
        # A counter starts at 0 where the pole and cart are now.
        if not self.counts:
            self.encoders.home(self.physics.x)
        self.counts[task.channels[0][1]] = 0

    def start_clock(self, task):
        self.period = 1.0 / task.timing.config["rate"]
        self.t_start = self.clock.now()
        self.physics.t = self.t_start
        self.ticks = 0

    def level(self, physical):
        rig = self.rig
        left, right = self.physics.limit_switches()
        on = {"limit_left": left, "limit_right": right,
              "estop": self.clock.now() >= self.estop_at}
        for role in on:
            line = getattr(rig, role)
            if line is not None and line.line == physical:
                return line.level(on[role])
        raise DaqError(f"nothing is wired to {physical}", NO_SUCH_CHANNEL)

    def write_line(self, physical, level):
        self.lines_out[physical] = level
        enable = self.rig.actuator.enable
        if enable is not None and physical == enable.line:
            on = enable.is_on(level)
            if on and not self.physics.armed and self.placed is not None:
                self.physics.x = list(self.placed)     # the operator lets go
            self.physics.armed = on

    def set_volts(self, volts):
        self.volts = volts
        self.physics.volts = volts

    # -- the sample clock -------------------------------------------------------------------
    def _tick(self):
        self.ticks += 1
        t = self.t_start + self.ticks * self.period
        self.clock.sleep_until(t)
        self.physics.volts = self.volts
        self.physics.advance(t - self.physics.t)
        if self.hand is not None:
            self.hand(self, self.physics)
        self.set_volts(self.pending)              # the last period's write goes out now
        for physical in self.counts:
            self.counts[physical] = self._raw(physical)

    def wait(self, task, timeout):
        self.check_alive()
        assert task.hw_timed and task.started, "wait on a task without a running sample clock"
        if self.ticks + 1 >= self.silent_from:
            self.clock.sleep_until(self.clock.now() + timeout)
            self.physics.advance(self.clock.now() - self.physics.t)
            self.waits.append((self.ticks, timeout, None))
            raise DaqError("Wait for next sample clock timed out.", TIMED_OUT)
        late = self.ticks + 1 in self.late_ticks
        if late:
            self._tick()                          # the software missed this one
        self._tick()
        self.waits.append((self.ticks, timeout, late))
        return late
