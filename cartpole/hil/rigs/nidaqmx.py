"""``nidaqmx:RIGFILE``: a cart pole on a National Instruments card through NI-DAQmx.

The rig file (:mod:`cartpole.hil.rigfile`, e.g. ``examples/rigs/ni_pcie6321.toml``) names
the channels. The backend creates, through NI's Python API (``pip install
'cartpole-smc[nidaqmx]'``, which needs NI's driver, NI-DAQmx from ni.com):

- the amplifier's analog output, hardware-timed single point at the loop rate on the card's
  onboard clock: its sample clock paces the loop (:class:`cartpole.hil.rig.SampleClock`,
  DAQmx Wait For Next Sample Clock), and a tick the card reports missed is an overrun;
- one counter input task per encoder, X4 quadrature decoding, counting ticks (the rig file's
  resolution turns them into radians and metres), sampled on the analog output's sample
  clock (``/DEV/ao/SampleClock``) so both counts are latched at the same tick;
- the limit switches and the emergency stop as on-demand digital inputs, the amplifier
  enable as an on-demand digital output.

Only the channel layer is here (:class:`NidaqmxIO`); the direction, homing, active levels,
enable and the safe output are :class:`cartpole.hil.daq.DaqRig`'s, shared with every card.

Nothing here has run on an NI card: the tests drive it through a simulated device with the
``nidaqmx`` API's shape (docs/how-to/daq-cards.md).
"""
from __future__ import annotations

import ctypes
import math
import re

from cartpole.errors import InvalidValueError, RunError
from cartpole.hil.daq import DaqIO, DaqRig
from cartpole.hil.rig import RealClock, SampleClock
from cartpole.hil.rigfile import RigFile, load_rig_file

__all__ = ["NidaqmxIO", "open_rig", "check_url", "rig_file_of", "channel_problem",
           "PACKAGE_MISSING", "DRIVER_MISSING", "LATE_CODES", "TIMEOUT_CODES"]

SCHEME = "nidaqmx"
PACKAGE_MISSING = ("the nidaqmx package (NI's Python API) is not installed: pip install "
                   "'cartpole-smc[nidaqmx]', and NI-DAQmx from ni.com")
DRIVER_MISSING = ("the NI-DAQmx driver is not installed on this machine (the nidaqmx package "
                  "is, but it only talks to NI's driver): install NI-DAQmx from ni.com (on "
                  "Linux also: python -m nidaqmx installdriver), then check the bench with "
                  "cartpole rig-check --rig nidaqmx:RIGFILE")
# DAQmx Wait For Next Sample Clock: "missed one or more sample clocks" (an error unless the
# task converts late errors to warnings; then the warning's positive code), "3 or more".
LATE_CODES = (-209802, -209803, 209802)
# Operation timed out, timeout exceeded, samples not yet available (a read before its tick).
TIMEOUT_CODES = (-200474, -200221, -200284)

_DEVICE = r"[A-Za-z][A-Za-z0-9_]*"
_FORMS = {"counter": re.compile(rf"^{_DEVICE}/ctr\d+$"),
          "analog output": re.compile(rf"^{_DEVICE}/ao\d+$"),
          "digital line": re.compile(rf"^{_DEVICE}/port\d+/line\d+$")}
_EXAMPLES = {"counter": "Dev1/ctr0", "analog output": "Dev1/ao0",
             "digital line": "Dev1/port0/line3"}


def channel_problem(name: str, kind: str | None = None) -> str | None:
    """Why ``name`` is not an NI-DAQmx physical channel of ``kind`` (``counter``, ``analog
    output``, ``digital line``; None: any of them), or None when it is."""
    kinds = [kind] if kind else list(_FORMS)
    if any(_FORMS[k].match(name) for k in kinds):
        return None
    return "write " + " or ".join(f"DEVICE/{_EXAMPLES[k].split('/', 1)[1]} for "
                                  f"{'an' if k[0] in 'aeiou' else 'a'} {k} "
                                  f"(e.g. {_EXAMPLES[k]!r})" for k in kinds)


def _path(url: str) -> str:
    if not isinstance(url, str) or not url.startswith(f"{SCHEME}:") or not url[len(SCHEME) + 1:]:
        raise InvalidValueError(f"rig={url!r} is not allowed: write nidaqmx:RIGFILE, the rig "
                                "file naming the card's channels (e.g. "
                                "nidaqmx:examples/rigs/ni_pcie6321.toml)")
    return url[len(SCHEME) + 1:]


def rig_file_of(url: str) -> RigFile:
    """The rig file of ``nidaqmx:RIGFILE``, checked for this backend; raises
    InvalidValueError naming the file, the key and what is allowed (opens no channel)."""
    rig = load_rig_file(_path(url))
    src = rig.source
    for key, enc in (("pole_encoder", rig.pole_encoder), ("cart_encoder", rig.cart_encoder)):
        if enc.kind != "counter":
            raise InvalidValueError(
                f"{src}: [{key}] kind = {enc.kind!r} is not allowed with nidaqmx: an NI card "
                "decodes the encoder on a counter (kind = 'counter', channel 'Dev1/ctr0'); "
                "an external decoder's lines are read by the comedi backend")
        problem = channel_problem(enc.channel, "counter")
        if problem:
            raise InvalidValueError(f"{src}: [{key}] channel = {enc.channel!r} is not a "
                                    f"counter: {problem}")
    cpr = rig.pole_encoder.counts_per_rev
    if cpr % 4:
        raise InvalidValueError(f"{src}: [pole_encoder] counts_per_rev = {cpr} is not allowed "
                                "with X4 decoding: a multiple of 4 (4 counts per pulse)")
    act = rig.actuator
    if act.kind != "analog":
        raise InvalidValueError(f"{src}: [actuator] kind = {act.kind!r} is not allowed with "
                                "nidaqmx: it drives an analog output (kind = 'analog', "
                                "channel 'Dev1/ao0'); PWM plus direction runs on comedi")
    problem = channel_problem(act.channel, "analog output")
    if problem:
        raise InvalidValueError(f"{src}: [actuator] channel = {act.channel!r} is not an "
                                f"analog output: {problem}")
    for role, line in rig.lines.items():
        problem = channel_problem(line.line, "digital line")
        if problem:
            raise InvalidValueError(f"{src}: {role} line = {line.line!r} is not a digital "
                                    f"line: {problem}")
    devices = {name.split("/", 1)[0] for name in (rig.pole_encoder.channel,
               rig.cart_encoder.channel, act.channel, *(x.line for x in rig.lines.values()))}
    if rig.device and devices != {rig.device}:
        other = sorted(devices - {rig.device})[0]
        raise InvalidValueError(f"{src}: device = {rig.device!r}, but a channel is on "
                                f"{other!r}: every channel must be on the one card whose "
                                "sample clock paces the loop")
    if len(devices) != 1:
        raise InvalidValueError(f"{src}: the channels are on {', '.join(sorted(devices))}: "
                                "every channel must be on one card (its sample clock paces "
                                "the loop)")
    return rig


def check_url(url: str) -> None:
    """Raise ValueError unless ``url`` is ``nidaqmx:RIGFILE`` with a rig file this backend
    can drive (nothing is opened and the driver is not loaded)."""
    rig_file_of(url)


def _import():
    try:
        import nidaqmx
        import nidaqmx.constants
        import nidaqmx.errors
    except ImportError:
        raise RunError(PACKAGE_MISSING) from None
    return nidaqmx


def _wait_for_next_sample_clock(task, timeout: float) -> bool:
    """DAQmx Wait For Next Sample Clock on ``task``: True when the tick came late.

    The task's own method where the installed nidaqmx has one; nidaqmx 1.x lacks it, so
    otherwise the driver's C function through the package's own library loader. Raises
    ``nidaqmx.errors.DaqError`` as the package does (a late tick: -209802 or -209803).
    """
    method = getattr(task, "wait_for_next_sample_clock", None)
    if method is not None:
        return bool(method(timeout=timeout))
    from nidaqmx._lib import c_bool32, lib_importer

    func = lib_importer.windll.DAQmxWaitForNextSampleClock
    if func.argtypes is None:
        with func.arg_lock:
            func.argtypes = [lib_importer.task_handle, ctypes.c_double,
                             ctypes.POINTER(c_bool32)]
    late = c_bool32()
    code = func(task._handle, timeout, ctypes.byref(late))
    if code in LATE_CODES:
        return True
    task._interpreter.check_for_error(code)
    return bool(late.value)


class NidaqmxIO(DaqIO):
    """The card's channels through NI-DAQmx, as the rig file names them.

    Parameters
    ----------
    rate : float
        The loop rate [Hz]: the analog output's sample clock.
    timeout : float
        How long a counter read waits for its sample [s].
    wait_timeout : float
        How long a wait for the next sample clock waits [s] before the period counts as
        silent (the card stopped answering).

    Attributes
    ----------
    silent : bool
        The last wait for the sample clock timed out: no fresh counts this period.
    """

    def __init__(self, rate: float, timeout: float, wait_timeout: float):
        self.rate = rate
        self.timeout = timeout
        self.wait_timeout = wait_timeout
        self.silent = False
        self._tasks = []
        self._ao = self._di = self._do = None
        self._ci = ()
        self._di_roles = self._do_roles = ()
        self.rig = None

    # -- setting up ------------------------------------------------------------------------
    def _task(self, nidaqmx, name):
        try:
            task = nidaqmx.Task(f"cartpole {name}")
        except (nidaqmx.errors.DaqNotFoundError, nidaqmx.errors.DaqNotSupportedError):
            raise RunError(DRIVER_MISSING) from None
        self._tasks.append(task)
        return task

    def open(self, rig: RigFile) -> None:
        nidaqmx = _import()
        c = nidaqmx.constants
        self.rig = rig
        act = rig.actuator
        device = act.channel.split("/", 1)[0]
        try:
            pole, cart = rig.pole_encoder, rig.cart_encoder
            ci_pole = self._task(nidaqmx, "pole encoder")
            ci_pole.ci_channels.add_ci_ang_encoder_chan(
                pole.channel, decoding_type=c.EncoderType.X_4, units=c.AngleUnits.TICKS,
                pulses_per_rev=pole.counts_per_rev // 4)
            ci_cart = self._task(nidaqmx, "cart encoder")
            ci_cart.ci_channels.add_ci_lin_encoder_chan(
                cart.channel, decoding_type=c.EncoderType.X_4, units=c.LengthUnits.TICKS,
                dist_per_pulse=4 * cart.m_per_count)
            self._ci = (ci_pole, ci_cart)
            ao = self._ao = self._task(nidaqmx, "actuator")
            ao.ao_channels.add_ao_voltage_chan(act.channel, min_val=-act.volts,
                                               max_val=act.volts)
            ao.timing.cfg_samp_clk_timing(self.rate,
                                          sample_mode=c.AcquisitionType.HW_TIMED_SINGLE_POINT)
            for ci in self._ci:
                # Latched on the output's sample clock: both counts of one tick.
                ci.timing.cfg_samp_clk_timing(
                    self.rate, source=f"/{device}/ao/SampleClock",
                    sample_mode=c.AcquisitionType.HW_TIMED_SINGLE_POINT)
            inputs = [(r, getattr(rig, r)) for r in ("limit_left", "limit_right", "estop")
                      if getattr(rig, r) is not None]
            if inputs:
                self._di = self._task(nidaqmx, "switches")
                for _, line in inputs:
                    self._di.di_channels.add_di_chan(
                        line.line, line_grouping=c.LineGrouping.CHAN_PER_LINE)
                self._di_roles = tuple(r for r, _ in inputs)
            if act.enable is not None:
                self._do = self._task(nidaqmx, "enable")
                self._do.do_channels.add_do_chan(act.enable.line,
                                                 line_grouping=c.LineGrouping.CHAN_PER_LINE)
                self._do_roles = ("enable",)
            # The counters first: they must see the output's first tick.
            for ci in self._ci:
                ci.start()
            for task in (self._di, self._do):
                if task is not None:
                    task.start()
            ao.start()
            ao.write(act.safe_volts)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        tasks, self._tasks = self._tasks, []
        for task in reversed(tasks):
            try:
                task.close()
            except Exception:
                pass
        had_output, self._ao = self._ao is not None, None
        self._di = self._do = None
        self._ci, self._di_roles, self._do_roles = (), (), ()
        if had_output:
            self._leave_safe()

    def _leave_safe(self):
        """A stopped output keeps its last value: put the safe one on it, on demand."""
        try:
            import nidaqmx

            act = self.rig.actuator
            with nidaqmx.Task("cartpole safe output") as task:
                task.ao_channels.add_ao_voltage_chan(act.channel, min_val=-act.volts,
                                                     max_val=act.volts)
                task.write(act.safe_volts)
        except Exception:
            pass              # the enable line is off already (DaqRig.disarm)

    # -- the sample clock ------------------------------------------------------------------
    def wait(self) -> bool | None:
        """Wait for the card's next sample clock (:class:`~cartpole.hil.rig.SampleClock`):
        True late, False on time, None when it did not come within ``wait_timeout``."""
        import nidaqmx.errors

        try:
            late = _wait_for_next_sample_clock(self._ao, self.wait_timeout)
        except nidaqmx.errors.DaqError as exc:
            if exc.error_code in LATE_CODES:
                late = True
            elif exc.error_code in TIMEOUT_CODES:
                self.silent = True
                return None
            else:
                raise
        self.silent = False
        return late

    # -- DaqIO -----------------------------------------------------------------------------
    def read_counters(self):
        if self.silent:
            return None
        import nidaqmx.errors

        try:
            pole, cart = (ci.read(timeout=self.timeout) for ci in self._ci)
        except nidaqmx.errors.DaqError as exc:
            if exc.error_code in TIMEOUT_CODES:
                return None
            raise
        return int(round(pole)), int(round(cart))

    def read_lines(self) -> dict:
        if self._di is None:
            return {}
        levels = self._di.read()
        if not isinstance(levels, (list, tuple)):
            levels = [levels]               # one line: a bool, not a list
        return {role: bool(v) for role, v in zip(self._di_roles, levels)}

    def write_line(self, role: str, level: bool) -> None:
        if role in self._do_roles and self._do is not None:
            self._do.write(bool(level))

    def write_analog(self, volts: float) -> None:
        self._ao.write(float(volts))

    def write_pwm(self, duty: float) -> None:
        raise RunError("the nidaqmx backend drives an analog output, not PWM")


def open_rig(url: str, clock=None, period: float | None = None, timeout: float | None = None,
             **options) -> DaqRig:
    """The rig of ``nidaqmx:RIGFILE``, paced by the card's sample clock at ``1/period``.

    Parameters
    ----------
    url : str
    clock : RealClock or VirtualClock, optional
        The time base (default: a RealClock); the rig's ``clock`` is a
        :class:`~cartpole.hil.rig.SampleClock` over it, which the master's loop follows.
    period : float
        The loop's period [s] (the master passes ``1/rate``).
    timeout : float, optional
        How long a counter read waits [s] (default 0.8 period).
    """
    rig = rig_file_of(url)
    if isinstance(period, bool) or not isinstance(period, (int, float)) or not (
            math.isfinite(period) and period > 0):
        raise InvalidValueError(f"period={period!r} is not allowed: rig={url!r} needs the "
                                "loop's period [s] (> 0): the card's sample clock runs at the "
                                "loop rate")
    io = NidaqmxIO(1.0 / period, 0.8 * period if timeout is None else timeout,
                   wait_timeout=2.0 * period)
    return DaqRig(rig, io, SampleClock(clock or RealClock(), period, io.wait))
