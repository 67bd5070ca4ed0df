"""The Rig interface, SI units, angle 0 upright, and the clocks that pace a run.

A backend is one module ``cartpole.hil.rigs.<scheme>`` defining
``open_rig(url, **options) -> Rig``; ``open_rig("udp://127.0.0.1:9000")`` imports
``cartpole.hil.rigs.udp``. A real card's driver is one new file there.
"""
from __future__ import annotations

import abc
import contextlib
import importlib
import math
import os
import time
from dataclasses import dataclass

from plant.rig import RigParams, dac_code, dac_volts, zero_code
from cartpole.errors import InvalidValueError, StartupError


@dataclass(frozen=True)
class RigSample:
    """One sample of the rig.

    Attributes
    ----------
    t : float
        Sampling instant on the run's clock [s].
    pole_counts, cart_counts : int
        Raw encoder counts since :meth:`Rig.home`.
    theta : float
        Pole angle from upright [rad], in (-pi, pi].
    x : float
        Cart position from the homing point [m].
    limit_left, limit_right, estop, armed : bool
        Limit switches, the emergency stop, the amplifier enable.
    """

    t: float
    pole_counts: int
    cart_counts: int
    theta: float
    x: float
    limit_left: bool
    limit_right: bool
    estop: bool
    armed: bool


__all__ = ["RigSample", "Rig", "open_rig", "started", "check_rig", "RealClock", "VirtualClock",
           "SampleClock", "rig_file_path", "scheduling", "PRIORITIES", "RT_PRIORITY"]


class Rig(abc.ABC):
    """A cart-pole rig behind a DAQ: encoders in, one DAC channel out.

    Use as a context manager: ``__enter__`` opens, ``__exit__`` zeroes the
    output, disarms and closes, whatever happened.

    Attributes
    ----------
    params : plant.rig.RigParams
        Calibration: encoder resolutions, DAC, motor (force per volt, back-EMF).
    write_delay_samples : int
        Periods between :meth:`write` and the force's reaching the cart, as the master
        knows it: 0 for a card (its DAC acts at once), 1 where a code reaches the DAC at
        the next sample (the sim rig, the UDP node).
    """

    params: RigParams = RigParams()
    write_delay_samples: int = 0
    _latched = False                  # class defaults: a backend need not call __init__
    _writing = False

    @property
    def latched(self) -> bool:
        """True once :meth:`latch_zero` was called: every write puts out zero."""
        return self._latched

    def latch_zero(self) -> None:
        """Zero the output for good: from now on :meth:`write` puts out the zero code,
        whatever force it is asked for. Never raises: for a signal handler.

        A handler runs between two bytecodes of the loop, possibly inside :meth:`write`,
        after its code was chosen: then that write zeroes the output as it ends (its code
        may have left already), so after the first zero nothing else leaves.
        """
        self._latched = True
        if not self._writing:
            self.zero_output()

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        # Best effort, never raising: the reason the run stopped must survive,
        # and a DAQ node disarms by itself when its commands stop.
        self.zero_output()
        try:
            self.disarm()
        except Exception:
            pass
        finally:
            self.close()

    @abc.abstractmethod
    def open(self) -> None: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    @abc.abstractmethod
    def arm(self) -> None:
        """Enable the amplifier (after :meth:`home` and a zero output)."""

    @abc.abstractmethod
    def disarm(self) -> None:
        """Disable the amplifier."""

    @abc.abstractmethod
    def home(self) -> None:
        """Zero both encoder counters (the pole hanging at rest, the cart where it is)."""

    @abc.abstractmethod
    def read(self) -> RigSample | None:
        """The next fresh sample, or None when none came in time."""

    @abc.abstractmethod
    def write_code(self, code: int) -> None:
        """Send a raw DAC code."""

    @abc.abstractmethod
    def zero_output(self) -> None:
        """Put the DAC at 0 V. Idempotent, never raises: safe from exception and
        signal handlers and from ``atexit``."""

    def write(self, force: float) -> float:
        """Command a force [N]; returns the force actually applied at standstill
        after conversion to volts, 12-bit quantization and saturation (zero once
        :meth:`latch_zero` was called)."""
        p = self.params
        if not math.isfinite(force):
            self.zero_output()
            raise InvalidValueError(f"force={force!r} is not allowed: it must be a finite number")
        # The order matters against latch_zero() in a signal handler (its docstring).
        self._writing = True
        try:
            latched = self._latched
            code = zero_code(p) if latched else dac_code(
                force / (p.motor.force_per_volt * p.motor.amp_gain), p)
            self.write_code(code)
        finally:
            self._writing = False
        if self._latched and not latched:    # latched while this write was under way
            self.zero_output()
        return self.applied_force(code)

    def applied_force(self, code: int) -> float:
        p = self.params
        return dac_volts(code, p) * p.motor.force_per_volt * p.motor.amp_gain


RIG_FORMS = "sim, sim:RIGFILE, udp://HOST:PORT or a card's SCHEME:RIGFILE"


def _schemes() -> str:
    """The backends there are: the modules of ``cartpole.hil.rigs``."""
    import pkgutil

    from cartpole.hil import rigs

    return ", ".join(sorted(m.name for m in pkgutil.iter_modules(rigs.__path__)))


def _backend(url: str):
    """The backend module of ``url``; raises ValueError naming what is allowed."""
    if not isinstance(url, str):
        raise InvalidValueError(f"rig={url!r} is not allowed: use {RIG_FORMS}")
    scheme = url.split(":", 1)[0]
    if not scheme.isidentifier():
        raise InvalidValueError(f"rig={url!r} is not allowed: use {RIG_FORMS}")
    try:
        return importlib.import_module(f"cartpole.hil.rigs.{scheme}")
    except ModuleNotFoundError as exc:
        if exc.name != f"cartpole.hil.rigs.{scheme}":
            raise                        # the backend is there; something it imports is not
        raise InvalidValueError(f"rig={url!r} is not allowed: no backend {scheme!r} "
                                f"(cartpole/hil/rigs/{scheme}.py); the backends are "
                                f"{_schemes()}") from None


def check_rig(url: str) -> None:
    """Raise ValueError unless ``url`` names a backend that accepts it (opens nothing).

    A backend may define ``check_url(url)``; without one, only its scheme is checked.
    """
    check = getattr(_backend(url), "check_url", None)
    if check is not None:
        check(url)


def rig_file_path(url: str, rig_file: str | None = None) -> str | None:
    """The rig file a rig's calibration comes from: ``RIGFILE`` of ``SCHEME:RIGFILE``
    (``sim:``, ``nidaqmx:``, ``comedi:``), ``rig_file`` for a ``udp://`` rig (the file its
    node was started with), None for plain ``sim`` (the built-in calibrated IP02)."""
    if not isinstance(url, str) or url.startswith("udp:"):
        return rig_file
    scheme, sep, rest = url.partition(":")
    return rest if sep and rest else None


def open_rig(url: str, **options) -> Rig:
    """The rig at ``url``: ``sim`` or ``sim:...``, ``udp://HOST:PORT``, or any
    ``SCHEME:...`` with a module ``cartpole.hil.rigs.SCHEME``."""
    return _backend(url).open_rig(url, **options)


@contextlib.contextmanager
def started(url: str, rig: Rig | None = None, **options):
    """The rig at ``url`` (or ``rig``, unopened: a test's), opened for the block, zeroed,
    disarmed and closed after it, as ``with rig:``; a rig that cannot be made or opened (a
    udp node that never answers its handshake, a missing card) raises
    :class:`~cartpole.errors.StartupError` before the block: a start-up failure, with
    nothing written yet."""
    try:
        rig = rig if rig is not None else open_rig(url, **options)
        rig.open()
    except Exception as exc:             # a card's driver raises its own kinds
        raise StartupError(f"the rig {url} did not start: {' '.join(str(exc).split())}; "
                           "nothing was written") from None
    try:
        yield rig
    finally:
        rig.__exit__(None, None, None)


PRIORITIES = ("realtime", "normal")
RT_PRIORITY = 10          # SCHED_FIFO level: above every normal process, low among real-time ones


@contextlib.contextmanager
def scheduling(priority: str = "realtime"):
    """Run the block at real-time priority when asked and the OS permits it.

    ``"realtime"``: this thread under ``SCHED_FIFO`` at :data:`RT_PRIORITY`
    (Linux; needs CAP_SYS_NICE or an rtprio limit), the old policy restored on
    exit; refused, it runs as it was. ``"normal"``: unchanged. Yields what the
    block runs at, e.g. ``"SCHED_FIFO 10"`` or ``"normal (SCHED_FIFO refused: ...)"``.

    Why: with other busy processes on the cores, a normal process waits for
    the CPU now and then for tens of milliseconds (measured here with two
    CPU-bound processes beside a bare 1 kHz loop: 25 % of the periods missed, max
    181 ms); under SCHED_FIFO the same loop missed 2 of 10 000 (max 2.2 ms).
    The loop sleeps most of every period, and Linux keeps 5 % of the CPU for
    normal processes (``sched_rt_runtime_us``), so a runaway loop cannot lock
    the machine.
    """
    if priority not in PRIORITIES:
        raise InvalidValueError(f"priority={priority!r} is not allowed: choose realtime or normal")
    got = "normal"
    old = None
    if priority == "realtime":
        if not hasattr(os, "sched_setscheduler"):
            got = "normal (no SCHED_FIFO on this system)"
        else:
            try:
                old = (os.sched_getscheduler(0), os.sched_getparam(0))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))
                got = f"SCHED_FIFO {RT_PRIORITY}"
            except OSError as exc:
                old = None
                got = f"normal (SCHED_FIFO refused: {exc.strerror or exc})"
    try:
        yield got
    finally:
        if old is not None:
            try:
                os.sched_setscheduler(0, *old)
            except OSError:
                pass


class RealClock:
    """Monotonic wall time; waits by sleeping to ``spin`` before the deadline, then spinning."""

    virtual = False

    def __init__(self, spin: float = 150e-6):
        self.spin = spin
        self._t0 = time.perf_counter()

    def now(self) -> float:
        return time.perf_counter() - self._t0

    def sleep_until(self, t: float) -> None:
        while True:
            left = t - self.now()
            if left <= 0.0:
                return
            if left > self.spin:
                time.sleep(left - self.spin)


class VirtualClock:
    """Simulated time: waiting jumps to the deadline; work takes no time."""

    virtual = True

    def __init__(self):
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        if t > self.t:
            self.t = t


class SampleClock:
    """The run's clock when a card's sample clock paces the loop (hardware-timed single point).

    Time is the ``base`` clock's (:class:`RealClock` on a bench; a :class:`VirtualClock` that a
    simulated card advances in tests). The loop's periods are the card's ticks:
    :class:`cartpole.hil.loop.Pacer` calls :meth:`next_tick` instead of sleeping to a
    deadline, and a tick the card reports missed is an overrun with the loop's counters and
    stops.

    Parameters
    ----------
    base : RealClock or VirtualClock
    period : float
        The sample clock's period [s].
    wait : callable
        ``wait() -> bool or None``: blocks until the card's next sample clock; True when it
        came late (one or more ticks were missed since the last wait), False on time, None
        when it did not come within the backend's timeout (the card stopped answering: the
        backend's next read brings no sample, and the loop's silence bound stops the run).

    Attributes
    ----------
    tick : float or None
        When the last wait returned, on the base clock [s].
    silent : bool
        The last wait timed out.
    """

    paced = True

    def __init__(self, base, period: float, wait):
        if isinstance(period, bool) or not isinstance(period, (int, float)) or not (
                math.isfinite(period) and period > 0):
            raise InvalidValueError(f"period={period!r} is not allowed: a finite number of "
                                    "seconds > 0")
        self.base = base
        self.virtual = base.virtual
        self.period = float(period)
        self._wait = wait
        self.tick = None
        self.silent = False

    def now(self) -> float:
        return self.base.now()

    def next_tick(self) -> int:
        """Wait for the card's next sample clock; the ticks missed before it (0: on time).

        A late tick's count comes from the base clock (the card only says *late*): the
        time since the last tick in whole periods, less the one waited for, at least 1.
        """
        late = self._wait()
        t = self.base.now()
        self.silent = late is None
        missed = 0
        if late:
            missed = 1 if self.tick is None else max(
                1, int(round((t - self.tick) / self.period)) - 1)
        self.tick = t
        return missed

    def sleep_until(self, t: float) -> None:
        """Wait for sample clocks until ``t`` (outside the paced loop: arming, a check)."""
        while self.base.now() < t:
            self.next_tick()
