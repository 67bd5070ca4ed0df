"""The HIL loop of ``cartpole hil``, cut into its jobs, each a small class of its own.

Every period: wait for the deadline (:class:`Pacer`); read the rig; check safety
(:class:`Safety`); estimate the velocities from the encoder counts
(:class:`Estimator`); the force from the swing-up law or the controller FMU
(:class:`Control`); write it (plus the master's :class:`Compensation` of the motor's
back-EMF and the cart's friction) to the rig; stream one log line (:class:`LogWriter`,
whose file is written by a thread of its own); keep the statistics (:class:`Stats`).
:func:`run_loop` puts them together. None of them allocates reference cycles per period: with the
collector off, memory stays flat.

The timing bounds (:class:`TimingBounds`) are stated in time and derived from the
rig's dynamics: :func:`pole_time_constant` is how fast an uncorrected error of the
upright pole grows (``e^(t/tau)``), and each bound is a share of it.
"""
from __future__ import annotations

import collections
import csv
import math
import os
import queue
import threading
import time
import types
from dataclasses import asdict, dataclass

import numpy as np

from controller.estimators import ForceModelKalman, estimator_pair
from controller.swingup import EnergyTarget, swing_up_force
from plant import interface
from plant.model import drift_and_gain

from cartpole.errors import CartpoleError
from cartpole.results.columns import Column, Table, meaning, unit

__all__ = ["SafeStop", "LOG_FIELDS", "HIL_LOG", "HIST_BINS_US", "LatenessHistogram", "Safety",
           "Estimator", "COULOMB_BAND", "Compensation", "Control", "LogWriter", "Progress",
           "Stats", "Pacer", "run_loop",
           "resident_mb", "pole_time_constant", "TimingBounds", "timing_bounds",
           "SILENCE_SHARE", "LATENESS_SHARE", "LATE_RUN_SHARE", "HAND_OVER_S"]

# The estimated state and the force under their interface names (plant.interface).
LOG_FIELDS = ("k", "t", "t_sample", "lateness_us", "read_us", "compute_us", "write_us", "mode",
              *interface.names("plant", "output"), *interface.names("plant", "input"),
              "u_applied", "pole_counts", "cart_counts", "flags")

_LOG_COLUMNS = {
    "k": ("1", "period index"),
    "t": ("s", "the period's deadline on the loop's clock"),
    "t_sample": ("s", "the rig's sampling instant"),
    "lateness_us": ("us", "how late the period started after its deadline"),
    "read_us": ("us", "time to read the rig"),
    "compute_us": ("us", "time to compute the force (FMU step or swing-up law)"),
    "write_us": ("us", "time to write the force"),
    "mode": ("", "swingup or balance (the FMU's law)"),
    # the state and the force: their units from the interface, what the log adds to them
    **{name: (unit(name), f"estimated {meaning(name)}{note}") for name, note in (
        ("theta", ""), ("omega", " (filtered difference)"), ("x", ""),
        ("v", " (filtered difference)"))},
    "u": (unit("u"), "force asked by the law"),
    "u_applied": (unit("u"), "force applied after the DAC's quantization and saturation"),
    "pole_counts": ("1", "pole encoder counts"),
    "cart_counts": ("1", "cart encoder counts"),
    "flags": ("", "bits: 1 left limit, 2 right limit, 4 e-stop, 8 armed"),
}
HIL_LOG = Table(
    "hil_log", "HIL log, one row per control period",
    "`cartpole hil --log FILE`; `cartpole reproduce`: `results/runs/rig-catch_METHOD_"
    "TSms.csv`",
    tuple(Column(n, *_LOG_COLUMNS[n]) for n in LOG_FIELDS),
    "The last line is `#,stop: REASON`: read with `comment=\"#\"` (pandas) or "
    "`comments=\"#\"` (numpy, the default); `csv.DictReader` returns it as a row whose "
    "`k` is `#`. A gain tuned from the live view (`cartpole hil --live`) is a line "
    "`#,tune,K,T,NAME,OLD,NEW` before the row of period `K` (`T`: its `t`); one the "
    "controller FMU refused, `#,tune refused,K,T,NAME,OLD,REQUESTED,MESSAGE`.")
HIST_BINS_US = 20000          # lateness histogram: 1 us bins up to 20 ms, then overflow


# The timing bounds as shares of the pole's time constant tau (docs/explanation/
# safety.md): an error left uncorrected for t grows by e^(t/tau).
SILENCE_SHARE = 0.1      # no fresh sample for tau/10: a blind error grows by at most 10.5 %
LATENESS_SHARE = 0.25    # tau/4 lost beyond the schedule in total over any window of tau
LATE_RUN_SHARE = 0.1     # overruns in a row for tau/10 of periods
HAND_OVER_S = 0.02       # the loop hands its log lines to the writer thread this often


def pole_time_constant(cart_pole) -> float:
    """The pole's time constant [s]: ``1 / lambda``, ``lambda`` the unstable eigenvalue
    of eq. (29) linearized at upright, at rest, with no force and no friction.

    Friction only slows the fall (the IP02 rig with its cart and pivot friction:
    0.205 s against 0.196 s), so the frictionless figure is the conservative one.

    Parameters
    ----------
    cart_pole : plant.model.CartPoleParams
        The rig's pole and cart (``RigParams().cart_pole``).
    """
    def f(x):
        f01, _, f02, _ = drift_and_gain(x[0], x[1], cart_pole)
        return np.array([x[1], f01, x[3], f02])

    h = 1e-7                             # central differences: exact to ~1e-9 here
    a = np.column_stack([(f(e) - f(-e)) / (2 * h) for e in np.eye(4) * h])
    return float(1.0 / max(np.linalg.eigvals(a).real))


@dataclass(frozen=True)
class TimingBounds:
    """The loop's timing stops, each in time and derived from the pole's time constant.

    Attributes
    ----------
    tau_s : float
        The pole's time constant (:func:`pole_time_constant`) [s].
    max_silence_s : float
        Sensor silence: no fresh sample for this long stops the run [s].
    max_lateness_s : float
        Accumulated lateness: the time lost beyond the schedule between reads (a
        stall, skipped deadlines), this much in total over the last ``window_s``
        stops the run [s].
    window_s : float
        The accumulated lateness's window: one time constant [s].
    max_late_periods : int
        Consecutive late periods: this many overruns in a row stop the run.
    """

    tau_s: float
    max_silence_s: float
    max_lateness_s: float
    window_s: float
    max_late_periods: int

    def as_dict(self) -> dict:
        return asdict(self)


def timing_bounds(cfg, params, period: float) -> TimingBounds:
    """``cfg``'s bounds (``max_silence``, ``max_lateness``, ``max_late_periods``), each
    None derived from the time constant of ``params.cart_pole`` at ``period`` [s]."""
    tau = pole_time_constant(params.cart_pole)
    silence = getattr(cfg, "max_silence", None)
    lateness = getattr(cfg, "max_lateness", None)
    late = getattr(cfg, "max_late_periods", None)
    return TimingBounds(
        tau_s=tau,
        max_silence_s=SILENCE_SHARE * tau if silence is None else silence,
        max_lateness_s=LATENESS_SHARE * tau if lateness is None else lateness,
        window_s=tau,
        max_late_periods=(max(1, math.ceil(LATE_RUN_SHARE * tau / period - 1e-9))
                          if late is None else late))


class SafeStop(CartpoleError):
    """A safety condition: the run stops with zero output, the reason logged."""


def resident_mb() -> float | None:
    """This process's resident memory [MB] now (Linux; None elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except (OSError, ValueError, IndexError):
        return None


class LatenessHistogram:
    """Bounded-memory lateness statistics: 1 us bins."""

    def __init__(self):
        self.bins = [0] * (HIST_BINS_US + 1)
        self.n = 0
        self.max_us = 0.0

    def add(self, us: float) -> None:
        """Count one period ``us`` microseconds late."""
        self.bins[min(HIST_BINS_US, max(0, int(us)))] += 1
        self.n += 1
        if us > self.max_us:
            self.max_us = us

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile [us] (0 before any period), to the bin."""
        if self.n == 0:
            return 0.0
        target = q / 100.0 * self.n
        seen = 0
        for us, count in enumerate(self.bins):
            seen += count
            if seen >= target:
                return float(us)
        return float(HIST_BINS_US)


class Safety:
    """The loop's safety checks: each raises :class:`SafeStop` saying what tripped.

    Parameters
    ----------
    cfg : cartpole.hil.master.HilConfig
        Its ``soft_limit_x``, ``angle_limit_deg``, ``max_rate``.
    params : plant.rig.RigParams
        The rig's (the pole encoder's resolution).
    period : float
        The loop's period [s].
    bounds : TimingBounds, optional
        Its ``max_silence_s`` (default: :func:`timing_bounds` of ``cfg``).

    Attributes
    ----------
    silence_max : float
        The longest sensor silence seen so far [s].
    """

    def __init__(self, cfg, params, period: float, bounds: TimingBounds | None = None):
        self.cfg = cfg
        self.period = period
        self.bounds = bounds or timing_bounds(cfg, params, period)
        self.max_silence = self.bounds.max_silence_s
        self.res_pole = params.pole_rad_per_count
        self.max_jump = 4 * self.res_pole    # a few counts of slack for quantization
        self.angle_limit = math.radians(cfg.angle_limit_deg)
        self.last_fresh = None               # [s]: the read that brought the last sample
        self.silence_max = 0.0
        self.prev_counts = self.prev_t = None

    def start(self, t: float) -> None:
        """The loop starts at ``t``: the silence counts from here until the first sample."""
        self.last_fresh = t

    def no_sample(self, t_read: float) -> None:
        """A read at ``t_read`` brought no fresh sample: the run stops once the last one
        is ``max_silence_s`` old (the stop comes at the first read past the bound)."""
        if self.last_fresh is None:
            self.last_fresh = t_read - self.period
        silence = t_read - self.last_fresh
        if silence > self.silence_max:
            self.silence_max = silence
        if silence >= self.max_silence:
            raise SafeStop(f"watchdog: no fresh sensor sample for {silence * 1e3:.1f} ms "
                           f"(bound {self.max_silence * 1e3:.1f} ms) since the read at "
                           f"t={self.last_fresh:.3f} s (t={t_read:.3f} s)")

    def check(self, sample, t_read: float | None = None) -> None:
        """A fresh sample, read at ``t_read`` (default its own time): emergency stop,
        amplifier off, limit switches, soft limit, encoder glitch."""
        self.last_fresh = sample.t if t_read is None else t_read
        if sample.estop:
            raise SafeStop(f"emergency stop at t={sample.t:.3f} s")
        if not sample.armed:             # the amplifier is off: nothing the loop writes acts
            raise SafeStop(f"the rig disarmed itself at t={sample.t:.3f} s (its own watchdog: "
                           "no command reached it for too long, or an amplifier fault)")
        if sample.limit_left or sample.limit_right:
            raise SafeStop(f"limit switch {'left' if sample.limit_left else 'right'} at "
                           f"t={sample.t:.3f} s (x={sample.x:.3f} m)")
        if abs(sample.x) > self.cfg.soft_limit_x:
            raise SafeStop(f"soft limit: cart at x={sample.x:.3f} m beyond +-"
                           f"{self.cfg.soft_limit_x} m at t={sample.t:.3f} s")
        # A jump faster than any real swing over the time since the last sample
        # (a stall makes that time longer than a period) is a glitch.
        prev = self.prev_counts
        if prev is not None and abs(sample.pole_counts - prev) * self.res_pole > (
                self.cfg.max_rate * max(sample.t - self.prev_t, self.period) + self.max_jump):
            raise SafeStop(f"encoder glitch: the pole counter jumped "
                           f"{sample.pole_counts - prev} counts in "
                           f"{(sample.t - self.prev_t) * 1e3:.1f} ms at t={sample.t:.3f} s")
        self.prev_counts, self.prev_t = sample.pole_counts, sample.t

    def check_balancing(self, theta: float, t: float) -> None:
        """The pole within ``angle_limit_deg`` of upright while the FMU balances it."""
        if abs(theta) > self.angle_limit:
            raise SafeStop(f"pole angle {math.degrees(theta):.1f} deg beyond +-"
                           f"{self.cfg.angle_limit_deg} deg while balancing at t={t:.3f} s")


class Estimator:
    """What the laws get from the encoder counts: the pair of
    :func:`controller.estimators.estimator_pair` named ``cfg.estimator``
    (``difference``: cut-offs from ``cfg``, the angle and position as sampled; ``kalman``:
    designed for the loop's period, the rig's encoder resolutions and
    ``cfg.kalman_noise_counts`` of encoder noise, the angle and position filtered too);
    ``model``: :class:`controller.estimators.ForceModelKalman` on the rig's calibrated
    cart pole, fed the force on the cart (:meth:`applied`) as late as the rig's DAC takes it,
    and the ``kalman`` pair outside its window. Safety and the log keep the samples."""

    def __init__(self, cfg, params, delay_samples: int = 0):
        self.res_pole = params.pole_rad_per_count
        self.res_cart = params.cart_m_per_count
        name = "kalman" if cfg.estimator == "model" else cfg.estimator
        self.pole, self.cart = estimator_pair(
            name, 1.0 / cfg.rate, self.res_pole, self.res_cart,
            cfg.cutoff_pole_hz, cfg.cutoff_cart_hz, cfg.kalman_noise_counts)
        self.model = None
        if cfg.estimator == "model":
            self.model = ForceModelKalman(1.0 / cfg.rate, params.cart_pole, self.res_pole,
                                          self.res_cart, cfg.kalman_noise_counts,
                                          delay_samples)

    def update(self, sample) -> tuple[float, float, float, float]:
        """``(theta, omega, x, v)`` [rad, rad/s, m, m/s] the laws get after this sample."""
        pole, cart = self.pole, self.cart
        q_pole, q_cart = sample.pole_counts * self.res_pole, sample.cart_counts * self.res_cart
        omega, v = pole.update(q_pole, sample.t), cart.update(q_cart, sample.t)
        # The filter's correction of the reading, on the sample's angle (wrapped, 0 upright).
        out = (sample.theta + (pole.position - q_pole), omega,
               sample.x + (cart.position - q_cart), v)
        if self.model is not None:
            out = self.model.update(sample.theta, sample.x, out) or out
        return out

    def applied(self, on_cart: float) -> None:
        """The force written this period less the master's :class:`Compensation` [N]: what
        the model filter's frictionless cart pole takes."""
        if self.model is not None:
            self.model.applied(on_cart)


# The cart speed [m/s] over which the Coulomb compensation builds up (its tanh): twice the
# largest speed the model filter estimated with the cart stuck on the sim rig (4.8 mm/s at twice
# the friction), so that the estimate's noise at standstill does not flip it.
COULOMB_BAND = 0.01


class Compensation:
    """What the master adds to the law's force: the rig's calibrated back-EMF and viscous
    friction, ``kb v``, and while the FMU balances a share of its Coulomb friction,
    ``coulomb F_coulomb tanh(v / COULOMB_BAND)``. The FMU's model has neither; the swing-up
    law's speed loop takes the rig's Coulomb friction as it is.

    Parameters
    ----------
    params : plant.rig.RigParams
        The rig's calibration (its rig file's).
    coulomb : float
        The share of ``params.F_coulomb`` cancelled, 0 to 1
        (:attr:`cartpole.hil.presets.Preset.coulomb_compensation`).
    """

    def __init__(self, params, coulomb: float = 0.0):
        self.kb = params.motor.back_emf_damping + params.B_eq
        self.f_coulomb = coulomb * params.F_coulomb

    def force(self, v: float, balancing: bool) -> float:
        """The force added [N] at the estimated cart speed ``v`` [m/s]."""
        f = self.kb * v
        if balancing:
            f += self.f_coulomb * math.tanh(v / COULOMB_BAND)
        return f


class Control:
    """The force the loop asks for: the swing-up law, then the controller FMU near upright.

    Parameters
    ----------
    ctrl : cartpole.cosim.master.FmuInstance
        The initialized controller FMU.
    preset : cartpole.hil.presets.Preset
        Its swing-up settings (None: balance at once) and handover window.
    params : plant.rig.RigParams
        The rig's pole and cart (the swing-up law's model).
    period : float
        The FMU's communication step [s].

    Attributes
    ----------
    mode : str
        ``"swingup"`` or ``"balance"``.
    balance_start : float or None
        When the FMU took over [s of the rig's clock]; 0 when it balances from the start.
    """

    def __init__(self, ctrl, preset, params, period: float):
        self.ctrl = ctrl
        self.preset = preset
        self.cp = params.cart_pole
        self.period = period
        self.handover = math.radians(preset.handover_deg)
        self.handover_x = preset.handover_x
        self.handover_mode = math.radians(preset.handover_mode_deg)
        self.handover_v = preset.handover_v
        self.tau = pole_time_constant(params.cart_pole)
        # A stall longer than this stops the run (the silence bound is a tenth of it).
        self.catch_up_max = max(1, int(self.tau / period))
        self.t_last = None               # the FMU's last sample [s of the rig's clock]
        self.last_inputs = None
        self.mode = "swingup" if preset.swingup else "balance"
        self.energy_target = EnergyTarget(preset.swingup or {}, self.cp.L, self.cp.g)
        self.balance_start = 0.0 if self.mode == "balance" else None
        self.t_fmu = 0.0

    def handed_over(self, theta: float, omega: float, x: float, v: float, t: float) -> bool:
        """Hand over near upright, the pole's unstable mode small, the cart slow and near the
        centre (the catch itself moves it by up to ~0.2 m); True in the period it does."""
        if (self.mode == "swingup" and abs(theta) < self.handover and abs(x) < self.handover_x
                and abs(theta + self.tau * omega) < self.handover_mode
                and abs(v) < self.handover_v):
            self.mode = "balance"
            self.balance_start = t
            self.t_fmu = 0.0
            self.t_last = None
            return True
        return False

    def fmu_force(self, theta, omega, x, v, t: float) -> float:
        """Set the FMU's inputs, step it one period and read ``u`` [N].

        A sample ``n`` periods after the last (a stall of the loop or the link) steps the
        FMU ``n`` times, its inputs on the straight line from the last sample's to this
        one's: the law's clock keeps the rig's. Stepped once, the law reads the whole
        stall's change of ``z`` as one period's (its finite-difference ``zdot``): on this
        VM a sample 3.5 ms late doubled ASTDTSMC's force, to the limit, for one period.
        """
        c = self.ctrl
        inputs = c.in_values
        n = 1 if self.t_last is None else int((t - self.t_last) / self.period + 0.5)
        n = max(1, min(n, self.catch_up_max))
        if n > 1:
            last = self.last_inputs
            for k in range(1, n):
                f = k / n
                inputs[0] = last[0] + f * (theta - last[0])
                inputs[1] = last[1] + f * (omega - last[1])
                inputs[2] = last[2] + f * (x - last[2])
                inputs[3] = last[3] + f * (v - last[3])
                c.step(self.t_fmu, self.period)
                self.t_fmu += self.period
        inputs[0], inputs[1], inputs[2], inputs[3] = theta, omega, x, v
        u = c.step(self.t_fmu, self.period)[0]     # raises naming the call that failed
        self.t_fmu += self.period
        self.t_last, self.last_inputs = t, (theta, omega, x, v)
        return u

    def swing_up_force(self, theta, omega, x, v) -> float:
        """The energy law's force [N] (:func:`controller.swingup.swing_up_force`)."""
        cp = self.cp
        overshoot = self.energy_target.update(theta, omega)
        return swing_up_force(theta, omega, x, v, self.preset.swingup, cp.m_p, cp.m_c, cp.L,
                              cp.g, overshoot)


class LogWriter:
    """The streamed log: a header, one row a period, a last line ``#,stop: REASON``.

    The loop formats its rows and hands them over every :data:`HAND_OVER_S` (every
    100 periods under a virtual clock) to a writer thread, which writes and flushes
    them: a file write that blocks (a disk busy flushing, a full file system, a slow
    network share) holds up that thread, not the loop. Created before the loop's
    real-time scheduling, the thread runs as a normal one.

    Parameters
    ----------
    file : text file
        Open for writing (``newline=""``); closed by :meth:`close`. The header is
        written and flushed at once: a file that cannot take it fails here.
    virtual : bool
        The run's clock is virtual (its time says nothing about the wall clock's).

    Attributes
    ----------
    error : OSError or None
        What the writer thread's last write raised; :meth:`flush_due` raises it in
        the loop.
    """

    def __init__(self, file, virtual: bool):
        self.file = file
        self.virtual = virtual
        csv.writer(file).writerow(LOG_FIELDS)
        file.flush()
        self._rows = []
        self.writer = csv.writer(types.SimpleNamespace(write=self._rows.append))
        self.last_flush = time.monotonic()
        self.error = None
        self._reported = False           # the error was raised in the loop already
        self._queue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._drain, name="hil-log", daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        """The writer thread: write and flush each chunk, until None."""
        while (chunk := self._queue.get()) is not None:
            if self.error is None:
                try:
                    self.file.write(chunk)
                    self.file.flush()
                except (OSError, ValueError) as exc:
                    self.error = exc

    def row(self, k, deadline, sample, lateness, t_read, t_got, t_computed, t_written, mode,
            omega, v, u, applied) -> None:
        """One period's line of :data:`LOG_FIELDS`."""
        flags = (sample.limit_left | sample.limit_right << 1 | sample.estop << 2
                 | sample.armed << 3)
        self.writer.writerow((
            k, f"{deadline:.6f}", f"{sample.t:.6f}", f"{lateness * 1e6:.1f}",
            f"{(t_got - t_read) * 1e6:.1f}", f"{(t_computed - t_got) * 1e6:.1f}",
            f"{(t_written - t_computed) * 1e6:.1f}", mode, f"{sample.theta:.6f}",
            f"{omega:.5f}", f"{sample.x:.6f}", f"{v:.5f}", f"{u:.4f}", f"{applied:.4f}",
            sample.pole_counts, sample.cart_counts, flags))

    def note(self, *fields) -> None:
        """A comment line ``#,FIELDS...`` among the rows (a live tune); readers skip it."""
        self.writer.writerow(("#", *fields))

    def _hand_over(self) -> None:
        if self._rows:
            self._queue.put("".join(self._rows))
            self._rows.clear()

    def flush_due(self, k: int) -> bool:
        """Hand the rows over to the writer thread when due after period ``k``; True when
        it did. Raises what the writer thread's last write raised."""
        if self.error is not None:
            self._reported = True
            raise self.error
        now = time.monotonic()
        if now - self.last_flush >= HAND_OVER_S or self.virtual and k % 100 == 0:
            self._hand_over()
            self.last_flush = now
            return True
        return False

    def close(self, stop_reason: str) -> None:
        """The last rows and the stop line, written; then close the file."""
        self.writer.writerow(["#", f"stop: {stop_reason}"])
        self._hand_over()
        self._queue.put(None)
        self._thread.join()
        self.file.close()
        if self.error is not None and not self._reported:
            raise self.error


class Progress:
    """Calls ``report(dict)`` from a thread of its own: a blocked stderr (a full pipe, a
    terminal paused with Ctrl-S) holds up that thread, never the loop.

    At most a few reports wait; later ones are dropped while it is blocked (counted
    in :attr:`dropped`). Create it before the loop's real-time scheduling.
    """

    def __init__(self, report):
        self.report = report
        self.dropped = 0
        self._queue = queue.Queue(maxsize=4)
        self._thread = threading.Thread(target=self._run, name="hil-progress", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while (p := self._queue.get()) is not None:
            try:
                self.report(p)
            except Exception:            # a broken report must not end the run
                pass

    def __call__(self, p: dict) -> None:
        try:
            self._queue.put_nowait(p)
        except queue.Full:
            self.dropped += 1

    def close(self, wait: float = 2.0) -> None:
        """Report what is queued, waiting at most ``wait`` seconds for a blocked report."""
        try:
            self._queue.put(None, timeout=wait)
        except queue.Full:
            return
        self._thread.join(wait)


class Stats:
    """What the summary reports, gathered while the loop runs; :meth:`summary` at the end.

    Parameters
    ----------
    cfg : cartpole.hil.master.HilConfig
    method : int
        The controller FMU's method that ran.
    period : float
        The loop's period [s].
    """

    def __init__(self, cfg, method, period):
        self.cfg = cfg
        self.method = method
        self.period = period
        self.hist = LatenessHistogram()
        self.samples = 0
        self.overruns = 0
        self.consecutive = 0
        self.stale = 0
        self.stop_reason = "not started"
        self.attacks = ""                # attack_note() of the rig's counters
        self.scheduling = "normal"
        self.armed = False
        self.balance_start = None
        self.balanced_s = 0.0
        self.max_abs_x = 0.0
        self.max_abs_theta_bal = 0.0
        self.iae_theta = 0.0
        self.last_second = collections.deque(maxlen=max(1, int(round(1.0 / period))))
        self.saturated = 0
        self.bounds = None               # the run's TimingBounds
        self.silence_max = 0.0           # [s]: the longest sensor silence
        self.lateness_max = 0.0          # [s]: the largest accumulated lateness
        self.late_run_max = 0            # the most overruns in a row
        self.rss_1min_mb = None
        self.t_end = 0.0
        self.late_max = 0.0              # [s], over the current second (progress)

    def lateness(self, lateness: float) -> None:
        """One period's lateness [s]."""
        self.hist.add(lateness * 1e6)
        if lateness > self.late_max:
            self.late_max = lateness

    def period_done(self, t, x, theta, balancing, applied, u_max) -> None:
        """One period that wrote a force: ``t`` the sample's time, ``applied`` what the rig
        put out (saturated at ``u_max``)."""
        if abs(applied) >= u_max - 1e-9:
            self.saturated += 1
        self.samples += 1
        self.t_end = t
        if abs(x) > self.max_abs_x:
            self.max_abs_x = abs(x)
        if balancing:
            deg = abs(math.degrees(theta))
            self.max_abs_theta_bal = max(self.max_abs_theta_bal, deg)
            self.iae_theta += deg * self.period
            self.balanced_s = t - self.balance_start
            self.last_second.append(deg)

    def progress(self, t, mode, theta, x) -> dict:
        """The dict ``run_hil`` passes to ``progress`` at run time ``t``; starts a new second."""
        p = {"t": t, "mode": mode, "theta_deg": math.degrees(theta), "x": x,
             "lateness_max_us": self.late_max * 1e6, "overruns": self.overruns,
             "samples": self.samples}
        self.late_max = 0.0
        return p

    def summary(self, rig) -> dict:
        """The run's summary (without its files, the controller's parameters and the force
        figures its log gives: :func:`cartpole.hil.master.run_hil` adds them)."""
        cfg = self.cfg
        balancing = self.balance_start is not None
        ended_well = self.stop_reason == "duration reached"
        steady = bool(self.last_second) and max(self.last_second) < 5.0
        out = {
            "samples": self.samples,
            "overruns": self.overruns,
            "stale_samples": self.stale,
            "lateness_us": {"p50": self.hist.percentile(50), "p99": self.hist.percentile(99),
                            "p999": self.hist.percentile(99.9), "max": self.hist.max_us},
            "balanced": bool(ended_well and balancing and steady),
            "balanced_s": self.balanced_s,
            # When the FMU took over [s of the rig's clock]: a swing-up's handover (None: never).
            "balance_start_s": self.balance_start,
            "max_abs_x_m": self.max_abs_x,
            "max_abs_theta_deg": self.max_abs_theta_bal,
            "iae_theta_deg_s": self.iae_theta,
            "saturated_samples": self.saturated,
            # Resident memory after one minute of the loop (None if shorter) and at the end.
            "rss_mb": {"after_1_min": self.rss_1min_mb, "end": resident_mb()},
            "stop_reason": self.stop_reason + self.attacks,
            "duration_reached": ended_well,
            "scheduling": self.scheduling,
            # Each timing stop's bound and how close the run came to it.
            "timing": {**(self.bounds.as_dict() if self.bounds else {}),
                       "silence_max_s": self.silence_max,
                       "lateness_max_s": self.lateness_max,
                       "late_periods_max": self.late_run_max},
            "duration_s": self.t_end,
            "preset": cfg.preset_spec.name, "method": self.method, "rig": cfg.rig,
            "clock": cfg.clock, "rate_hz": cfg.rate,
            # The master's velocity estimator (the FMU's own `estimator` parameter is 0 then).
            "estimator": cfg.estimator,
            "coulomb_compensation": cfg.coulomb_compensation,
        }
        counters = getattr(rig, "counters", None)
        if counters is not None:
            out["packets"] = counters()
        return out


class Pacer:
    """Absolute deadlines ``t0 + k period`` on the run's clock, overruns and lateness.

    On a clock that a card's sample clock paces (``clock.paced``,
    :class:`cartpole.hil.rig.SampleClock`) the deadlines are the card's ticks: a period ends
    by waiting for the next one, and a tick the card reports missed is an overrun, counted
    and bounded as one the loop's own clock measures.

    Parameters
    ----------
    clock : RealClock, VirtualClock or SampleClock
    period : float
        [s]
    max_late_periods : int
        Consecutive overruns that stop the run.
    stats : Stats or None
        Where the overruns are counted (None: only :meth:`deadline` is used).
    bounds : TimingBounds, optional
        Its ``max_lateness_s`` over ``window_s`` (None: lateness is not bounded).
    """

    def __init__(self, clock, period: float, max_late_periods: int, stats: Stats | None,
                 bounds: TimingBounds | None = None):
        self.clock = clock
        self.period = period
        self.max_late_periods = max_late_periods
        self.stats = stats
        self.t0 = clock.now()
        self.max_lateness = math.inf if bounds is None else bounds.max_lateness_s
        self.window = 0.0 if bounds is None else bounds.window_s
        self._late = collections.deque()         # (when, time lost) [s] within the window
        self.behind = 0.0                        # their sum [s]
        self._last_read = None
        self.paced = getattr(clock, "paced", False)
        self._ticked = None                      # the period whose tick was waited for

    def deadline(self, k: int) -> float:
        """Period ``k``'s deadline: wait for it; returns it (paced: the card's tick)."""
        if self.paced:
            if self._ticked != k:
                # The first period: ticks missed while arming are no overruns of the loop.
                self.clock.next_tick()
                self._ticked = k
            return self.clock.tick
        deadline = self.t0 + k * self.period
        self.clock.sleep_until(deadline)
        return deadline

    def read_at(self, t_read: float) -> None:
        """This period read the rig at ``t_read``: the time lost since the last read
        beyond one period (a stall, skipped deadlines) is lateness (:meth:`late`). A loop
        that is late by the same amount every period loses nothing: it still acts once
        a period."""
        last, self._last_read = self._last_read, t_read
        if last is not None:
            self.late(t_read, t_read - last - self.period)

    def late(self, when: float, amount: float) -> None:
        """The loop lost ``amount`` [s] beyond its schedule at ``when``. Over the last
        window their sum is the accumulated lateness; past the bound it stops the run."""
        late = self._late
        if amount > 0.0:
            late.append((when, amount))
            self.behind += amount
        horizon = when - self.window
        while late and late[0][0] < horizon:
            self.behind -= late.popleft()[1]
        if not late:
            self.behind = 0.0                    # no rounding left over
        stats = self.stats
        if stats is not None and self.behind > stats.lateness_max:
            stats.lateness_max = self.behind
        if self.behind >= self.max_lateness:
            raise SafeStop(f"accumulated lateness: the loop lost {self.behind * 1e3:.1f} ms "
                           f"beyond its schedule over the last {self.window * 1e3:.0f} ms "
                           f"(bound {self.max_lateness * 1e3:.1f} ms) at t={when:.3f} s")

    def next_period(self, k: int) -> int:
        """The next period to run: k+1, or, when this one's work ran past the next
        deadline (an overrun), the first deadline still ahead (the loop re-aligns)."""
        stats, t0, period = self.stats, self.t0, self.period
        if self.paced:
            # The card says whether this period's work outlasted its sample clock.
            missed = self.clock.next_tick()
            self._ticked = k + 1 + missed
            if not missed:
                stats.consecutive = 0
                return k + 1
            how = f"the card's sample clock reported {missed} missed tick(s) after period {k}"
            following = k + 1 + missed
        else:
            done = self.clock.now()
            next_deadline = t0 + (k + 1) * period
            if done <= next_deadline:
                stats.consecutive = 0
                return k + 1
            how = (f"period {k} ended {(done - next_deadline) * 1e6:.0f} us past the next "
                   "deadline")
            following = int(math.ceil((done - t0) / period))
        stats.overruns += 1
        stats.consecutive += 1
        if stats.consecutive > stats.late_run_max:
            stats.late_run_max = stats.consecutive
        if stats.consecutive >= self.max_late_periods:
            raise SafeStop(f"{stats.consecutive} consecutive overruns (bound "
                           f"{self.max_late_periods}; {how})")
        return following


def _loop_parts(rig, ctrl, clock, cfg, stats: Stats):
    """What :func:`run_loop` runs with: ``(compensation, u_max, safety, estimator, control,
    pacer)``, the safety's clock started."""
    period = stats.period
    p = rig.params
    compensation = Compensation(p, cfg.coulomb_compensation)
    bounds = stats.bounds = timing_bounds(cfg, p, period)
    safety = Safety(cfg, p, period, bounds)
    estimator = Estimator(cfg, p, rig.write_delay_samples)
    control = Control(ctrl, cfg.preset_spec, p, period)
    stats.balance_start = control.balance_start
    pacer = Pacer(clock, period, bounds.max_late_periods, stats, bounds)
    safety.start(pacer.t0)
    return compensation, p.max_force, safety, estimator, control, pacer


def run_loop(rig, ctrl, clock, cfg, stats: Stats, log: LogWriter, stop, progress=None,
             live=None) -> None:
    """The periods of one run, until ``cfg.duration``; a safety condition raises SafeStop.

    Parameters
    ----------
    rig : cartpole.hil.rig.Rig
        Open and armed.
    ctrl : cartpole.cosim.master.FmuInstance
        The initialized controller FMU.
    clock : RealClock or VirtualClock
    cfg : cartpole.hil.master.HilConfig
    stats : Stats
    log : LogWriter
    stop : callable
        The name of a signal that asks the run to stop, or None
        (:func:`cartpole.signals.deferred_signals`).
    progress : callable, optional
        Called once per second of run time with :meth:`Stats.progress`'s dict.
    live : cartpole.hil.live.feed.LiveFeed, optional
        The live view's: a command (DISARM, a tune) is obeyed at the start of a period,
        and every n-th period is copied to it; neither ever waits.
    """
    period = stats.period
    compensation, u_max, safety, estimator, control, pacer = _loop_parts(rig, ctrl, clock, cfg,
                                                                         stats)
    k = 0
    n_periods = int(round(cfg.duration / period))
    k_1min = int(round(60.0 / period))
    next_report = 1.0                # [s of run time]: the next progress call
    stats.stop_reason = "duration reached"
    while k < n_periods:
        deadline = pacer.deadline(k)
        t_read = clock.now()
        lateness = t_read - deadline
        stats.lateness(lateness)
        if stop() is not None:
            raise SafeStop(f"signal {stop()}")
        if live is not None:
            live.between_steps(k, deadline)
        pacer.read_at(t_read)
        sample = rig.read()
        t_got = clock.now()
        if sample is None:
            stats.stale += 1
            try:
                safety.no_sample(t_read)
            finally:
                stats.silence_max = safety.silence_max
            k = pacer.next_period(k)
            continue
        safety.check(sample, t_read)
        theta_hat, omega, x_hat, v = estimator.update(sample)
        theta, x = sample.theta, sample.x
        if control.handed_over(theta, omega, x, v, sample.t):
            stats.balance_start = sample.t
        if control.mode == "balance":
            safety.check_balancing(theta, sample.t)
            u = control.fmu_force(theta_hat, omega, x_hat, v, sample.t)
        else:
            u = control.swing_up_force(theta, omega, x, v)
        t_computed = clock.now()
        added = compensation.force(v, control.mode == "balance")
        applied = rig.write(u + added)
        t_written = clock.now()
        estimator.applied(applied - added)
        stats.period_done(sample.t, x, theta, control.mode == "balance", applied, u_max)
        log.row(k, deadline, sample, lateness, t_read, t_got, t_computed, t_written,
                control.mode, omega, v, u, applied)
        if live is not None:
            live.period(k, deadline, theta, x, u, applied, control.mode == "balance",
                        lateness, stats.overruns)
        if log.flush_due(k) and k >= k_1min and stats.rss_1min_mb is None:
            stats.rss_1min_mb = resident_mb()
        if progress is not None and (k + 1) * period >= next_report - 1e-9:
            progress(stats.progress((k + 1) * period, control.mode, theta, x))
            next_report = math.floor((k + 1) * period + 1e-9) + 1.0
        k = pacer.next_period(k)
