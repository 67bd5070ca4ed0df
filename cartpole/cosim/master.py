"""The fmpy co-simulation master: the controller FMU and the plant FMU.

Default coupling (Gauss-Seidel, controller first), for ``k = 0 .. N-1`` at
``t_k = k h``:

1. the controller's inputs are set to the plant's outputs at ``t_k``;
2. ``doStep(t_k, h)`` on the controller samples them and computes the force;
3. the plant's input is set to that force, held over ``[t_k, t_k+1)``;
4. ``doStep(t_k, h)`` on the plant integrates to ``t_k+1``.

So the force applied over a step comes from the state at its start, with no
extra delay: the sampled-data loop of docs/reading.md, the same as
:func:`cartpole.cosim.inprocess.simulate_inprocess`. Values move through prebuilt
value-reference arrays, one ``fmi2SetReal`` and one ``fmi2GetReal`` per FMU
per step, read from and written into the rows of the result; when the FMUs' binary
exports the shim's ``cartpole_doStepIO``, each FMU's three calls of a step are that one
foreign call (the same calls inside the shim, the same results bit for bit).

Each FMU file is checked and extracted once per process (:func:`loaded_fmu`): later
instances of the same file content reuse its folder and its model description.
"""
from __future__ import annotations

import atexit
import collections
import ctypes
import hashlib
import os
import shutil
import tempfile
import threading
from pathlib import Path

import numpy as np
from ctypes import c_double, c_void_p
from fmpy import extract, platform as fmpy_platform, platform_tuple as fmpy_platform_tuple
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, defaultCallbacks, fmi2CallbackFunctions,
                       fmi2CallbackLoggerTYPE, fmi2Integer, fmi2Real, fmi2ValueReference)

from cartpole.cosim import paths
from cartpole.cosim.case import Case
from cartpole.cosim.describe import (CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, PLANT_INPUTS,
                                      PLANT_OUTPUTS, model_description)
from cartpole.cosim.scratch import private_folder
from cartpole.errors import CartpoleError, FmuFileError, InvalidValueError, RunError
from cartpole.results.records import FIELDS, as_result
from plant import interface

__all__ = ["CONTROLLER_INPUTS", "CONTROLLER_OUTPUTS", "PLANT_INPUTS", "PLANT_OUTPUTS",
           "STATUS", "STEP_IO", "STEP_IO_CALLS", "STEP_IO_CALL", "COUPLINGS",
           "STREAM_BUFFER_STEPS", "CoSimulationError", "FmuInstance", "CoSimulation",
           "cosimulate", "loaded_fmu", "extracted_folders"]

STATUS = ("ok", "warning", "discard", "error", "fatal", "pending")
# The shim's private batched step (fmu_src/shim/fmi2_shim.c): these three calls in one; a
# failure returns the failed call's status plus STEP_IO_CALL (its CARTPOLE_IO_CALL) times
# the call's place here.
STEP_IO = "cartpole_doStepIO"
STEP_IO_CALLS = ("fmi2SetReal", "fmi2DoStep", "fmi2GetReal")
STEP_IO_CALL = 8


# ---- each FMU file checked and extracted once per process ----------------------------
#
# Keyed by the SHA-256 of the file's bytes, so a changed file is checked and extracted
# afresh; a failed check is never cached (the error is raised again, word for word).
# Several instances share one folder: fmpy loads the library once per instance
# (dlopen counts them) and the slaves' modules are shared through sys.modules anyway.
# One lock serializes the misses and the instantiations (fmpy's FMU constructor changes
# the process's working directory for a moment, which is not thread-safe).

_LOCK = threading.RLock()
_ROOT: str | None = None          # this process's private folder of extracted FMUs
_ROOT_PID = 0                     # the process that made it (a forked child does not own it)
_FOLDERS: dict = {}               # digest -> (folder, manifest {relative path: (size, mtime)})
_DESCRIPTIONS: dict = {}          # (digest, label, inputs, outputs) -> checked model description
_SKIPPED = ("documentation/", "sources/", "binaries/")   # a run reads none of these,
# except this platform's binary (FMI 2's folder name, FMI 3's)
_KEPT = (f"binaries/{fmpy_platform}/", f"binaries/{fmpy_platform_tuple}/")


def _needed(name: str) -> bool:
    """Whether a member of the archive is extracted: all but the documentation, the
    sources and other platforms' binaries."""
    return name.startswith(_KEPT) or not name.startswith(_SKIPPED)


def _digest(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:               # missing, a folder, unreadable: model_description says which
        return None


def _manifest(folder: str) -> dict:
    """Every extracted file's size and modification time (``__pycache__`` aside: Python
    writes it beside the slaves' modules when it imports them)."""
    files = {}
    for top, dirs, names in os.walk(folder):
        dirs[:] = [d for d in dirs if d != "__pycache__"]
        for name in names:
            full = os.path.join(top, name)
            st = os.stat(full)
            files[os.path.relpath(full, folder)] = (st.st_size, st.st_mtime_ns)
    return files


def _remove_all() -> None:
    if _ROOT is not None and os.getpid() == _ROOT_PID:
        shutil.rmtree(_ROOT, ignore_errors=True)


def _forget_after_fork() -> None:
    # A forked child starts its own cache: the parent's folders are the parent's to delete.
    global _LOCK, _ROOT, _ROOT_PID, _FOLDERS, _DESCRIPTIONS
    _LOCK, _ROOT, _ROOT_PID, _FOLDERS, _DESCRIPTIONS = threading.RLock(), None, 0, {}, {}


os.register_at_fork(after_in_child=_forget_after_fork)
atexit.register(_remove_all)


def extracted_folders() -> list[str]:
    """The folders this process has extracted FMUs into and still holds (one per file
    content in use)."""
    with _LOCK:
        return sorted(folder for folder, _ in _FOLDERS.values())


def loaded_fmu(path, label: str, inputs, outputs):
    """The checked model description and the extracted folder of the FMU at ``path``.

    The first call for a file content checks it (:func:`model_description`) and extracts
    it (without ``documentation/``, ``sources/`` and other platforms' binaries) into this
    process's private temporary folder, removed at interpreter exit; later calls for the
    same content reuse both, unless a file of the folder was changed, then it is extracted
    afresh. Call it with the module's lock held when the folder is used at once (as
    :class:`FmuInstance` does), so that no other thread replaces it meanwhile.

    Parameters
    ----------
    path : str or Path
        The ``.fmu`` file.
    label : str
        What the file should be (``'controller'``, ``'plant'``), for the messages.
    inputs, outputs : sequence of str
        The variables the FMU must have with that causality.

    Returns
    -------
    md : fmpy.model_description.ModelDescription
        Shared by every instance of that content: read it, never change it.
    folder : str

    Raises
    ------
    FmuFileError
        The one-line error of :func:`model_description`, or the file changed while it
        was read (three times).
    """
    global _ROOT, _ROOT_PID
    path = Path(path)
    key_io = (label, tuple(inputs), tuple(outputs))
    with _LOCK:
        for _ in range(3):
            digest = _digest(path)
            key = (digest, *key_io)
            md = _DESCRIPTIONS.get(key)
            if md is None:
                md = model_description(path, label, inputs, outputs, co_simulation=True)
                if digest is None:
                    raise FmuFileError(f"{label} FMU {str(path)!r} cannot be read")
            entry = _FOLDERS.get(digest)
            if entry is not None and _manifest(entry[0]) != entry[1]:
                # Someone changed the extracted files: never load them; extract afresh.
                shutil.rmtree(entry[0], ignore_errors=True)
                del _FOLDERS[digest]
                entry = None
            if entry is not None and key in _DESCRIPTIONS:
                return md, entry[0]            # nothing read from the file but its digest
            if entry is None:
                if _ROOT is None:
                    _ROOT, _ROOT_PID = private_folder("cartpole-fmus-"), os.getpid()
                folder = tempfile.mkdtemp(dir=_ROOT)
                try:
                    extract(str(path), folder, include=_needed)
                except BaseException:
                    shutil.rmtree(folder, ignore_errors=True)
                    raise
                entry = (folder, _manifest(folder))
            # What was just checked or extracted must be the content hashed.
            if _digest(path) == digest:
                _DESCRIPTIONS[key] = md
                _FOLDERS[digest] = entry
                return md, entry[0]
            if _FOLDERS.get(digest) is not entry:
                shutil.rmtree(entry[0], ignore_errors=True)
    raise FmuFileError(f"{label} FMU {str(path)!r} changed while it was read: "
                       "give a file that is not being written")


class CoSimulationError(CartpoleError, RuntimeError):
    """An FMU failed: names the FMU, the FMI call, the time and the FMU's last log."""


class FmuInstance:
    """One instantiated FMU with prebuilt value-reference and value arrays.

    An FMI 3.0 co-simulation FMU gives a :class:`cartpole.cosim.fmi3.FmuInstance3`,
    with the same interface: every master takes either by its path.

    Parameters
    ----------
    path : str or Path
        The ``.fmu`` file.
    label : str
        Name used in messages (e.g. ``'controller'``).
    inputs, outputs : sequence of str
        Real variables exchanged every step, in this order.
    logging_on : bool
        ``loggingOn`` of ``fmi2Instantiate``; warnings and errors are logged either way.
    batched : bool
        Step with the shim's ``cartpole_doStepIO`` (``fmi2SetReal``, ``fmi2DoStep`` and
        ``fmi2GetReal`` in one foreign call) when the binary exports it (default); False:
        the three standard calls. :attr:`batched` says which one this instance uses.
    """

    calls = STEP_IO_CALLS          # the FMI calls of a step, for the messages
    # {FMI major version: the subclass that runs it}, filled by the modules of other
    # versions as they load (cartpole.cosim imports them), so imports flow one way.
    by_version: dict = {}

    def __new__(cls, path, label: str, inputs, outputs, *args, **kwargs):
        if cls is FmuInstance:
            with _LOCK:
                md, _ = loaded_fmu(path, label, inputs, outputs)
            cls = FmuInstance.by_version.get(md.fmiVersion.split(".")[0], cls)
        return super().__new__(cls)

    def __init__(self, path, label: str, inputs, outputs, logging_on: bool = True,
                 batched: bool = True):
        if not isinstance(batched, bool):
            raise InvalidValueError(f"batched={batched!r} is not allowed: give True (the shim's "
                                    "cartpole_doStepIO where exported) or False")
        self.path = Path(path)
        self.label = label
        self.closed = False
        # Initialized without an error: FMI 2.0 allows fmi2Terminate only then (in
        # stepComplete or stepFailed), not after a failed initialization (state error).
        self.initialized = False
        self.log = collections.deque(maxlen=20)
        self.errors_logged = 0
        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = fmi2CallbackLoggerTYPE(self._on_log)
        self._callbacks.allocateMemory = defaultCallbacks.allocateMemory
        self._callbacks.freeMemory = defaultCallbacks.freeMemory
        with _LOCK:        # the folder stays as checked until the FMU has loaded from it
            # The one check of an FMU file: missing, a folder, not an FMU, or lacking a
            # signal; once per file content and process (loaded_fmu).
            self.md, self._unzipdir = loaded_fmu(self.path, label, inputs, outputs)
            self.vars = {v.name: v for v in self.md.modelVariables}
            self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=self._unzipdir,
                                 modelIdentifier=self.md.coSimulation.modelIdentifier,
                                 instanceName=label)
            self.fmu.instantiate(callbacks=self._callbacks, loggingOn=logging_on)
        self.in_vr = self._vr_array(inputs)
        self.out_vr = self._vr_array(outputs)
        self.in_values = (fmi2Real * len(inputs))()
        self.out_values = (fmi2Real * len(outputs))()
        self.out_view = np.ctypeslib.as_array(self.out_values)
        self.component = self.fmu.component
        # The bare ctypes functions for the per-step calls: fmpy's wrappers add two
        # Python frames (~1.5 us) per call. They return the status; callers check it.
        self.set_real = self.fmu.dll.fmi2SetReal
        self.do_step = self.fmu.dll.fmi2DoStep
        self.get_real = self.fmu.dll.fmi2GetReal
        self.n_in, self.n_out = len(self.in_vr), len(self.out_vr)
        # step()'s setter and getter skip fmpy's argtypes, which convert every argument on
        # every call (~0.5 of ~0.9 us): a prototype without them, on ctypes objects built once.
        # fmi2DoStep likewise, its two reals passed as c_double (~0.3 us less a call).
        # PYFUNCTYPE keeps the GIL over the call: a get or set never enters Python, and the
        # shim takes the GIL anyway to run do_step, so CFUNCTYPE's drop and retake buy nothing.
        bare = ctypes.PYFUNCTYPE(ctypes.c_int)
        self._set_in = bare(ctypes.cast(self.set_real, ctypes.c_void_p).value)
        self._get_out = bare(ctypes.cast(self.get_real, ctypes.c_void_p).value)
        self._do_step = bare(ctypes.cast(self.do_step, ctypes.c_void_p).value)
        io = getattr(self.fmu.dll, STEP_IO, None) if batched else None
        self._step_io = None if io is None else bare(ctypes.cast(io, ctypes.c_void_p).value)
        self.batched = self._step_io is not None
        self._args = (ctypes.c_void_p(self.component), ctypes.c_size_t(self.n_in),
                      ctypes.c_size_t(self.n_out))

    def step(self, t: float, h: float, inputs=None):
        """One communication step: set the inputs, ``fmi2DoStep(t, h)``, get the outputs.

        ``inputs``: a ctypes array in the order of the instance's inputs (default its own
        ``in_values``); the outputs land in ``out_values``, which is returned. The one
        checked step of the HIL loop and the benchmark: through the bare ctypes functions
        (one ``cartpole_doStepIO`` when :attr:`batched`), each status checked; a status
        above ``fmi2Warning`` raises :class:`CoSimulationError` naming the call that failed.
        """
        c, n_in, n_out = self._args
        inputs = self.in_values if inputs is None else inputs
        if self._step_io is not None:
            if (status := self._step_io(c, self.in_vr, n_in, inputs, c_double(t), c_double(h),
                                        1, self.out_vr, n_out, self.out_values)) > 1:
                raise self.step_io_error(t, status)
            return self.out_values
        if (status := self._set_in(c, self.in_vr, n_in, inputs)) > 1:
            raise self.error(self.calls[0], t, status)
        if (status := self._do_step(c, c_double(t), c_double(h), 1)) > 1:
            raise self.error(self.calls[1], t, status)
        if (status := self._get_out(c, self.out_vr, n_out, self.out_values)) > 1:
            raise self.error(self.calls[2], t, status)
        return self.out_values

    def step_io_error(self, t: float, code: int) -> CoSimulationError:
        """The error of a failed ``cartpole_doStepIO``: ``code`` is the status of the call
        that failed plus ``STEP_IO_CALL`` times its place in :data:`STEP_IO_CALLS`."""
        return self.error(STEP_IO_CALLS[code // STEP_IO_CALL], t, code % STEP_IO_CALL)

    def _vr_array(self, names):
        # model_description has checked that each name is an input or output of the FMU.
        return (fmi2ValueReference * len(names))(*(self.vars[n].valueReference for n in names))

    def _on_log(self, env, instance, status, category, message):
        if status >= 3:
            self.errors_logged += 1
        self.log.append(f"[{STATUS[status] if 0 <= status < 6 else status}] "
                        f"{(message or b'').decode('utf-8', 'replace')}")

    def error(self, call: str, t: float, exc: Exception | int | None = None
              ) -> CoSimulationError:
        """The error of a failed FMI call (``exc``: fmpy's exception or the status)."""
        status = exc if isinstance(exc, int) else getattr(exc, "status", None)
        if exc is None:
            what = "an error logged by the FMU"
        elif isinstance(status, int) and 0 <= status < 6:
            what = f"status {STATUS[status]}"
        else:
            what = str(exc)
        errors = [m for m in self.log if m.startswith(("[error]", "[fatal]", "[discard]"))]
        log = "; ".join(errors or self.log) or "no message"
        return CoSimulationError(f"{self.label} FMU ({self.path.name}): {call} failed with "
                                 f"{what} at t={t:.6g} s; FMU log: {log}")

    # What differs between FMI 2 and FMI 3 (FmuInstance3 overrides these): the type name of
    # integer parameters, the calls of initialization (for the messages), fmpy's names of
    # the state calls (get, serialize, free, deserialize, set).
    INTEGER, REAL = "Integer", "Real"
    INIT_CALLS = ("fmi2SetupExperiment", "fmi2EnterInitializationMode",
                  "fmi2SetInteger/fmi2SetReal (parameters)", "fmi2ExitInitializationMode",
                  "fmi2GetReal")
    STATE_CALLS = ("getFMUstate", "serializeFMUstate", "freeFMUstate", "deSerializeFMUstate",
                   "setFMUstate")

    def _set_parameter(self, var, value) -> None:
        vr = (fmi2ValueReference * 1)(var.valueReference)
        if var.type == self.INTEGER:
            self.fmu.fmi2SetInteger(self.component, vr, 1, (fmi2Integer * 1)(value))
        else:
            self.fmu.fmi2SetReal(self.component, vr, 1, (fmi2Real * 1)(value))

    def _get_parameter(self, var):
        get = self.fmu.getInteger if var.type == self.INTEGER else self.fmu.getReal
        return get([var.valueReference])[0]

    def _enter_initialization(self, start: float, stop: float):
        """Each initialization call before the parameters are set, one at a time."""
        self.fmu.setupExperiment(startTime=start, stopTime=stop)
        yield
        self.fmu.enterInitializationMode()
        yield

    def set_start_values(self, values: dict) -> None:
        for name, value in values.items():
            var = self.vars.get(name)
            if var is None or var.causality != "parameter":
                raise InvalidValueError(f"{self.label} FMU has no parameter {name!r}")
            if var.type == self.INTEGER:
                if isinstance(value, bool) or int(value) != value:
                    raise InvalidValueError(f"{self.label} parameter {name}={value!r} is not allowed: "
                                     "it must be an integer")
                self._set_parameter(var, int(value))
            else:
                self._set_parameter(var, float(value))

    def initialize(self, values: dict, start: float, stop: float) -> None:
        self.initialized = False
        calls = iter(self.INIT_CALLS)
        call = next(calls)
        try:
            for _ in self._enter_initialization(start, stop):
                call = next(calls)
            self.set_start_values(values)
            call = next(calls)
            self.fmu.exitInitializationMode()
            # Our slaves report a bad parameter by logging an error here (they
            # cannot return an error status through pythonfmu) and refuse every step.
            if self.errors_logged:
                raise self.error(call, start)
            self.initialized = True
            call = next(calls)
            self.get_outputs()
        except FMICallException as exc:
            raise self.error(call, start, exc) from None

    def parameters(self) -> dict:
        """Every parameter's value as the FMU reports it (after initialization: what runs)."""
        return {var.name: self._get_parameter(var) for var in self.md.modelVariables
                if var.causality == "parameter" and var.type in (self.INTEGER, self.REAL)}

    def get_outputs(self):
        self.fmu.fmi2GetReal(self.component, self.out_vr, len(self.out_vr), self.out_values)
        return self.out_values

    def serialized_state(self) -> bytes:
        """The instance's FMU state, serialized (the state itself freed)."""
        get, serialize, free, _, _ = (getattr(self.fmu, n) for n in self.STATE_CALLS)
        state = get()
        try:
            return bytes(serialize(state))
        finally:
            free(state)

    def load_state(self, data: bytes) -> None:
        """Set the instance to the serialized FMU state ``data``."""
        _, _, free, deserialize, set_state = (getattr(self.fmu, n) for n in self.STATE_CALLS)
        state = deserialize(data)
        try:
            set_state(state)
        finally:
            free(state)

    def close(self) -> None:
        """Terminate and free the instance (once); its folder stays for later instances."""
        if self.closed:
            return
        self.closed = True
        if self.initialized:
            try:
                self.fmu.terminate()
            except FMICallException:
                pass
        self.fmu.freeInstance()


COUPLINGS = ("gauss-seidel", "jacobi")
STREAM_BUFFER_STEPS = 10_000       # rows held between two writes of a streamed run (~1 MB)


class CoSimulation:
    """The two FMUs instantiated, initialized and coupled, stepped on demand.

    Parameters
    ----------
    case : Case
    controller_fmu, plant_fmu : str or Path
    coupling : {'gauss-seidel', 'jacobi'}
        ``'gauss-seidel'`` (default): the plant integrates each step with the
        force sampled at its start. ``'jacobi'``: both FMUs step on the values
        exchanged at the end of the previous step, so the plant applies each
        force one step late (``u = 0`` over the first step), as libcosim's
        fixed-step algorithm and FMPy's ``simulate_ssp`` do.
    zero_initial_connectors : bool
        Jacobi only: the controller's first sample sees zeros instead of the
        plant's initial outputs, as in FMPy's ``simulate_ssp``, which starts
        every connector at 0. For comparing with that engine.
    batched : bool
        Step each FMU with one ``cartpole_doStepIO`` call when both binaries export it
        (default; the shim's, see :class:`FmuInstance`), else with the three standard
        calls; False: always the standard calls. The results are the same bit for bit;
        :attr:`batched` says which path runs.

    Row ``k`` of :meth:`result` holds the plant outputs at ``t_k`` and the
    controller outputs of the sample taken at ``t_k``; the last row repeats
    the last controller outputs. :meth:`parameters` reads back every parameter
    of both FMUs after initialization: the values that run.
    """

    def __init__(self, case: Case, controller_fmu=paths.CONTROLLER_FMU,
                 plant_fmu=paths.PLANT_FMU, coupling: str = "gauss-seidel",
                 zero_initial_connectors: bool = False, buffer_steps: int | None = None,
                 batched: bool = True):
        if buffer_steps is not None and not (isinstance(buffer_steps, int) and buffer_steps > 0):
            raise InvalidValueError(f"buffer_steps={buffer_steps!r} is not allowed: give a positive "
                             "integer or None (keep every row)")
        self.buffer_steps = buffer_steps
        if coupling not in COUPLINGS:
            raise InvalidValueError(f"coupling={coupling!r} is not allowed: choose one of "
                             f"{', '.join(COUPLINGS)}")
        if zero_initial_connectors and coupling != "jacobi":
            raise InvalidValueError("zero_initial_connectors needs coupling='jacobi'")
        self.zero_initial_connectors = zero_initial_connectors
        self.case = case
        self.jacobi = coupling == "jacobi"
        self.k = 0
        self.ctrl = FmuInstance(controller_fmu, "controller", CONTROLLER_INPUTS,
                                CONTROLLER_OUTPUTS, batched=batched)
        try:
            self.plant = FmuInstance(plant_fmu, "plant", PLANT_INPUTS, PLANT_OUTPUTS,
                                     batched=batched)
        except BaseException:
            self.ctrl.close()
            raise
        self.batched = self.ctrl.batched and self.plant.batched
        try:
            self.ctrl.initialize(case.controller_values(), 0.0, case.stop_time)
            self.plant.initialize(case.plant_values(), 0.0, case.stop_time)
        except BaseException:
            self.close()
            raise
        # The force the plant holds under Jacobi coupling: the last exchanged one.
        self.u_held = (fmi2Real * 1)(self.ctrl.out_values[0])
        self._base = 0                   # step of rows[0]; > 0 once rows were streamed out
        self.rows = np.empty((self._capacity(case) + 1, len(FIELDS)))
        self._initial_x = list(self.plant.out_values)
        if zero_initial_connectors:
            self.plant.out_values[:] = [0.0] * len(PLANT_OUTPUTS)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def parameters(self) -> dict:
        """``{"controller": {...}, "plant": {...}}``: every FMU parameter as it runs."""
        return {"controller": self.ctrl.parameters(), "plant": self.plant.parameters()}

    def _capacity(self, case: Case) -> int:
        return case.n_steps if self.buffer_steps is None else min(self.buffer_steps,
                                                                   case.n_steps)

    @property
    def time(self) -> float:
        return self.k * self.case.step

    def run(self, steps: int | None = None) -> None:
        """Advance ``steps`` communication steps (default: to the case's stop time)."""
        n = self.case.n_steps
        end = n if steps is None else min(n, self.k + steps)
        base = self._base
        if end - base > len(self.rows) - 1:
            raise InvalidValueError(f"{end - self.k} steps do not fit the buffer of "
                             f"{len(self.rows) - 1} rows: run fewer or use stream()")
        first = self.k
        self._reached = first
        try:
            # A status above fmi2Warning (discard, error, fatal) raises and stops the run.
            (self._steps_batched if self.batched else self._steps_standard)(first, end)
        except CoSimulationError:
            self.k = self._reached
            raise
        finally:
            self._settle(first, self._reached)
        self.k = end
        if end == n:
            row = self.rows[n - base]
            row[0] = n * self.case.step
            row[5:] = self.ctrl.out_view

    def _pointers(self, first: int):
        """The row pointers of step ``first``: ``(x_now, x_next, u_now, u_held, plant_input,
        stride)``.

        The FMUs read their inputs from and write their outputs into the rows themselves
        (no copy per step): row k holds x(t_k) in columns 1:5, which the plant wrote at
        step k-1 and the controller reads at step k, and the controller's outputs of the
        sample at t_k in columns 5:, which the plant reads (Gauss-Seidel) at step k or
        (Jacobi) at step k+1. The loops move the pointers one row a step.
        """
        rows = self.rows
        rows[first - self._base, 1:5] = self.plant.out_view
        stride = rows.strides[0]
        x_addr = rows.ctypes.data + (first - self._base) * stride + rows.strides[1]
        u_addr = x_addr + len(PLANT_OUTPUTS) * rows.strides[1]
        u_now = c_void_p(u_addr)
        u_held = c_void_p(ctypes.addressof(self.u_held))
        return (c_void_p(x_addr), c_void_p(x_addr + stride), u_now, u_held,
                u_held if self.jacobi else u_now, stride)

    # The two loops differ only in the calls: one cartpole_doStepIO per FMU (the same three
    # calls inside the shim) or the three standard ones. Each is one flat loop on locals (no
    # Python call a step beyond the FMI calls); _reached records the step it got to.
    def _steps_batched(self, first: int, end: int) -> None:
        """Steps ``first`` to ``end`` through one ``cartpole_doStepIO`` per FMU and step."""
        h = self.case.step
        ctrl, plnt = self.ctrl, self.plant
        x_now, x_next, u_now, u_held, plant_input, stride = self._pointers(first)
        c, c_nin, c_nout = ctrl._args
        p, p_nin, p_nout = plnt._args
        c_io, p_io = ctrl._step_io, plnt._step_io
        c_in, c_out, p_in, p_out = ctrl.in_vr, ctrl.out_vr, plnt.in_vr, plnt.out_vr
        step = c_double(h)
        k = first
        try:
            for k in range(first, end):
                t = c_double(k * h)
                if (status := c_io(c, c_in, c_nin, x_now, t, step, 1, c_out, c_nout,
                                   u_now)) > 1:
                    raise ctrl.step_io_error(k * h, status)
                if (status := p_io(p, p_in, p_nin, plant_input, t, step, 1, p_out, p_nout,
                                   x_next)) > 1:
                    raise plnt.step_io_error(k * h, status)
                u_held.value = u_now.value
                x_now, x_next = x_next, x_now
                x_next.value = x_now.value + stride
                u_now.value += stride
            k = end
        finally:
            self._reached = k

    def _steps_standard(self, first: int, end: int) -> None:
        """Steps ``first`` to ``end`` through fmi2SetReal, fmi2DoStep, fmi2GetReal per FMU
        (an FMI 3 FMU: fmi3SetFloat64, fmi3DoStep, fmi3GetFloat64)."""
        h = self.case.step
        ctrl, plnt = self.ctrl, self.plant
        x_now, x_next, u_now, u_held, plant_input, stride = self._pointers(first)
        c, c_nin, c_nout = ctrl._args
        p, p_nin, p_nout = plnt._args
        c_set, c_step, c_get = ctrl._set_in, ctrl._do_step, ctrl._get_out
        p_set, p_step, p_get = plnt._set_in, plnt._do_step, plnt._get_out
        c_in, c_out, p_in, p_out = ctrl.in_vr, ctrl.out_vr, plnt.in_vr, plnt.out_vr
        step = c_double(h)
        k = first
        try:
            for k in range(first, end):
                t = c_double(k * h)
                if (status := c_set(c, c_in, c_nin, x_now)) > 1:
                    raise ctrl.error(ctrl.calls[0], k * h, status)
                if (status := c_step(c, t, step, 1)) > 1:
                    raise ctrl.error(ctrl.calls[1], k * h, status)
                if (status := c_get(c, c_out, c_nout, u_now)) > 1:
                    raise ctrl.error(ctrl.calls[2], k * h, status)
                if (status := p_set(p, p_in, p_nin, plant_input)) > 1:
                    raise plnt.error(plnt.calls[0], k * h, status)
                if (status := p_step(p, t, step, 1)) > 1:
                    raise plnt.error(plnt.calls[1], k * h, status)
                if (status := p_get(p, p_out, p_nout, x_next)) > 1:
                    raise plnt.error(plnt.calls[2], k * h, status)
                u_held.value = u_now.value
                x_now, x_next = x_next, x_now
                x_next.value = x_now.value + stride
                u_now.value += stride
            k = end
        finally:
            self._reached = k

    def _settle(self, first: int, k: int) -> None:
        """After steps ``first`` to ``k`` (a full run or a failed one): the time column, and
        the instances' own arrays and the held force as the last full step left them (what
        save(), reset() and the HIL code read)."""
        rows, base, h = self.rows, self._base, self.case.step
        done = rows[first - base:k - base + 1]
        rows[first - base:k - base, 0] = np.arange(first, k) * h      # t_k = k h
        self.plant.out_view[:] = done[-1, 1:5]
        if k > first:
            self.ctrl.out_view[:] = done[-2, 5:]
            self.u_held[0] = self.ctrl.out_values[0]
        if first == 0 and base == 0 and self.zero_initial_connectors:
            # Record the true initial state, though the controller sampled zeros.
            rows[0, 1:5] = self._initial_x

    def result(self) -> np.ndarray:
        """The rows recorded so far, as a ``RESULT_DTYPE`` array."""
        if self._base:
            raise RunError("the rows were streamed to a file: read that file")
        done = self.k + 1 if self.k == self.case.n_steps else self.k
        return as_result(self.rows[:done].copy())

    def stream(self, path, stop=None) -> dict:
        """Run from the start to the stop time, appending the rows to CSV ``path`` as they
        come (every ``buffer_steps``, flushed); returns the :func:`indices` of the run.

        Memory stays bounded by the buffer, whatever the horizon. The file holds the
        same rows as ``write_csv(result())`` would. ``stop``: called after each chunk; a
        true value (the reason) ends the run with ``KeyboardInterrupt(reason)``, between
        FMI calls, never inside one.
        """
        from cartpole.results.outputs import open_file
        from cartpole.results.records import RunningIndices, append_csv_rows, write_csv_header

        if self.k != 0:
            raise RunError(f"stream() starts at step 0, this run is at step {self.k}")
        n = self.case.n_steps
        running = RunningIndices()
        with open_file(path, "w", newline="") as f:
            write_csv_header(f)
            while True:
                self._base = self.k
                self.run(len(self.rows) - 1)
                count = self.k - self._base + (1 if self.k == n else 0)
                chunk = as_result(self.rows[:count])
                append_csv_rows(f, chunk)
                f.flush()
                running.add(chunk)
                if self.k == n:
                    return running.values
                if stop is not None and (why := stop()):
                    raise KeyboardInterrupt(f"{why} at t={self.time:.6g} s")

    def save(self) -> dict:
        """Both FMUs' serialized states and the master's own, restorable by :meth:`restore`."""
        saved = {"k": self.k, "x": list(self.plant.out_values), "u": list(self.ctrl.out_values),
                 "u_held": self.u_held[0]}
        for name, inst in (("controller", self.ctrl), ("plant", self.plant)):
            saved[name] = inst.serialized_state()
        return saved

    def restore(self, saved: dict) -> None:
        if saved["k"] < self._base:
            raise RunError(f"step {saved['k']} was already streamed out of the buffer")
        for name, inst in (("controller", self.ctrl), ("plant", self.plant)):
            inst.load_state(saved[name])
        self.k = saved["k"]
        self.plant.out_values[:] = saved["x"]
        self.ctrl.out_values[:] = saved["u"]
        self.u_held[0] = saved["u_held"]

    def reset(self, case: Case | None = None) -> None:
        """``fmi2Reset`` both FMUs and initialize them again (for ``case``, default the same).

        Reuses the loaded instances: no extraction, no instantiation.
        """
        case = self.case if case is None else case
        for inst, values in ((self.ctrl, case.controller_values()),
                             (self.plant, case.plant_values())):
            inst.initialized = False
            try:
                inst.fmu.reset()
            except FMICallException as exc:
                raise inst.error(inst.calls[0][:4] + "Reset", self.time, exc) from None
            inst.errors_logged = 0
            inst.log.clear()
            inst.initialize(values, 0.0, case.stop_time)
        self.case = case
        self.k = 0
        self._base = 0
        self.u_held[0] = self.ctrl.out_values[0]
        self._initial_x = list(self.plant.out_values)
        if self.zero_initial_connectors:
            self.plant.out_values[:] = [0.0] * len(PLANT_OUTPUTS)
        if len(self.rows) != self._capacity(case) + 1:
            self.rows = np.empty((self._capacity(case) + 1, len(FIELDS)))

    def close(self) -> None:
        for inst in ("plant", "ctrl"):
            fmu = getattr(self, inst, None)
            if fmu is not None:
                fmu.close()
                setattr(self, inst, None)


def cosimulate(case: Case, controller_fmu=paths.CONTROLLER_FMU,
               plant_fmu=paths.PLANT_FMU, coupling: str = "gauss-seidel",
               zero_initial_connectors: bool = False, batched: bool = True) -> np.ndarray:
    """Co-simulate ``case`` through the two FMUs; returns a ``RESULT_DTYPE`` array.

    See :class:`CoSimulation` for the coupling schemes and ``batched``.

    Raises
    ------
    CoSimulationError
        When an FMU call fails: names the FMU, the call and the time.
    """
    with CoSimulation(case, controller_fmu, plant_fmu, coupling, zero_initial_connectors,
                      batched=batched) as sim:
        sim.run()
        return sim.result()
