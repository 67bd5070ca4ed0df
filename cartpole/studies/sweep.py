"""Robustness studies at scale: many co-simulations of the two FMUs on Dask.

A study is a list of runs, each a method and a point in the space of initial
angle, plant parameter errors and disturbance. Each run co-simulates the very
FMUs of ``dist/``; a run's plant differs from the controller's nominal model by
the parameter errors. The runs go to a ``dask.distributed`` cluster (a
``LocalCluster``, one worker process per core, by default); the FMU files
travel to the workers as bytes in a Dask worker plugin (:class:`FMUPlugin`: no
shared file system, and a restarted worker gets them too), and each worker
extracts and instantiates each FMU once and resets the instances between runs.

Results are appended to ``DIR/results.csv`` as runs finish; ``--resume`` skips
the runs already there. A row's axis values are checked against what the FMUs
really run, read back from them after initialization (a mismatch is an error). A failing run (FMU error, NaN, invalid
parameter) is a row with its reason, not the end of the study; a run that
finishes but loses the balance is a row with ``balanced = False``. A run whose
result was lost (cancelled, its worker gone) is submitted again, a bounded number
of times (:data:`RETRIES`); a run that kills every worker that tries it is a row
that says so.
"""
from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import signal
import sys
import tempfile
import threading
import time
from dataclasses import MISSING, asdict, dataclass, field
from dataclasses import fields as dataclass_fields
from pathlib import Path

import numpy as np

import controller
from tqdm import tqdm

from cartpole.cosim import paths
from cartpole.cosim.scratch import private_folder
from cartpole.results.columns import Column, Table, write_metadata
from cartpole.results.csvio import appender, read_rows, write_rows
from cartpole.results.outputs import check_folder, folder_lock, write_text
from cartpole.results.plotting import figure, pyplot, save
from cartpole.errors import InvalidValueError, RunError

__all__ = ["AXES", "AXIS_UNITS", "FMU_FILES", "RESULT_FIELDS", "SWEEP", "RETRIES", "FMUPlugin", "Study",
           "WorkerFMUs", "axes_that_ran", "axis_defaults", "bench", "case_for",
           "check_same_study", "check_workers", "done_runs", "local_cluster", "run_on_cluster", "plot_study",
           "read_results", "read_study_file", "run_one", "run_study", "score",
           "summarize"]

AXES = ("theta0_deg", "m_p_err_pct", "m_c_err_pct", "L_err_pct", "dist_amp", "dist_freq")
# The most runs one study may hold: its run list lives in memory (about 1 kB per run).
MAX_RUNS = 1_000_000
AXIS_UNITS = {"theta0_deg": "deg", "m_p_err_pct": "%", "m_c_err_pct": "%", "L_err_pct": "%",
              "dist_amp": "rad/s2 and m/s2", "dist_freq": "rad/s"}
FMU_FILES = (paths.FILES["controller"], paths.FILES["plant"])   # the workers' file names
RESULT_FIELDS = ("run", "method", *AXES, "ok", "balanced", "iae_x1", "iae_x3",
                 "max_abs_theta_deg", "max_abs_x_m", "final_theta_deg", "final_x_m", "reason")

_SWEEP = {
    "run": ("1", "run number within the study"),
    "method": ("", "control law"),
    "theta0_deg": "initial pole angle",
    "m_p_err_pct": "pole mass of the plant above the controller's model",
    "m_c_err_pct": "cart mass of the plant above the controller's model",
    "L_err_pct": "pole half length of the plant above the controller's model",
    "dist_amp": "amplitude of the disturbances d1 [rad/s2] and d2 [m/s2]",
    "dist_freq": "angular frequency of the disturbances, sin(dist_freq t)",
    "ok": ("", "True when the run finished (no invalid parameter, FMU error, non-finite "
               "result, or a run that killed its worker every time it was tried)"),
    "balanced": ("", "True when the run finished and |theta| and |x| stayed within the "
                     "study's limits over its last settle_s seconds (table.md says which)"),
    "iae_x1": ("deg s", "integral of |x1| over the run, x1 in degrees"),
    "iae_x3": ("m s", "integral of |x3| over the run"),
    "max_abs_theta_deg": ("deg", "largest |theta| over the run"),
    "max_abs_x_m": ("m", "largest |x| over the run"),
    "final_theta_deg": ("deg", "theta at the end of the run"),
    "final_x_m": ("m", "x at the end of the run"),
    "reason": ("", "why a run failed (empty when ok); \"the worker running it died N "
                   "times: ...\" for a run that killed its worker each of the N times it "
                   "was tried"),
}
SWEEP = Table(
    "sweep", "Robustness study, one row per run",
    "`cartpole sweep --out DIR`: `DIR/results.csv`, in the order the runs finish",
    tuple(Column(n, AXIS_UNITS[n], _SWEEP[n]) if n in AXIS_UNITS
          else Column(n, *_SWEEP[n]) for n in RESULT_FIELDS),
    "The axis values are what the FMUs ran, checked against their read-back "
    "parameters. A run whose result was lost (cancelled, its worker gone) more often "
    "than `cartpole.studies.sweep.RETRIES` allows has no row until `--resume` runs it.")


def axis_defaults() -> dict:
    """The axes' values in the paper's nominal case (the plant's nominal scenario)."""
    import plant

    nominal = plant.scenario("nominal")
    return {"theta0_deg": math.degrees(nominal.x0[0]), "m_p_err_pct": 0.0, "m_c_err_pct": 0.0,
            "L_err_pct": 0.0, "dist_amp": nominal.perturbation.d1_amp,
            "dist_freq": nominal.perturbation.d_freq}


@dataclass
class Study:
    """A robustness study.

    Parameters
    ----------
    methods : list of str
    grid : dict
        Axis -> list of values; the study is their product (with ``samples = 0``).
    ranges : dict
        Axis -> ``[low, high]``; with ``samples > 0`` the study draws that many
        points uniformly (seeded), per method.
    samples : int
    seed : int
    horizon : float
        Stop time of each run [s].
    theta_tol_deg, x_limit, settle_s : float
        Balanced: the run finished with finite values, and ``|theta| <
        theta_tol_deg`` and ``|x| < x_limit`` over its last ``settle_s``
        seconds. The default 10 deg lies above the perturbed equilibria the
        paper's own cases settle at (1.8 to 3.5 deg nominal, 3.8 to 4.5 deg
        robust, every method), so the paper's cases count as balanced.
    """

    # Default: the paper's four (the LQR baseline, "lqr", when asked for).
    methods: list = field(default_factory=lambda: list(controller.PAPER_METHODS))
    grid: dict = field(default_factory=dict)
    ranges: dict = field(default_factory=dict)
    samples: int = 0
    seed: int = 0
    horizon: float = 10.0
    theta_tol_deg: float = 10.0
    x_limit: float = 10.0
    settle_s: float = 2.0

    def __post_init__(self):
        for name, kind in _FIELD_TYPES.items():
            value = getattr(self, name)
            ok = isinstance(value, {float: (float, int), list: (list, tuple)}.get(kind, kind))
            if not ok or isinstance(value, bool):
                raise InvalidValueError(f"{name}={value!r} is not allowed: give "
                                        f"{_TYPE_WORDS[kind]}")
        for m in self.methods:
            if m not in controller.METHODS:
                raise InvalidValueError(f"method {m!r} is not allowed: choose from "
                                 f"{', '.join(controller.METHODS)}")
        for axis in list(self.grid) + list(self.ranges):
            if axis not in AXES:
                raise InvalidValueError(f"axis {axis!r} is not allowed: choose from {', '.join(AXES)}")
        for axis, values in self.grid.items():
            if not isinstance(values, (list, tuple)):
                raise InvalidValueError(f"grid {axis}={values!r} is not allowed: give a list of "
                                 "finite numbers")
            if not values:
                raise InvalidValueError(f"grid of {axis} is empty: give at least one value")
            for v in values:
                if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v)):
                    raise InvalidValueError(f"grid value {axis}={v!r} is not allowed: it must be a "
                                     "finite number")
        for axis, r in self.ranges.items():
            if not isinstance(r, (list, tuple)) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                       and math.isfinite(v) for v in r):
                raise InvalidValueError(f"range of {axis}={r!r} is not allowed: give two finite "
                                 "numbers")
            if len(r) != 2 or not r[0] <= r[1]:
                raise InvalidValueError(f"range of {axis}={r!r} is not allowed: give [low, high]")
        if isinstance(self.samples, bool) or not isinstance(self.samples, int):
            raise InvalidValueError(f"samples={self.samples!r} is not allowed: give a whole number "
                             ">= 0")
        if self.samples < 0 or (self.samples and self.grid):
            raise InvalidValueError("give either a grid or samples > 0 with ranges, not both")
        if self.ranges and not self.samples:
            raise InvalidValueError("ranges need samples > 0 (random points per method)")
        if self.samples and not self.ranges:
            raise InvalidValueError(f"samples={self.samples} needs at least one range to draw from")
        if not self.methods or len(set(self.methods)) < len(self.methods):
            raise InvalidValueError(f"methods={self.methods!r} is not allowed: give each method once")
        points = self.samples or math.prod(len(v) for v in self.grid.values())
        if len(self.methods) * points > MAX_RUNS:
            raise InvalidValueError(f"the study has {len(self.methods)} x {points} = "
                             f"{len(self.methods) * points} runs: at most {MAX_RUNS} are allowed "
                             "(split it into several studies)")
        if isinstance(self.seed, bool) or not (isinstance(self.seed, int) and self.seed >= 0):
            raise InvalidValueError(f"seed={self.seed!r} is not allowed: give a whole number >= 0")
        for name in ("theta_tol_deg", "x_limit"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise InvalidValueError(f"{name}={v!r} is not allowed: it must be a finite number > 0")
        if not (self.horizon > self.settle_s > 0):
            raise InvalidValueError(f"horizon={self.horizon!r} and settle_s={self.settle_s!r} are not "
                             "allowed: they need horizon > settle_s > 0")
        from cartpole.cosim.case import Case

        try:
            Case(stop_time=self.horizon)     # each run's stop time, in whole steps
        except ValueError as exc:
            raise InvalidValueError(f"horizon: {exc}") from None

    def criterion(self) -> str:
        """What "balanced" means in this study, in words."""
        return (f"balanced: the run finished with finite values and |theta| < "
                f"{self.theta_tol_deg:g} deg and |x| < {self.x_limit:g} m over its last "
                f"{self.settle_s:g} s")

    @classmethod
    def from_file(cls, path) -> "Study":
        """Read a study from a TOML file (keys as the fields of :class:`Study`): see
        :func:`read_study_file`."""
        return cls(**read_study_file(path))

    def runs(self) -> list[dict]:
        """Every run, in a fixed order: ``{"run", "method", <axes>}``."""
        points = []
        if self.samples:
            rng = np.random.default_rng(self.seed)
            for _ in range(self.samples):
                points.append({a: float(rng.uniform(*self.ranges[a])) for a in self.ranges})
        else:
            axes = list(self.grid)
            points = [dict(zip(axes, values)) for values in
                      itertools.product(*(self.grid[a] for a in axes))] or [{}]
        out = []
        defaults = axis_defaults()
        for method in self.methods:
            for p in points:
                run = {"method": method, **defaults, **{k: float(v) for k, v in p.items()}}
                run["run"] = len(out)
                out.append(run)
        return out


# What each field of a Study holds, the type of its default (an int is a float too, a
# tuple a list, a bool neither).
_FIELD_TYPES = {f.name: type(f.default if f.default is not MISSING else f.default_factory())
                for f in dataclass_fields(Study)}
_TYPE_WORDS = {list: "a list", dict: "a table", int: "an integer", float: "a number"}


def read_study_file(path, name: str = "study file") -> dict:
    """The fields of a study TOML file, unchecked but for their names.

    Raises InvalidValueError naming ``name`` (e.g. ``"--study"``) and the path when the
    file cannot be read as TOML (:func:`cartpole.hil.rigfile.read_toml`: missing, no regular
    file, nested too deeply, ...), is empty, or holds a key that is not a field of
    :class:`Study`; the values are :class:`Study`'s to check.
    """
    from cartpole.hil.rigfile import read_toml

    data = read_toml(path, name)
    if not data:                         # an empty file would run the default study
        raise InvalidValueError(f"{name} {str(path)!r} is empty: give the study's fields "
                                f"({', '.join(_FIELD_TYPES)}); without --study the options "
                                "define it")
    for key in data:
        if key not in _FIELD_TYPES:
            raise InvalidValueError(f"{name} {str(path)!r}: key {key!r} is not allowed: "
                                    f"choose from {', '.join(_FIELD_TYPES)}")
    return data


_ERRORS = {"m_p": "m_p_err_pct", "m_c": "m_c_err_pct", "L": "L_err_pct"}


def case_for(run: dict, horizon: float):
    """The co-simulation case of one run (raises ValueError for invalid values).

    The plant's masses and length differ from the controller's nominal model
    by the run's errors; the rest is the nominal scenario with the run's
    initial angle and disturbance, every value used as given (0 included).
    """
    import plant as plant_model

    from cartpole.cosim.case import Case

    nominal = plant_model.CartPoleParams()       # the nominal plant, the controller's model
    plant = {name: getattr(nominal, name) * (1.0 + run[axis] / 100.0)
             for name, axis in _ERRORS.items()}
    plant.update(theta0=math.radians(run["theta0_deg"]), d1_amp=run["dist_amp"],
                 d2_amp=run["dist_amp"], d_freq=run["dist_freq"])
    return Case(run["method"], "nominal", stop_time=horizon, plant=plant)


def _check_axes(row: dict, ran: dict) -> None:
    """The row's axis values are what the FMUs run (to rounding of deg/rad and %), or raise."""
    for axis, value in ran.items():
        if not math.isclose(value, row[axis], rel_tol=1e-12, abs_tol=1e-12):
            raise RunError(f"{axis}: the study asked for {row[axis]!r}, the FMUs run "
                               f"{value!r}")


def axes_that_ran(parameters: dict) -> dict:
    """The axis values of a run from its FMUs' parameters as read back after initialization."""
    ctrl, plnt = parameters["controller"], parameters["plant"]
    if plnt["d1_amp"] != plnt["d2_amp"]:
        raise InvalidValueError(f"d1_amp={plnt['d1_amp']!r} and d2_amp={plnt['d2_amp']!r} differ: "
                         "dist_amp sets both")
    out = {f"{name}_err_pct": (plnt[name] / ctrl[name] - 1.0) * 100.0 for name in _ERRORS}
    out.update(theta0_deg=math.degrees(plnt["theta0"]), dist_amp=plnt["d1_amp"],
               dist_freq=plnt["d_freq"])
    return out


def score(result, study: Study) -> dict:
    theta = np.degrees(result["theta"])
    x = result["x"]
    late = result["t"] >= result["t"][-1] - study.settle_s
    from cartpole.results.records import indices
    idx = indices(result)
    finite = bool(np.isfinite(result.view("f8")).all())
    balanced = finite and bool(np.all(np.abs(theta[late]) < study.theta_tol_deg)
                               and np.all(np.abs(x[late]) < study.x_limit))
    return {"ok": True, "balanced": balanced, "iae_x1": idx["iae_x1"], "iae_x3": idx["iae_x3"],
            "max_abs_theta_deg": float(np.abs(theta).max()),
            "max_abs_x_m": float(np.abs(x).max()), "final_theta_deg": float(theta[-1]),
            "final_x_m": float(x[-1]), "reason": "" if finite else "non-finite result"}


# ---- worker side ------------------------------------------------------------

class WorkerFMUs:
    """One process's copies of the two FMU files and its instances of them.

    The files go into a private folder this object creates (``mkdtemp``: mode 0700, a name
    nobody can guess), and a copy is loaded only while its bytes are still the ones given:
    nothing another local user planted is ever loaded. Instances are made when a run needs
    one and none is free, and reset between runs (one per thread that runs at once).
    :meth:`close` (or leaving a ``with`` block) closes them and deletes the folder; called
    while a run uses them, it leaves that to the end of the run.

    Parameters
    ----------
    blobs : dict
        ``{"CartPoleController.fmu": bytes, "CartPolePlant.fmu": bytes}``, or the controller's
        alone (a study of the HIL master on the sim rig).
    """

    def __init__(self, blobs: dict):
        import threading

        self.blobs = {name: blobs[name] for name in FMU_FILES if name in blobs}
        self.folder: Path | None = None
        self._lock = threading.Lock()
        self._free: list = []             # instances no run is using
        self._busy = 0                    # runs using an instance now
        self._closed = self._released = False

    def paths(self) -> tuple[str, ...]:
        """The controller's and the plant's FMU file (those given), written (again) if not
        as given."""
        with self._lock:
            if self._closed:
                raise RunError("the worker's FMUs are closed: it is shutting down")
            if self.folder is None:
                self.folder = Path(private_folder("cartpole_sweep_"))
            paths = []
            for name in self.blobs:
                path = self.folder / name
                if not (path.is_file() and path.read_bytes() == self.blobs[name]):
                    tmp = path.with_suffix(".part")
                    tmp.write_bytes(self.blobs[name])
                    tmp.replace(path)
                paths.append(str(path))
        return tuple(paths)

    @contextlib.contextmanager
    def simulation(self, case):
        """Instances of the two FMUs for ``case`` (reset, or made), this run's alone."""
        from cartpole.cosim.master import CoSimulation

        with self._lock:
            if self._closed:
                raise RunError("the worker's FMUs are closed: it is shutting down")
            sim = self._free.pop() if self._free else None
            self._busy += 1
        try:
            if sim is not None:
                try:
                    sim.reset(case)
                except Exception:
                    _close_quietly(sim)            # unusable: start afresh
                    sim = None
            if sim is None:
                sim = CoSimulation(case, *self.paths())
            yield sim
        finally:
            with self._lock:
                self._busy -= 1
                if sim is not None:
                    self._free.append(sim)
                last = self._closed and not self._busy
            if last:
                self._release()

    def close(self) -> None:
        """Close the instances and delete the FMU copies, now or when the last run ends."""
        with self._lock:
            self._closed = True
            idle = not self._busy
        if idle:
            self._release()

    def _release(self) -> None:
        import shutil

        with self._lock:
            if self._released:
                return
            self._released = True
            sims, self._free = self._free, []
            folder, self.folder = self.folder, None
        for sim in sims:
            _close_quietly(sim)
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _close_quietly(sim) -> None:
    try:
        sim.close()
    except Exception:
        pass


def _failed(row: dict, reason: str) -> dict:
    row.update({"ok": False, "balanced": False, "iae_x1": math.nan, "iae_x3": math.nan,
                "max_abs_theta_deg": math.nan, "max_abs_x_m": math.nan,
                "final_theta_deg": math.nan, "final_x_m": math.nan, "reason": reason[:500]})
    return row


def _reason(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def run_one(run: dict, study_dict: dict, fmus: WorkerFMUs) -> dict:
    """One run with ``fmus`` (its instances reset): the scored row; never raises."""
    study = Study(**study_dict)
    row = {k: run[k] for k in ("run", "method", *AXES)}
    try:
        case = case_for(run, study.horizon)
    except ValueError as exc:                      # an invalid parameter: recorded
        return _failed(row, _reason(exc))
    try:
        with fmus.simulation(case) as sim:
            _check_axes(row, axes_that_ran(sim.parameters()))
            sim.run()
            row.update(score(sim.result(), study))
    except Exception as exc:                       # an FMU error, a fault: recorded
        return _failed(row, _reason(exc))
    return row


def _make_plugin_class():
    from distributed import WorkerPlugin

    class FMUPlugin(WorkerPlugin):
        """A Dask worker plugin that gives each worker its own :class:`WorkerFMUs`.

        Every worker gets one when the plugin is registered, and so does every worker that
        joins later, a restarted one included; the worker closes them when it ends or the
        plugin is removed. The FMU bytes stay with the plugin in the scheduler: a worker
        that dies takes nothing with it that another run needs (scattered data would be
        lost with it, and every run depending on it cancelled).

        Parameters
        ----------
        blobs : dict
            ``{"CartPoleController.fmu": bytes, "CartPolePlant.fmu": bytes}``.
        """

        def __init__(self, blobs: dict):
            import uuid

            self.blobs = {n: blobs[n] for n in FMU_FILES if n in blobs}
            # One name per study: studies sharing a cluster never replace or remove
            # each other's plugin.
            self.name = f"cartpole-sweep-fmus-{uuid.uuid4().hex}"
            self.fmus = None

        def setup(self, worker):
            self.fmus = WorkerFMUs(self.blobs)

        def teardown(self, worker):
            if self.fmus is not None:
                self.fmus.close()

    FMUPlugin.__module__, FMUPlugin.__qualname__ = __name__, "FMUPlugin"
    return FMUPlugin


def __getattr__(name):
    # FMUPlugin subclasses distributed.WorkerPlugin, made on first use: importing
    # distributed takes 0.3 s that the commands other than sweep need not pay. Cached as
    # a module attribute, so pickle finds it by name on the workers.
    if name == "FMUPlugin":
        globals()[name] = _make_plugin_class()
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _new_plugin(blobs: dict):
    return __getattr__("FMUPlugin")(blobs)


SWEEP_TASK = ("cartpole.studies.sweep", "run_one")
"""A sweep's task on the workers, by module and name (looked up when it runs, so a
worker's own start-up hook can wrap it)."""


def _run_on_worker(run: dict, study_dict: dict, plugin: str, task=SWEEP_TASK) -> dict:
    """A task: ``task`` (``(module, name)``, default :func:`run_one`) with this worker's
    FMUs of the plugin named ``plugin``."""
    import importlib

    from distributed import get_worker

    function = getattr(importlib.import_module(task[0]), task[1])
    return function(run, study_dict, get_worker().plugins[plugin].fmus)


# ---- client side ------------------------------------------------------------

def local_cluster(workers: int | None = None):
    """A LocalCluster of one single-threaded worker process per core, on loopback only.

    The workers' statistical profiler is off: it samples the running task's stack every
    10 ms under the GIL and cost about 10 % of a run's CPU time here.
    """
    import dask
    from dask.distributed import LocalCluster

    with dask.config.set({"distributed.worker.profile.enabled": False}):
        # Loopback only: the scheduler, the workers and the dashboard take commands from
        # whoever reaches them, so nothing listens beyond this machine.
        return LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                            processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0")


def _ignore_interrupts_plugin():
    """A worker plugin for our own LocalCluster's workers: they ignore SIGINT. A terminal's
    Ctrl-C reaches the whole process group, and only the command should act on it (by
    closing the cluster), not every worker with its traceback. A plugin, so that a
    restarted worker ignores it too."""
    from dask.distributed import WorkerPlugin

    class IgnoreInterrupts(WorkerPlugin):
        name = "cartpole-ignore-sigint"

        def setup(self, worker):
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, signal.SIG_IGN)

    return IgnoreInterrupts()


def check_same_study(path: Path, study_dict: dict) -> None:
    """Refuse to resume a study that differs in anything (a result would change)."""
    if not path.exists():
        return
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InvalidValueError(f"{path} cannot be read ({exc}): use another --out or drop "
                         "--resume") from None
    now = json.loads(json.dumps(study_dict))
    differ = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
    if differ:
        raise InvalidValueError(f"{path.parent} holds a study that differs in {', '.join(differ)}: "
                         "resuming would mix results; use another --out or drop --resume")


def done_runs(path: Path, runs: list[dict], fields=RESULT_FIELDS, names=("method",),
              numbers=AXES) -> set[int]:
    """The runs already in ``path``, each checked to be the run of that number in ``runs``
    (the same ``names``, the same ``numbers`` to 1e-12); rewrites ``path`` (columns
    ``fields``) without a torn last line (a crash mid-write)."""
    if not path.exists():
        return set()
    by_id = {r["run"]: r for r in runs}
    done, kept = set(), []
    for row in read_rows(path):                    # a torn line is not read: run it again
        try:
            run = by_id[int(row["run"])]
            same = all(row[k] == str(run[k]) for k in names) and all(
                math.isclose(float(row[a]), run[a], rel_tol=1e-12, abs_tol=1e-12)
                for a in numbers)
        except (KeyError, ValueError):
            same = False
        if not same:
            raise InvalidValueError(f"{path} holds a different study (run {row.get('run')}); "
                             "use another --out or drop --resume")
        if run["run"] not in done:
            done.add(run["run"])
            kept.append(row)
    write_rows(path, fields, kept, atomic=True)   # a failure leaves it as it was
    return done


RETRIES = 3
"""How many times a run whose result was lost is submitted again (so at most 1 + 3 tries)."""


def _dead_worker_reason(exc) -> str:
    n = exc.allowed_failures + 1
    try:
        last = f"; the last was {exc.last_worker.address}"
    except AttributeError:
        last = ""
    return (f"the worker running it died {n} times: each of the {n} worker processes that "
            "ran it ended while running it (a crash, e.g. in an FMU, or out of memory; "
            f"Dask's KilledWorker after distributed.scheduler.allowed-failures){last}")


def _check_request(map_axes, workers, controller_fmu, plant_fmu) -> None:
    """Refuse what would stop the study later, before anything is written."""
    from cartpole.cosim.describe import check_fmu

    for a in map_axes or ():
        if a not in AXES:
            raise InvalidValueError(f"map axis {a!r} is not allowed: choose from {', '.join(AXES)}")
    if map_axes is not None and len(map_axes) != 2:
        raise InvalidValueError(f"map axes {','.join(map_axes)!r} are not allowed: give two axes")
    check_fmu(controller_fmu, "controller")
    check_fmu(plant_fmu, "plant")
    check_workers(workers)


def check_workers(workers, option: str | None = None) -> None:
    """Refuse a number of local worker processes this machine cannot take; the message names
    ``option`` (a CLI flag) when given, else the ``workers`` argument."""
    most = 4 * (os.cpu_count() or 1)
    if workers is not None and not (isinstance(workers, int) and 1 <= workers <= most):
        what = f"{option} {workers}" if option else f"workers={workers!r}"
        raise InvalidValueError(f"{what} is not allowed: give 1 to {most} (4 per core "
                         "here); for more, start workers on other machines and use a scheduler")


def _connect(scheduler: str | None, workers: int | None):
    """``(client, cluster)``: of ``scheduler``, or of a new LocalCluster (then ``cluster``)."""
    from dask.distributed import Client

    cluster = None
    try:                                  # a scheduler that cannot be reached: nothing written
        if scheduler:
            return Client(scheduler, timeout="10s"), None
        cluster = local_cluster(workers)
        client = Client(cluster)
        client.register_plugin(_ignore_interrupts_plugin())
        return client, cluster
    except (OSError, ValueError, TimeoutError) as exc:
        if cluster is not None:
            cluster.close()
        raise RunError(f"scheduler={scheduler!r} cannot be used: {exc}") from None


def _quiet_heartbeats() -> None:
    """On a worker of our own LocalCluster that is about to close: a heartbeat that meets the
    closing scheduler is not an error worth a traceback on the user's terminal."""
    import logging

    logging.getLogger("distributed.worker").setLevel(logging.CRITICAL)


def _disconnect(client, cluster, plugin) -> None:
    if cluster is None:                   # a shared cluster's workers free the FMUs now
        try:
            client.unregister_worker_plugin(plugin.name)
        except Exception:
            pass
    else:
        try:
            client.run(_quiet_heartbeats)
        except Exception:
            pass
    client.close()
    if cluster is not None:
        cluster.close()


class _Flight:
    """The runs of a study on a cluster: at most one per thread in flight, a lost one again.

    One run per thread: a run waiting on a worker would be blamed (and eventually failed
    as KilledWorker) if the run there crashed the worker.
    """

    def __init__(self, client, todo: list[dict], study_dict: dict, plugin, task=SWEEP_TASK,
                 failed=None):
        from dask.distributed import as_completed

        self.client, self.plugin, self.study_dict = client, plugin, study_dict
        self.task = task
        # The row of a run that killed every worker that tried it.
        self.failed = failed or (lambda run, reason: _failed(
            {k: run[k] for k in ("run", "method", *AXES)}, reason))
        self.waiting = list(reversed(todo))       # popped from the end: in study order
        self.tries = dict.fromkeys((r["run"] for r in todo), 0)
        self.in_flight = {}
        self.finished = as_completed()
        self.left: dict[int, str] = {}            # run -> why its result was lost, the last time

    def submit(self) -> None:
        room = max(1, sum(self.client.nthreads().values())) - len(self.in_flight)
        while self.waiting and room > 0:
            run = self.waiting.pop()
            self.tries[run["run"]] += 1
            future = self.client.submit(_run_on_worker, run, self.study_dict, self.plugin.name,
                                        self.task, pure=False)
            self.in_flight[future] = run
            self.finished.add(future)
            room -= 1

    def rows(self):
        """Each run's row as it finishes (a lost run is submitted again, not yielded)."""
        from distributed.scheduler import KilledWorker

        self.submit()
        for future in self.finished:
            run = self.in_flight.pop(future)
            try:
                row = future.result()
            except KilledWorker as exc:        # the run itself kills its worker
                row = self.failed(run, _dead_worker_reason(exc))
            except Exception as exc:           # lost, not failed: run_one never raises
                row = None
                if self.tries[run["run"]] <= RETRIES:
                    self.waiting.append(run)
                else:
                    self.left[run["run"]] = _reason(exc)
            future.release()
            if row is not None:
                yield row
            self.submit()


def _say_left(left: dict, n_runs: int) -> None:
    last = left[max(left)]
    print(f"{len(left)} run{'s' * (len(left) > 1)} of {n_runs} not done: "
          f"{'their results were' if len(left) > 1 else 'its result was'} lost "
          f"{1 + RETRIES} times (cancelled or a worker gone; last: {last[:200]}); "
          "they are not in results.csv: the same study with --resume (resume=True) runs "
          "them", file=sys.stderr)


def run_study(study: Study, out, workers: int | None = None, scheduler: str | None = None,
              resume: bool = False, controller_fmu=paths.CONTROLLER_FMU,
              plant_fmu=paths.PLANT_FMU, progress=True, map_axes=None,
              command: str = "cartpole sweep") -> dict:
    """Run ``study`` into ``out``; returns the summary table. ``command``: what its results
    page ``out/sweep.md`` says made it.

    A run's own failure is a row with its reason: whatever :func:`run_one` records, or a
    run that killed every worker process that tried it (Dask's ``KilledWorker``). A run
    whose result was lost for any other reason (cancelled, its worker gone while it
    waited) is not a failure: it is submitted again, up to :data:`RETRIES` times, and if
    still lost it is left out of ``results.csv`` (``resume=True`` runs it) and a line on
    stderr says how many runs are left. At most as many runs are in flight as the cluster
    has threads, so a worker that dies was running only the run that killed it.
    """
    out = Path(out)
    _check_request(map_axes, workers, controller_fmu, plant_fmu)
    check_folder(out, "out")
    with folder_lock(out, "out"):        # the runs and the pages: one study at a time
        run_on_cluster(study.runs(), asdict(study), out, RESULT_FIELDS,
                       dict(zip(FMU_FILES, (controller_fmu, plant_fmu))),
                       workers=workers, scheduler=scheduler, resume=resume,
                       progress=progress, desc="sweep")
        return summarize(out, study, map_axes, command)


def run_on_cluster(runs: list[dict], study_dict: dict, out: Path, fields, fmu_files: dict,
                   *, workers=None, scheduler=None, resume=False, progress=True,
                   desc="sweep", task=SWEEP_TASK, failed=None, names=("method",),
                   numbers=AXES) -> None:
    """Run ``runs`` on Dask into ``out/results.csv`` (columns ``fields``), as they finish.

    The engine of every study: ``out/study.json`` records ``study_dict``; with
    ``resume`` a different study there is refused, and the runs already in
    ``results.csv`` (:func:`done_runs`, matched by ``names`` and ``numbers``) are
    skipped. Each run is ``task`` (``(module, name)`` of a function ``(run,
    study_dict, fmus) -> row`` that never raises) on a worker, with that worker's
    :class:`WorkerFMUs` of ``fmu_files`` (:data:`FMU_FILES` names -> paths: both, or the
    controller's alone); ``failed(run, reason)`` is the row of
    a run that killed every worker that tried it. A lost result is submitted again
    (:data:`RETRIES`); what is still lost is left out and said on stderr.
    """
    blobs = {name: Path(path).read_bytes() for name, path in fmu_files.items()}
    # Before a cluster starts (it would be left running): the folder by the output policy,
    # then this process's, for the study's life (a second study there is refused at once).
    check_folder(out, "out")
    with folder_lock(out, "out"):
        _run_locked(runs, study_dict, out, fields, blobs, workers=workers,
                    scheduler=scheduler, resume=resume, progress=progress, desc=desc,
                    task=task, failed=failed, names=names, numbers=numbers)


def _run_locked(runs, study_dict, out, fields, blobs, *, workers, scheduler, resume, progress,
                desc, task, failed, names, numbers) -> None:
    """:func:`run_on_cluster` once ``out`` is checked and locked."""
    results = out / "results.csv"
    if resume:
        check_same_study(out / "study.json", study_dict)
    done = done_runs(results, runs, fields, names, numbers) if resume else set()
    todo = [r for r in runs if r["run"] not in done]
    if not todo:                          # resumed with nothing left: no cluster needed
        return
    client, cluster = _connect(scheduler, workers)
    bar = tqdm(total=len(runs), initial=len(done), unit="run", desc=desc,
               disable=not progress, file=sys.stderr)
    plugin = _new_plugin(blobs)
    try:
        out.mkdir(parents=True, exist_ok=True)      # only once the study can start
        if not resume and results.exists():
            results.unlink()
        write_text(out / "study.json", json.dumps(study_dict, indent=2))
        client.register_plugin(plugin)
        flight = _Flight(client, todo, study_dict, plugin, task, failed)
        with appender(results, fields) as add:
            for row in flight.rows():
                add(row)
                bar.update()
    except KeyboardInterrupt:
        # Interrupted: the cluster's shutdown of cancelled runs is expected, not news.
        import logging
        for name in ("distributed", "tornado"):     # tornado logs Dask's cancelled callbacks
            logging.getLogger(name).setLevel(logging.CRITICAL)
        raise
    finally:
        bar.close()
        _disconnect(client, cluster, plugin)
    if flight.left:
        _say_left(flight.left, len(runs))


# How the cells of results.csv read back; method and reason stay strings.
_RESULT_TYPES = {"run": int, "ok": lambda c: c == "True", "balanced": lambda c: c == "True",
                 **{k: float for k in RESULT_FIELDS if k not in ("run", "method", "ok",
                                                                 "balanced", "reason")}}


def read_results(path) -> list[dict]:
    """The rows of a study's ``results.csv``, typed, in the order of their runs."""
    return sorted(read_rows(path, _RESULT_TYPES), key=lambda r: r["run"])


def summarize(out, study: Study, map_axes=None, command: str = "cartpole sweep") -> dict:
    """The table per method as Markdown (``table.md``; with the command, the study and the
    machine, the results page ``sweep.md``), and the plots.

    Per method: ``runs``; ``errors``, the runs that did not finish (invalid
    parameter, FMU error, non-finite result, dead worker); ``not_balanced``,
    the runs that finished but fail :meth:`Study.criterion`; ``balanced_rate``
    of all runs; quantiles of the IAE of ``x1`` over the finished runs.
    """
    out = Path(out)
    rows = read_results(out / "results.csv")
    table = {}
    for m in study.methods:
        mine = [r for r in rows if r["method"] == m]
        iae = np.array([r["iae_x1"] for r in mine if r["ok"]])
        q = np.quantile(iae, [0.1, 0.5, 0.9]) if len(iae) else [math.nan] * 3
        balanced = sum(r["balanced"] for r in mine)
        errors = sum(not r["ok"] for r in mine)
        table[m] = {"runs": len(mine), "errors": errors,
                    "not_balanced": len(mine) - errors - balanced, "balanced": balanced,
                    "balanced_rate": balanced / len(mine) if mine else math.nan,
                    "iae_x1_p10": float(q[0]), "iae_x1_p50": float(q[1]),
                    "iae_x1_p90": float(q[2])}
    lines = [f"{study.criterion()[0].upper()}{study.criterion()[1:]}; errors: runs that did "
             "not finish (see `reason` in results.csv). IAE of x1 [deg s] over the finished "
             "runs.", "",
             "| method | runs | errors | not balanced | balanced | balanced rate | "
             "IAE x1 p10 | p50 | p90 |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for m, t in table.items():
        lines.append(f"| {m} | {t['runs']} | {t['errors']} | {t['not_balanced']} | "
                     f"{t['balanced']} | {t['balanced_rate']:.3f} | {t['iae_x1_p10']:.3f} | "
                     f"{t['iae_x1_p50']:.3f} | {t['iae_x1_p90']:.3f} |")
    write_text(out / "table.md", "\n".join(lines) + "\n")
    from cartpole.results.outputs import page_header
    write_text(out / "sweep.md", page_header(command, "DIR/sweep.md") + "\n# Sweep: "
               f"{', '.join(study.methods)}\n\n{len(rows)} runs of {study.horizon:g} s through "
               "the FMUs over "
               + ", ".join([f"`{k}` {v}" for k, v in study.grid.items()]
                           + [f"`{k}` drawn from {v[0]:g} to {v[1]:g}"
                              for k, v in study.ranges.items()])
               + (f" ({study.samples} points per method, seed {study.seed})"
                  if study.samples else "") + ". "
               + "\n".join(lines) + "\n\nThe outcome of each run over two axes: "
               "`DIR/success_map.png`; the IAE's distribution: `DIR/iae_distribution.png`.\n")
    write_metadata(out, {"results.csv": SWEEP})    # the columns' units, CSVW
    plot_study(rows, study, out, map_axes)
    return table


def _axis_label(axis: str) -> str:
    return f"{axis} [{AXIS_UNITS[axis]}]"


OUTCOMES = (("balanced", "tab:green", "o"), ("not balanced", "tab:red", "o"),
            ("error", "black", "x"))


def _outcome(row) -> str:
    return "error" if not row["ok"] else "balanced" if row["balanced"] else "not balanced"


def plot_study(rows, study: Study, out: Path, map_axes=None) -> None:
    """``success_map.png`` (the outcome of every run over two axes, a panel per method; with
    fewer varied axes, one panel with a row per method) and ``iae_distribution.png``."""
    plt = pyplot()
    varied = [a for a in AXES if len({r[a] for r in rows}) > 1]
    axes = list(map_axes or varied[:2])
    hidden = [a for a in varied if a not in axes]
    note = (f"\n{', '.join(hidden)} also vary{'s' if len(hidden) == 1 else ''}, not "
            "shown: runs that differ only there overlay" if hidden else "")

    def counts(mine):
        return ", ".join(f"{sum(_outcome(r) == o for r in mine)} {o}{'s' * (o == 'error')}"
                         for o, _, _ in OUTCOMES)

    if len(axes) == 2:
        n = len(study.methods)
        fig, grid = plt.subplots(1, n, figsize=(3.6 * n + 0.6, 4.0), squeeze=False,
                                 sharex=True, sharey=True)
        for ax, m in zip(grid[0], study.methods):
            mine = [r for r in rows if r["method"] == m]
            for outcome, color, marker in OUTCOMES:
                pts = [(r[axes[0]], r[axes[1]]) for r in mine if _outcome(r) == outcome]
                ax.scatter(*(zip(*pts) if pts else ([], [])), c=color, s=14, marker=marker,
                           label=outcome)
            ax.set_title(f"{m.upper()}\n{counts(mine)}", fontsize=9)
            ax.set_xlabel(_axis_label(axes[0]))
            ax.grid(alpha=0.3)
        grid[0][0].set_ylabel(_axis_label(axes[1]))
        first = grid[0][0]
    else:                                 # one axis varies, or none: the methods as rows
        fig, first = plt.subplots(figsize=(8.0, 1.2 + 0.5 * len(study.methods)))
        for outcome, color, marker in OUTCOMES:
            pts = [(r[axes[0]] if axes else r["run"], study.methods.index(r["method"]))
                   for r in rows if _outcome(r) == outcome]
            first.scatter(*(zip(*pts) if pts else ([], [])), c=color, s=18, marker=marker,
                          label=outcome)
        first.set_yticks(range(len(study.methods)),
                         [f"{m.upper()}: {counts([r for r in rows if r['method'] == m])}"
                          for m in study.methods], fontsize=8)
        first.set_ylim(-0.5, len(study.methods) - 0.5)
        first.set_xlabel(_axis_label(axes[0]) if axes else "run [number]")
        first.set_ylabel("method [-]")
        first.set_title("no axis varies: one point per run" if not axes else
                        f"only {axes[0]} varies", fontsize=9)
        first.grid(alpha=0.3)
    handles, labels = first.get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.suptitle(f"Outcome of each run; {study.criterion()}{note}", fontsize=9)
    fig.tight_layout(rect=(0, 0.1 if len(axes) < 2 else 0.07, 1, 1))
    save(fig, out / "success_map.png", 100)
    with figure(out / "iae_distribution.png", 100, figsize=(8.5, 3.8),
                layout="constrained") as (fig, ax):
        _plot_iae(rows, study, fig, ax)


def _plot_iae(rows, study: Study, fig, ax) -> None:
    """The histogram of the IAE of x1 over the finished runs, per method."""
    finished = {m: [r["iae_x1"] for r in rows if r["method"] == m and r["ok"]
                    and math.isfinite(r["iae_x1"])] for m in study.methods}
    every = [v for values in finished.values() for v in values]
    try:                                  # one set of bins for every method
        edges = np.histogram_bin_edges(every, bins=30) if every else 30
    except ValueError:                    # a range too narrow for 30 bins of its magnitude
        edges = 1
    for m, iae in finished.items():
        if iae:
            ax.hist(iae, bins=edges, alpha=0.5, label=f"{m.upper()} ({len(iae)} runs)")
    ax.set_title(f"IAE of the pole angle over the {len(every)} finished runs "
                 f"of {study.horizon:g} s", fontsize=10)
    ax.set_xlabel("IAE of x1 [deg s]")
    ax.set_ylabel("number of runs")
    if every:
        fig.legend(fontsize=8, loc="outside right upper")


def bench(runs: int = 40, horizon: float = 10.0, workers: int = 2, repeats: int = 3,
          controller_fmu=paths.CONTROLLER_FMU, plant_fmu=paths.PLANT_FMU):
    """Throughput [runs/s] of one study serially in this process and on a LocalCluster.

    The serial and the warm-cluster passes alternate ``repeats`` times in one run (the
    machine's speed drifts; alternating keeps the ratio fair) and the medians are printed;
    ``end_to_end`` is one :func:`run_study` with the cluster's start-up included.
    """
    from dask.distributed import Client

    study = Study(methods=["astdtsmc"], ranges={"theta0_deg": [-60.0, 60.0]}, samples=runs,
                  seed=0, horizon=horizon)
    sd = asdict(study)
    blobs = dict(zip(FMU_FILES, (Path(controller_fmu).read_bytes(),
                                 Path(plant_fmu).read_bytes())))
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        run_study(study, tmp, workers=workers, controller_fmu=controller_fmu,
                  plant_fmu=plant_fmu, progress=False)
        end_to_end = runs / (time.perf_counter() - t)
    serial, warm = [], []
    plugin = _new_plugin(blobs)
    with WorkerFMUs(blobs) as fmus:
        run_one(study.runs()[0], sd, fmus)                   # this process loads the FMUs
        for _ in range(repeats):
            t = time.perf_counter()               # no cluster in this process meanwhile
            for r in study.runs():
                run_one(r, sd, fmus)
            serial.append(runs / (time.perf_counter() - t))
            with local_cluster(workers) as cluster, Client(cluster) as client:
                client.register_plugin(plugin)
                client.gather([client.submit(_run_on_worker, r, sd, plugin.name, pure=False)
                               for r in study.runs()[:workers]])  # each worker loads the FMUs
                t = time.perf_counter()
                client.gather([client.submit(_run_on_worker, r, sd, plugin.name, pure=False)
                               for r in study.runs()])
                warm.append(runs / (time.perf_counter() - t))
    s, w = float(np.median(serial)), float(np.median(warm))
    print(f"{runs} runs of {horizon:g} s, medians of {repeats} alternating passes: serial "
          f"{s:.2f} runs/s; LocalCluster({workers}) {w:.2f} runs/s warm (ratio {w / s:.2f}); "
          f"{end_to_end:.2f} runs/s end to end with the cluster's start-up "
          f"(ratio {end_to_end / s:.2f})")
    return {"serial": s, "warm": w, "end_to_end": end_to_end, "ratio": w / s}

