"""An FMI 3.0 co-simulation FMU behind :class:`~cartpole.cosim.master.FmuInstance`'s interface.

``FmuInstance(path, ...)`` returns an :class:`FmuInstance3` when the FMU at ``path`` is
an FMI 3.0 one (the controller built into ``dist/fmi3/``), so every master takes either
by its path (``--controller-fmu dist/fmi3/CartPoleController.fmu``). Its per-step calls
have the FMI 2 shapes the masters' loops use (``_set_in(c, vr, n, values)``,
``_do_step(c, t, h, noSetPrior)``, ``_get_out(c, vr, n, values)``), each one
``fmi3SetFloat64``, ``fmi3DoStep`` or ``fmi3GetFloat64`` with its status returned;
there is no batched call (:attr:`batched` is False).
"""
from __future__ import annotations

import collections
import ctypes
from ctypes import byref
from pathlib import Path

import numpy as np
from fmpy.fmi3 import FMU3Slave, fmi3Boolean, fmi3Float64, fmi3ValueReference

from cartpole.cosim import master
from cartpole.errors import InvalidValueError

__all__ = ["FmuInstance3", "CALLS"]

# The FMI 3 calls of a step, in the order of master.STEP_IO_CALLS.
CALLS = ("fmi3SetFloat64", "fmi3DoStep", "fmi3GetFloat64")


class FmuInstance3(master.FmuInstance):
    """One instantiated FMI 3.0 co-simulation FMU (see :class:`~cartpole.cosim.master.FmuInstance`
    for the parameters; ``batched`` is accepted and has no effect: there is no batched call)."""

    calls = CALLS

    def __init__(self, path, label: str, inputs, outputs, logging_on: bool = True,
                 batched: bool = True):
        if not isinstance(batched, bool):
            raise InvalidValueError(f"batched={batched!r} is not allowed: give True or False")
        self.path = Path(path)
        self.label = label
        self.closed = False
        self.initialized = False
        self.log = collections.deque(maxlen=20)
        self.errors_logged = 0
        with master._LOCK:
            self.md, self._unzipdir = master.loaded_fmu(self.path, label, inputs, outputs)
            self.vars = {v.name: v for v in self.md.modelVariables}
            self.fmu = FMU3Slave(guid=self.md.guid, unzipDirectory=self._unzipdir,
                                 modelIdentifier=self.md.coSimulation.modelIdentifier,
                                 instanceName=label)
            self.fmu.instantiate(loggingOn=logging_on, logMessage=self._on_log3)
        self.in_vr = self._vr_array(inputs)
        self.out_vr = self._vr_array(outputs)
        self.in_values = (fmi3Float64 * len(inputs))()
        self.out_values = (fmi3Float64 * len(outputs))()
        self.out_view = np.ctypeslib.as_array(self.out_values)
        self.component = self.fmu.component
        self.n_in, self.n_out = len(self.in_vr), len(self.out_vr)
        # Bare functions without fmpy's argument conversion and status check: callers
        # check the status, as for FMI 2.
        bare = ctypes.PYFUNCTYPE(ctypes.c_int)
        dll = self.fmu.dll
        self._set3 = bare(ctypes.cast(dll.fmi3SetFloat64, ctypes.c_void_p).value)
        self._get3 = bare(ctypes.cast(dll.fmi3GetFloat64, ctypes.c_void_p).value)
        self._step3 = bare(ctypes.cast(dll.fmi3DoStep, ctypes.c_void_p).value)
        self._flags = (fmi3Boolean(), fmi3Boolean(), fmi3Boolean(), fmi3Float64())
        self._flag_refs = tuple(byref(f) for f in self._flags)
        self._step_io = None
        self.batched = False
        self._args = (ctypes.c_void_p(self.component), ctypes.c_size_t(self.n_in),
                      ctypes.c_size_t(self.n_out))

    # FMI 2 shapes over FMI 3 calls (what the masters' loops call).
    def _set_in(self, c, vr, n, values):
        return self._set3(c, vr, n, values, n)

    def _get_out(self, c, vr, n, values):
        return self._get3(c, vr, n, values, n)

    def _do_step(self, c, t, h, no_set_prior):
        evt, term, early, last = self._flag_refs
        return self._step3(c, t, h, fmi3Boolean(no_set_prior), evt, term, early, last)

    def _vr_array(self, names):
        return (fmi3ValueReference * len(names))(*(self.vars[n].valueReference for n in names))

    def _on_log3(self, env, status, category, message):
        self._on_log(env, None, status, category, message)

    INTEGER, REAL = "Int32", "Float64"
    INIT_CALLS = ("fmi3EnterInitializationMode", "fmi3SetInt32/fmi3SetFloat64 (parameters)",
                  "fmi3ExitInitializationMode", "fmi3GetFloat64")
    STATE_CALLS = ("getFMUState", "serializeFMUState", "freeFMUState", "deserializeFMUState",
                   "setFMUState")

    def _set_parameter(self, var, value) -> None:
        (self.fmu.setInt32 if var.type == self.INTEGER else self.fmu.setFloat64)(
            [var.valueReference], [value])

    def _get_parameter(self, var):
        get = self.fmu.getInt32 if var.type == self.INTEGER else self.fmu.getFloat64
        return get([var.valueReference])[0]

    def _enter_initialization(self, start: float, stop: float):
        self.fmu.enterInitializationMode(startTime=start, stopTime=stop)
        yield

    def get_outputs(self):
        self.fmu.fmi3GetFloat64(self.component, self.out_vr, self.n_out, self.out_values,
                                self.n_out)
        return self.out_values


master.FmuInstance.by_version["3"] = FmuInstance3
