"""``cartpole hil``: the controller FMU against a rig, paced by absolute deadlines.

:class:`HilConfig` checks a run's settings, :func:`run_hil` runs it (the loop
and its jobs are in :mod:`cartpole.hil.loop`; the swing-up law and the
velocity estimator in the control layer, :mod:`controller.swingup` and
:mod:`controller.estimators`), :func:`log_figures` draws its log.
"""
from __future__ import annotations

import atexit
import contextlib
import gc
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import controller
from controller.estimators import MASTER_ESTIMATORS, NOISE_COUNTS
from plant import interface
from plant.rig import RigParams

from cartpole.cosim import paths
from cartpole.hil import RESULTS_DIR
from cartpole.results.balance import FORCE_CUTOFF_HZ, MIN_STRETCH_S, SETTLE_S, log_force_figures
from cartpole.results.columns import metadata_path, write_file_metadata
from cartpole.results.outputs import check_file, open_file, write_text
from cartpole.results.csvio import read_columns
from cartpole.results.plotting import pyplot, save
from cartpole.cosim.master import CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, CoSimulationError, FmuInstance
from cartpole.hil.faults import check_faults
from cartpole.hil.loop import (HIL_LOG, HIST_BINS_US, LOG_FIELDS, LatenessHistogram, LogWriter,
                               Progress, SafeStop, Stats, TimingBounds, run_loop, timing_bounds)
from cartpole.hil.presets import Preset, check_coulomb_compensation, gains_for, preset_of
from cartpole.hil.protocol import DEFAULT_KEY_FILE, MISSING_KEY, load_key
from cartpole.hil.rig import (PRIORITIES, RealClock, Rig, VirtualClock, check_rig, started,
                              rig_file_path, scheduling)
from cartpole.hil.rigfile import load_rig_file
from cartpole.signals import deferred_signals
from cartpole.errors import InvalidValueError

NOMINAL = ("m_p", "m_c", "L", "g")   # the controller's model: the rig's pole and cart
MAX_RATE_HZ = 10_000.0        # the loop's ceiling: one read, FMU step and write per period
GIL_SWITCH_S = 1e-4           # the longest the loop waits for the GIL held by another thread


@dataclass
class HilConfig:
    """One HIL run; see ``cartpole hil --help``.

    Every field is checked on construction: a bad value raises ValueError
    naming it and what is allowed. Outputs: the log at ``log``, the summary at
    ``summary`` (None: not written; ``cartpole hil`` puts it beside the log,
    :func:`summary_beside`) and the PNGs ``<log>_angle.png``, ``_position.png``,
    ``_control.png``, ``_lateness.png``; their folders are created when the
    run starts.
    """

    rig: str = "sim"
    controller: str = paths.CONTROLLER_FMU
    preset: str | Preset = "catch"     # a name of PRESETS, or a Preset (a study's variant)
    method: int | None = None          # default: the preset's
    rate: float = 1000.0
    duration: float = 10.0
    log: str = field(default_factory=lambda: str(new_log_path()))   # a new name each run
    summary: str | None = None         # None: not written
    clock: str = "real"
    plots: bool = True
    # The timing stops (cartpole.hil.loop.TimingBounds); None: derived from the pole's
    # time constant (docs/explanation/safety.md).
    max_silence: float | None = None   # [s] without a fresh sensor sample
    max_lateness: float | None = None  # [s] behind the deadlines over one time constant
    max_late_periods: int | None = None    # overruns in a row
    soft_limit_x: float = 0.30         # [m], inside the limit switches (0.38) and stops (0.40)
    angle_limit_deg: float = 30.0      # once balancing
    max_rate: float = 60.0             # [rad/s]: a faster jump of the pole counter is a glitch
    cutoff_pole_hz: float = 40.0
    cutoff_cart_hz: float = 40.0
    estimator: str | None = None       # controller.estimators.MASTER_ESTIMATORS; None: the preset's
    # The share of the rig's Coulomb friction the master cancels while the FMU balances
    # (cartpole.hil.loop.Compensation); None: the preset's.
    coulomb_compensation: float | None = None
    # The encoder noise the Kalman filter is designed for [counts] (no effect on `difference`).
    kalman_noise_counts: int = NOISE_COUNTS
    seed: int = 0
    faults: dict = field(default_factory=dict)   # sim only: cartpole.hil.rigs.sim.FAULTS
    discretization: int = 1            # the FMU's: 1 explicit, 2 implicit super-twisting
    u_max: float = 0.0                 # the FMU's force limit [N]; 0: none
    priority: str = "realtime"         # of the loop (real clock): cartpole.hil.rig.scheduling
    key_file: str = str(DEFAULT_KEY_FILE)   # udp rigs: the secret shared with the node
    # udp rigs: the rig file the node runs with (cartpole rig-emulator --rig-file); the other
    # backends name theirs in the URL (sim:RIGFILE, nidaqmx:RIGFILE, comedi:RIGFILE).
    rig_file: str | None = None

    def __post_init__(self):
        preset_of(self.preset)
        check_rig(self.rig)
        if self.rig_file is not None:
            if not _is_udp(self.rig):
                raise InvalidValueError(
                    f"rig_file={self.rig_file!r} is not allowed with rig={self.rig!r}: it is "
                    "for udp rigs (the file the node runs with); name the file in the rig "
                    "instead, e.g. sim:RIGFILE or nidaqmx:RIGFILE")
            load_rig_file(self.rig_file)
        path = rig_file_path(self.rig, self.rig_file)
        self._rig_params = RigParams() if path is None else load_rig_file(path).params
        if self.clock not in ("real", "virtual"):
            raise InvalidValueError(f"clock={self.clock!r} is not allowed: choose real or virtual")
        if self.clock == "virtual" and not _is_sim(self.rig):
            raise InvalidValueError("clock='virtual' is allowed with the sim rig only: real hardware "
                             "and the emulator run in real time")
        if isinstance(self.faults, dict) and self.faults and not _is_sim(self.rig):
            raise InvalidValueError(f"faults {', '.join(self.faults)} are not allowed with "
                             f"rig={self.rig!r}: they are injected into the sim rig only; the "
                             "emulator has its own options (cartpole rig-emulator --help)")
        self.faults = check_faults(self.faults)
        for name in ("rate", "duration", "soft_limit_x", "angle_limit_deg", "max_rate",
                     "cutoff_pole_hz", "cutoff_cart_hz", "max_silence", "max_lateness"):
            v = getattr(self, name)
            if v is None and name in ("max_silence", "max_lateness"):
                continue                               # derived
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v)
                                           and v > 0):
                raise InvalidValueError(f"{name}={v!r} is not allowed: it must be a finite number > 0")
        if self.rate > MAX_RATE_HZ:
            raise InvalidValueError(f"rate={self.rate!r} is not allowed: at most {MAX_RATE_HZ:g} Hz "
                             "(a DAQ round trip and an FMU step take tens of microseconds)")
        if self.rate * self.duration < 1.0:
            raise InvalidValueError(f"duration={self.duration!r} at rate={self.rate!r} is not allowed: "
                             "the run would take no sample; give duration >= 1/rate")
        u_max = interface.variable("controller", "u_max")      # its range, as the FMU's
        if not (isinstance(self.u_max, (int, float)) and not isinstance(self.u_max, bool)
                and math.isfinite(self.u_max)):
            raise InvalidValueError(f"u_max={self.u_max!r} is not allowed: it must be a finite number")
        if not self.u_max >= u_max.min:
            raise InvalidValueError(f"u_max={self.u_max!r} is not allowed: {interface.allowed(u_max)}")
        for name, low in (("max_late_periods", 1), ("seed", 0), ("kalman_noise_counts", 0)):
            v = getattr(self, name)
            if v is None and name == "max_late_periods":
                continue                               # derived
            if isinstance(v, bool) or not (isinstance(v, int) and v >= low):
                raise InvalidValueError(f"{name}={v!r} is not allowed: it must be an integer >= {low}")
        for name in ("method", "discretization"):           # FMU codes, as the FMU takes them
            v = getattr(self, name)
            if v is None and name == "method":
                continue                               # the preset's
            if isinstance(v, bool) or not isinstance(v, int):
                raise InvalidValueError(f"{name}={v!r} is not allowed: give its integer code")
            interface.decode("controller", name, v)     # names the codes allowed
        try:                             # implicit super-twisting for a law without it
            controller.check_used(self.method or preset_of(self.preset).method, {
                "discretization": interface.decode("controller", "discretization",
                                                   self.discretization)})
        except ValueError as exc:
            raise InvalidValueError(str(exc)) from None
        self._check_master()
        if self.priority not in PRIORITIES:
            raise InvalidValueError(f"priority={self.priority!r} is not allowed: choose "
                             f"{' or '.join(PRIORITIES)}")
        for name in ("log", "summary"):
            v = getattr(self, name)
            if v is None and name == "summary":
                continue
            if not isinstance(v, (str, os.PathLike)) or not str(v) or Path(v).is_dir():
                raise InvalidValueError(f"{name}={v!r} is not allowed: it must be a file path "
                                 "(not a folder)")
        if _is_udp(self.rig):
            load_key(self.key_file, missing=MISSING_KEY)

    def _check_master(self) -> None:
        """The master's estimator and Coulomb compensation: the given ones, checked, or the
        preset's."""
        if self.estimator is None:
            self.estimator = preset_of(self.preset).estimator
        if self.estimator not in MASTER_ESTIMATORS:
            raise InvalidValueError(f"estimator={self.estimator!r} is not allowed: choose one of "
                                    f"{', '.join(MASTER_ESTIMATORS)}")
        if self.coulomb_compensation is None:
            self.coulomb_compensation = preset_of(self.preset).coulomb_compensation
        self.coulomb_compensation = check_coulomb_compensation(self.coulomb_compensation)

    def check_outputs(self) -> None:
        """Refuse an output that breaks the output policy (:mod:`cartpole.results.outputs`:
        a new name or a regular file, never a link, device or FIFO): :func:`run_hil` calls
        it first, before an FMU is loaded or the rig opened. Creates nothing."""
        for name, path in self.outputs().items():
            check_file(path, name)

    def outputs(self) -> dict:
        """``{what: Path}`` of every file the run writes: the log, its metadata, the
        summary (when written) and the PNGs (when drawn)."""
        log = Path(self.log)
        out = {"log": log, "log metadata": metadata_path(log)}
        if self.summary is not None:
            out["summary"] = Path(self.summary)
        if self.plots:
            out.update({f"{name} plot": plot_path(log, name) for name in PLOTS})
        return out

    @property
    def rig_params(self) -> RigParams:
        """The rig's calibration: its rig file's (:func:`cartpole.hil.rig.rig_file_path`), or
        the built-in calibrated IP02 of plain ``sim`` and of a udp rig without one."""
        return self._rig_params

    def timing(self, params: RigParams | None = None) -> TimingBounds:
        """The timing stops this run uses on a rig of ``params`` (default
        :attr:`rig_params`): the fields given, the others derived."""
        return timing_bounds(self, params or self.rig_params, 1.0 / self.rate)

    @property
    def preset_spec(self) -> Preset:
        """The :class:`~cartpole.hil.presets.Preset` that runs."""
        return preset_of(self.preset)


def _is_udp(rig) -> bool:
    return isinstance(rig, str) and rig.startswith("udp:")


def _is_sim(rig) -> bool:
    return rig == "sim" or isinstance(rig, str) and rig.startswith("sim:")


def attack_note(packets: dict | None) -> str:
    """What the stop reason adds when either side rejected datagrams from other sources
    or that failed authentication: ``"; the node rejected ..."``, or ``""``.

    ``packets``: ``{"node_rejected": {...}, "master_rejected": {...}}`` of a UDP rig.
    """
    note = ""
    for side in ("node", "master"):
        got = (packets or {}).get(f"{side}_rejected") or {}
        foreign, forged = got.get("foreign", 0), got.get("unauthenticated", 0)
        if foreign or forged:
            # no comma: the log's last line stays one plain CSV field
            note += (f"; the {side} rejected {foreign + forged} datagrams: {foreign} from other "
                     f"sources and {forged} that failed authentication")
    return note


def new_log_path(folder=RESULTS_DIR, now=None, pid=None) -> Path:
    """A log name no earlier run took: ``folder/hil-YYYYmmdd-HHMMSS-PID.csv`` (local time, the
    process id), with ``-2``, ``-3`` ... added when that name, its summary or its metadata
    exists already, so that no run replaces another's log: two processes never share a name,
    and one process's runs see each other's files (``--log FILE`` replaces, as named)."""
    stem = (f"hil-{time.strftime('%Y%m%d-%H%M%S', time.localtime(now))}-"
            f"{os.getpid() if pid is None else pid}")
    folder = Path(folder)
    for n in range(1, 10_000):
        log = folder / (stem + ("" if n == 1 else f"-{n}") + ".csv")
        if not any(p.exists() for p in (log, Path(summary_beside(log)), metadata_path(log))):
            return log
    raise ValueError(f"no free log name {stem}-N.csv left in folder {str(folder)!r}: give --log")


def plot_path(log, name: str) -> Path:
    """The figure ``name`` (of :data:`PLOTS`) beside a log: ``<log>_<name>.png``."""
    log = Path(log)
    return log.with_name(f"{log.stem}_{name}.png")


def summary_beside(log) -> str:
    """The summary's path beside a log: ``<log>_summary.json``, as the PNGs' names."""
    log = Path(log)
    return str(log.with_name(log.stem + "_summary.json"))


def _safe(rig: Rig | None):
    """Zero the output, ignoring every error: for handlers and atexit."""
    if rig is not None:
        try:
            rig.zero_output()
        except Exception:
            pass


def _writable(path: Path, what: str) -> None:
    """Create the parent folders of an output file; a clear error when that fails."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InvalidValueError(f"{what}={str(path)!r} is not allowed: its folder cannot be created "
                         f"({exc.strerror}); choose a writable path") from None


def progress_line(p: dict) -> str:
    """One progress line from the dict ``run_hil`` passes to ``progress``."""
    return (f"hil {p['t']:7.1f} s  {p['mode']:8s}  theta {p['theta_deg']:+7.2f} deg  "
            f"x {p['x']:+.3f} m  lateness max {p['lateness_max_us']:7.0f} us (last second)  "
            f"overruns {p['overruns']}")


def force_line(force: dict, balance_start_s: float | None = 0.0) -> str:
    """The summary's ``force`` figures in words, for ``cartpole hil``'s closing line;
    ``balance_start_s`` the summary's (None: the FMU never took over)."""
    if force["u_rms_above_2hz_n"] is None:
        if balance_start_s is None:
            return "force not judged: the swing-up never handed over to the FMU"
        return (f"force not judged: balanced for less than {SETTLE_S + MIN_STRETCH_S:g} s "
                f"({SETTLE_S:g} s to settle, {MIN_STRETCH_S:g} s to measure)")
    peak = force["u_dominant_hz"]
    return (f"force above {FORCE_CUTOFF_HZ:g} Hz {force['u_rms_above_2hz_n']:.2f} N RMS "
            + (f"at {peak:.1f} Hz" if peak is not None else "(no peak)")
            + f", {force['u_peak_to_peak_n']:.1f} N peak-to-peak; "
            f"theta std {force['theta_std_deg']:.2f} deg")


def balanced_force(log_path) -> dict:
    """The force figures of a run's balanced stretch, from its log: ``u_rms_above_2hz_n``,
    ``u_dominant_hz``, ``u_peak_to_peak_n``, ``theta_std_deg``
    (:func:`cartpole.results.balance.log_force_figures`: the rig study's scoring, streamed).

    The stretch starts :data:`~cartpole.results.balance.SETTLE_S` after the FMU took over;
    each figure is None when the run balanced less than ``SETTLE_S + MIN_STRETCH_S``
    (:data:`~cartpole.results.balance.MIN_STRETCH_S`), or never (JSON has no NaN).
    """
    return {k: v if math.isfinite(v) else None for k, v in log_force_figures(log_path).items()}


def run_hil(cfg: HilConfig, progress=None, rig: Rig | None = None, live=None) -> dict:
    """Run one HIL experiment; returns the summary (also written to ``cfg.summary``).

    The summary's ``force``: the force figures of the run's balanced stretch, from its log
    (:func:`balanced_force`; each None when the run balanced less than ``SETTLE_S +
    MIN_STRETCH_S`` of :mod:`cartpole.results.balance`).

    Everything the run acquires (the controller FMU's instance, the log file,
    the SIGINT/SIGTERM handlers, the rig) is released on every path out, in
    reverse order: the rig zeroed and disarmed first, the FMU freed last.

    Parameters
    ----------
    cfg : HilConfig
    progress : callable, optional
        Called once per second of run time with a dict: ``t`` [s], ``mode``,
        ``theta_deg``, ``x`` [m], ``lateness_max_us`` (over that second),
        ``overruns`` (so far), ``samples``; :func:`progress_line` formats it.
    rig : Rig, optional
        An unopened Rig to use instead of opening ``cfg.rig`` (tests).
    live : cartpole.hil.live.LiveView, optional
        A started live view: it gets the run's rows, its DISARM and tunes reach the loop,
        and the summary's ``live`` lists them.
    """
    cfg.check_outputs()                  # before anything is loaded, opened or armed
    preset = cfg.preset_spec
    period = 1.0 / cfg.rate
    clock = getattr(rig, "clock", None) or (VirtualClock() if cfg.clock == "virtual"
                                            else RealClock())
    options = _rig_options(cfg, preset, clock, period)
    stats = Stats(cfg, cfg.method or preset.method, period)
    log_path = Path(cfg.log)
    summary_path = Path(cfg.summary) if cfg.summary else None
    guard = _RigGuard()
    ran = None                           # the controller FMU's parameters, once initialized
    with contextlib.ExitStack() as stack:
        ctrl = FmuInstance(cfg.controller, "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS,
                           logging_on=False)
        stack.callback(ctrl.close)
        # The rig first: one that never answers is a start-up failure, and nothing is written.
        opened = stack.enter_context(started(cfg.rig, rig, **options))
        # The log's writer thread and the progress thread start here, before the loop's
        # real-time scheduling: they run as normal threads.
        log = LogWriter(_open_log(log_path, summary_path), clock.virtual)
        stack.callback(lambda: log.close(stats.stop_reason + stats.attacks))
        if progress is not None:
            progress = Progress(progress)
            stack.callback(progress.close)
        stop = stack.enter_context(deferred_signals(on_signal=guard.zero))
        stack.callback(guard.release, stats)
        try:
            # A card's sample clock (cartpole.hil.rig.SampleClock) paces the loop.
            clock = getattr(opened, "clock", None) or clock
            # The controller's nominal model is the rig's pole and cart, as calibrated.
            ran = _initialize(ctrl, cfg, stats.method, period, opened.params.cart_pole)
            if live is not None:
                live.attach(ctrl, log, clock, interface.decode("controller", "method",
                                                               stats.method))
            _drive(guard.hold(opened), ctrl, clock, cfg, stats, log, stop, progress,
                   None if live is None else live.feed)
        except SafeStop as exc:
            stats.stop_reason = str(exc)
        except CoSimulationError as exc:
            stats.stop_reason = f"controller FMU failed: {exc}"
        except Exception as exc:         # the run still ends safely and says why
            stats.stop_reason = f"exception: {type(exc).__name__}: {exc}"
    return _finish(cfg, stats, guard.rig, ran, log_path, summary_path, clock, live)


def _rig_options(cfg: HilConfig, preset: Preset, clock, period: float) -> dict:
    """The options ``open_rig`` takes for ``cfg.rig``."""
    options = {"clock": clock}
    if _is_sim(cfg.rig):
        options.update(placed=preset.placed, seed=cfg.seed, faults=cfg.faults)
    else:
        options.update(timeout=0.8 * period, period=period)
        if _is_udp(cfg.rig):
            options.update(key=load_key(cfg.key_file, missing=MISSING_KEY),
                           params=cfg.rig_params)
    return options


def _open_log(log_path: Path, summary_path: Path | None):
    """Everything is validated: the run starts, its folders may be created now; the log
    file, open for writing."""
    _writable(log_path, "log")
    if summary_path is not None:
        _writable(summary_path, "summary")
    try:
        return open_file(log_path, "w", "log", newline="", buffering=1 << 16)
    except OSError as exc:
        raise InvalidValueError(f"log={str(log_path)!r} is not allowed: it cannot be written "
                         f"({exc.strerror}); choose a writable path") from None


def controller_params(cfg: HilConfig, method: int, period: float,
                      nominal) -> controller.ControllerParams:
    """The law the controller FMU runs in ``cfg``: the preset's gains for FMU method code
    ``method`` over the nominal model ``nominal`` (the rig's ``CartPoleParams``), sampled every
    ``period`` [s], with ``cfg``'s discretization and force limit; its velocities the master's
    (``estimator='inputs'``)."""
    gains = {**gains_for(cfg.preset_spec, method),
             **{name: getattr(nominal, name) for name in NOMINAL}}
    return controller.preset(method, Ts=period, **gains, discretization=cfg.discretization,
                             u_max=cfg.u_max)


def _initialize(ctrl: FmuInstance, cfg: HilConfig, method: int, period: float,
                nominal) -> dict:
    """Set up and initialize the controller FMU with :func:`controller_params`; what it runs,
    as it reports it."""
    values = controller.fmu_parameters(controller_params(cfg, method, period, nominal))
    ctrl.initialize(values, 0.0, cfg.duration)
    return ctrl.parameters()


class _RigGuard:
    """The run's rig once opened: zeroed on a signal, at interpreter exit, and at the end.

    A signal latches the output at zero (:meth:`Rig.latch_zero`): after the first zero
    no other code leaves, even from a write under way when the signal came.
    """

    def __init__(self):
        self.rig = None
        self.signalled = False

    def zero(self) -> None:
        """Latch the output at zero at once (a signal handler: ignores every error)."""
        self.signalled = True
        if self.rig is not None:
            try:
                self.rig.latch_zero()
            except Exception:
                pass

    def hold(self, rig: Rig) -> Rig:
        """Guard ``rig`` from now on (latched at once if a signal came already); returns it."""
        self.rig = rig
        atexit.register(_safe, rig)
        if self.signalled:
            rig.latch_zero()
        return rig

    def release(self, stats: Stats) -> None:
        """Zero and disarm the rig, ignoring errors; the node's rejections to ``stats``."""
        rig = self.rig
        _safe(rig)
        if rig is None:
            return
        try:
            rig.disarm()
        except Exception:
            pass
        atexit.unregister(_safe)
        # After the last DISARM: its ACK brought the node's final counts.
        counters = getattr(rig, "counters", None)
        stats.attacks = attack_note(counters() if counters is not None else None)


def _drive(rig: Rig, ctrl, clock, cfg: HilConfig, stats: Stats, log: LogWriter, stop,
           progress, live=None) -> None:
    """Arm the rig (open: run_hil closes it) and run the loop under the run's scheduling,
    collector off."""
    # No collector pauses in the loop: it allocates no reference cycles,
    # so reference counting frees everything (memory stays flat). Collected
    # before arming: the placed pole is let go at arming.
    gc.collect()
    gc.freeze()
    gc.disable()
    # The loop waits for the GIL at most this long when the writer or progress
    # thread holds it (Python's default: 5 ms).
    switch = sys.getswitchinterval()
    sys.setswitchinterval(GIL_SWITCH_S)
    # The virtual clock needs no priority: its time does not pass while it waits.
    try:
        with scheduling("normal" if clock.virtual else cfg.priority) as got:
            stats.scheduling = got
            _arm(rig, cfg, stats, stop)
            run_loop(rig, ctrl, clock, cfg, stats, log, stop, progress, live)
    finally:
        sys.setswitchinterval(switch)
        gc.enable()
        gc.unfreeze()


def _finish(cfg: HilConfig, stats: Stats, rig, ran, log_path: Path,
            summary_path: Path | None, clock, live=None) -> dict:
    """The summary with what its log gives (the balanced stretch's force) and its files:
    the log's metadata, the PNGs, the summary itself."""
    summary = stats.summary(rig)
    summary["force"] = balanced_force(log_path)
    summary["clock"] = "virtual" if clock.virtual else "real"   # a test's rig brings its own
    summary["rig_file"] = rig_file_path(cfg.rig, cfg.rig_file)
    summary["controller_parameters"] = ran
    summary["files"] = {"log": str(log_path),
                        "metadata": str(write_file_metadata(
                            log_path, HIL_LOG, {"controller parameters that ran": ran})),
                        "summary": None if summary_path is None else str(summary_path)}
    if cfg.plots:
        summary["files"]["plots"] = [str(png) for png in plot_log(
            log_path, stats.hist, log_path.with_name(log_path.stem), cfg=cfg,
            stop_reason=summary["stop_reason"])]
    else:           # an earlier run's figures of this log name would belie this log
        for name in PLOTS:
            stale = plot_path(log_path, name)
            if stale.is_file() and not stale.is_symlink():
                stale.unlink()
    if live is not None:
        summary["live"] = live.summary()
        live.finish(summary)
    if summary_path is not None:
        write_text(summary_path, json.dumps(summary, indent=2), "summary")
    return summary


ARMING_WAIT_S = 0.5           # how long arming waits for a sample (a busy node may be late)


def _first_sample(rig: Rig):
    """The next sample, reading again for up to ARMING_WAIT_S: not paced yet."""
    until = time.monotonic() + ARMING_WAIT_S
    while (sample := rig.read()) is None and time.monotonic() < until:
        pass
    return sample


def _arm(rig: Rig, cfg: HilConfig, stats, stop=lambda: None) -> None:
    """Arming sequence: zero output, home, a fresh sample with nothing tripped, arm, confirm;
    a stop signal (``stop()``, :func:`cartpole.signals.deferred_signals`) that came
    meanwhile stops it before the amplifier is enabled."""
    rig.zero_output()
    rig.home()
    sample = _first_sample(rig)
    if sample is None:
        raise SafeStop(f"arming: no sample from the rig in {ARMING_WAIT_S} s")
    if sample.estop:
        raise SafeStop("arming: the emergency stop is pressed")
    if sample.limit_left or sample.limit_right or abs(sample.x) > cfg.soft_limit_x:
        raise SafeStop(f"arming: the cart is outside the soft limits (x={sample.x:.3f} m)")
    if stop() is not None:
        raise SafeStop(f"signal {stop()}: stopped before arming")
    rig.arm()
    sample = _first_sample(rig)
    if sample is None or not sample.armed:
        raise SafeStop("arming: the amplifier did not report enabled")
    stats.armed = True


def read_log(path, columns=LOG_FIELDS):
    """The log's rows as a dict of lists (``mode`` a string, every other column a float), up
    to any interruption: the project's one CSV reader skips the stop line and a torn row.

    ``columns``: the ones to read (all by default; fewer is faster).
    """
    return read_columns(path, columns, types={"mode": str})


def handover_time(cols) -> float | None:
    """The sampling instant [s] of the log's first period under the FMU, or None."""
    for t, mode in zip(cols["t_sample"], cols["mode"]):
        if mode == "balance":
            return t
    return None


def _lateness_panels(fig, hist: LatenessHistogram, period_us: float | None):
    """The bulk (linear, around the main peak) and the tail (CCDF, log-log) of the lateness."""
    import numpy as np

    counts = np.asarray(hist.bins, dtype=float)
    n = max(1, hist.n)
    p50, p99, p999 = (hist.percentile(q) for q in (50, 99, 99.9))
    ax_bulk, ax_tail = fig.subplots(1, 2)
    cum = np.concatenate(([0.0], np.cumsum(counts)))      # periods under i us, i = 0 ...
    if p99 < 20 * max(p50, 1.0):
        # Bulk, one peak: 1 us bins merged into at most 120 bars over [0, 1.5 p99].
        hi = int(max(10, math.ceil(1.5 * p99) + 1))
        width = max(1, math.ceil(hi / 120))
        edges = np.arange(0, hi + width, width)
        edges = edges[edges <= len(counts)]
        label = f"{width} us bins"
    else:
        # Bulk spread over decades (p99 far above p50): 10 bins a decade on log x, from 1 us.
        top = min(len(counts), max(10, math.ceil(1.5 * p99) + 1))
        edges = np.unique(np.round(np.logspace(0, math.log10(top), 10 * math.ceil(
            math.log10(top)) + 1)).astype(int))
        label = "10 bins a decade"
        ax_bulk.set_xscale("log")
    share = np.diff(cum[edges]) / n * 100
    ax_bulk.stairs(share, edges, fill=True, color="tab:blue", alpha=0.7, label=label)
    ax_bulk.axvline(max(p50, edges[0]), color="k", ls="--", lw=1, label=f"p50 {p50:.0f} us")
    ax_bulk.axvline(p99, color="tab:red", ls="--", lw=1, label=f"p99 {p99:.0f} us")
    ax_bulk.set_xlim(edges[0], edges[-1])
    ax_bulk.set_xlabel("lateness [us]")
    ax_bulk.set_ylabel("periods in the bin [%]")
    below = cum[edges[0]] / n * 100
    beyond = (n - cum[edges[-1]]) / n * 100
    ax_bulk.set_title(f"bulk: {edges[0]} to {edges[-1]} us"
                      + (f" ({below:.3g} % under {edges[0]} us" if edges[0] else " (")
                      + f"{', ' if edges[0] else ''}{beyond:.2g} % beyond)", fontsize=9)
    ax_bulk.grid(True, which="both", alpha=0.3)
    ax_bulk.legend(loc="upper center", bbox_to_anchor=(0.5, -0.25), ncol=3, fontsize=8,
                   frameon=False)
    # Tail: the share of periods at least this late, on log axes.
    x = np.arange(1, len(counts))
    y = (n - cum[1:-1]) / n * 100                           # [%] at least x us late
    keep = y > 0
    if keep.any():
        ax_tail.step(x[keep], y[keep], where="post", color="tab:blue", label="measured")
        if hist.max_us >= HIST_BINS_US:
            ax_tail.plot([hist.max_us], [100.0 / n], "o", color="tab:blue", ms=4,
                         label=f"max {hist.max_us / 1000:.1f} ms")
        ax_tail.set_xscale("log")
        ax_tail.set_yscale("log")
        ax_tail.set_ylim(50.0 / n, 150.0)
    else:
        ax_tail.text(0.5, 0.5, "no period was late by 1 us or more\n(virtual clock: none is)",
                     ha="center", va="center", transform=ax_tail.transAxes)
    if period_us is not None:
        ax_tail.axvline(period_us, color="tab:red", ls=":", lw=1,
                        label=f"one period ({period_us:.0f} us)")
    ax_tail.set_xlabel("lateness [us]")
    ax_tail.set_ylabel("periods at least this late [%]")
    ax_tail.set_title(f"tail: p99.9 {p999:.0f} us, max {hist.max_us:.0f} us", fontsize=9)
    ax_tail.grid(True, which="both", alpha=0.3)
    if ax_tail.get_legend_handles_labels()[0]:
        ax_tail.legend(loc="upper center", bbox_to_anchor=(0.5, -0.25), ncol=2, fontsize=8,
                       frameon=False)


def envelope(t, y, columns: int = 1600):
    """``(t, y)`` cut to the min and max of each of ``columns`` slices, in time order:
    the same picture at plot resolution, drawn in a fraction of the time."""
    import numpy as np

    t, y = np.asarray(t), np.asarray(y)
    k = len(t) // columns
    if k < 4:
        return t, y
    n = k * columns
    ys = y[:n].reshape(columns, k)
    lo, hi = ys.argmin(axis=1), ys.argmax(axis=1)
    first, second = np.minimum(lo, hi), np.maximum(lo, hi)
    idx = (np.arange(columns) * k)[:, None] + np.stack([first, second], axis=1)
    idx = np.concatenate([idx.ravel(), np.arange(n, len(t))])
    return t[idx], y[idx]


def break_wraps(t, theta_deg):
    """``(t, theta_deg)`` with a NaN between two points where the angle wraps at +-180 deg
    (a jump of more than half a turn): the line breaks there instead of drawing a vertical
    stroke across the figure, and the angle stays within +-180 deg, where the limits are."""
    import numpy as np

    t, y = np.asarray(t, dtype=float), np.asarray(theta_deg, dtype=float)
    wraps = np.flatnonzero(np.abs(np.diff(y)) > 180.0) + 1
    return np.insert(t, wraps, np.nan), np.insert(y, wraps, np.nan)


def plot_log(path, hist: LatenessHistogram, stem, cfg: HilConfig | None = None,
             stop_reason: str | None = None) -> list[Path]:
    """PNGs of angle, position, control and lateness: ``<stem>_angle.png`` etc.

    The figures of :func:`log_figures`; returns the files written.
    """
    return [save(fig, Path(f"{stem}_{name}.png"), 100)
            for name, fig in log_figures(path, hist, cfg, stop_reason)]


PLOTS = ("angle", "position", "control", "lateness")     # log_figures' names, in order


def log_figures(path, hist: LatenessHistogram, cfg: HilConfig | None = None,
                stop_reason: str | None = None) -> list:
    """``[(name, Figure)]`` of angle, position, control and lateness of a run's log.

    Each has a title naming the run, axis labels with units and a legend below
    the axes; the time plots mark the hand-over to the FMU, the soft limits
    (cart) and the angle limit (pole, while balancing) of ``cfg``, and the
    amplifier's saturation (force); the lateness figure shows the bulk of the
    histogram and its tail (share of periods at least so late, log-log).
    """
    import numpy as np

    plt = pyplot()

    cfg = cfg or HilConfig()
    cols = read_log(path, ("t_sample", "mode", "theta", "x", "u_applied"))
    t = np.asarray(cols["t_sample"])
    t_hand = handover_time(cols)
    t_end = t[-1] if len(t) else cfg.duration
    run = (f"{cfg.preset_spec.name} on {cfg.rig}, {cfg.clock} clock, {cfg.rate:g} Hz"
           + (f"; stop: {stop_reason}" if stop_reason else ""))
    if len(run) > 110:
        run = run[:107] + "..."
    f_max = cfg.rig_params.max_force
    lim_deg, lim_x = cfg.angle_limit_deg, cfg.soft_limit_x
    plots = (
        ("angle", "Pole angle from upright", "theta [deg]", np.degrees(cols["theta"]),
         (lim_deg, f"angle limit +-{lim_deg:g} deg (while balancing)", True)),
        ("position", "Cart position", "x [m]", np.asarray(cols["x"]),
         (lim_x, f"soft limits +-{lim_x:.2f} m", False)),
        ("control", "Force on the cart (applied, after the DAC)", "u [N]",
         np.asarray(cols["u_applied"]), (f_max, f"amplifier saturation +-{f_max:.2f} N", False)),
    )
    out = []
    t_start = t[0] if len(t) else 0.0
    for name, title, ylabel, series, (limit, limit_label, from_handover) in plots:
        fig, ax = plt.subplots(figsize=(8, 4))
        drawn = envelope(t, series)
        if name == "angle":              # the swing-up turns the pole past +-180 deg
            drawn = break_wraps(*drawn)
        ax.plot(*drawn, lw=0.8, color="tab:blue", label=ylabel.split(" ")[0])
        if not from_handover or t_hand is not None:
            ax.hlines([-limit, limit], t_hand if from_handover else t_start, t_end,
                      colors="tab:red", linestyles="--", lw=1, label=limit_label)
        if t_hand is not None:
            ax.axvline(t_hand, color="tab:green", ls=":", lw=1.2,
                       label=f"hand-over to the FMU at t = {t_hand:.2f} s")
        ax.set_xlabel("t [s]")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{title}\n{run}", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3, fontsize=8,
                  frameon=False)
        # A fixed layout: tight_layout measures every point of the long lines (~0.3 s each).
        fig.subplots_adjust(left=0.1, right=0.97, top=0.86, bottom=0.25)
        out.append((name, fig))
    fig = plt.figure(figsize=(10, 4.2))
    fig.suptitle(f"Loop lateness (start of a period past its deadline), {hist.n} periods\n{run}",
                 fontsize=9)
    _lateness_panels(fig, hist, 1e6 / cfg.rate)
    fig.subplots_adjust(left=0.07, right=0.98, top=0.8, bottom=0.27, wspace=0.25)
    out.append(("lateness", fig))
    return out


__all__ = ["HilConfig", "run_hil", "controller_params", "SafeStop", "attack_note", "read_log",
           "plot_log", "break_wraps", "balanced_force", "force_line",
           "log_figures", "envelope", "progress_line", "handover_time", "LatenessHistogram",
           "RESULTS_DIR", "LOG_FIELDS", "summary_beside", "plot_path", "new_log_path", "MAX_RATE_HZ", "GIL_SWITCH_S"]
