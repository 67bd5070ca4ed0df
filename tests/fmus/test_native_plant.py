"""The native plant FMU (C, fmu_src/native/cartpole_plant.c) against the Python reference.

The twin is held equal bit for bit: the same sums in the same order, compiled without
fused multiply-adds, calling the same libm sin and cos as Python's math module. Every
interface (FMI 2.0 and 3.0, co-simulation and model exchange) and every wrong call
the state mask refuses.
"""
from __future__ import annotations

import contextlib
import ctypes
import math
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.fmi2 import FMU2Model, FMU2Slave
from fmpy.fmi3 import FMU3Model, FMU3Slave
from fmpy.validation import validate_fmu
from hypothesis import HealthCheck, given, settings, strategies as st

import plant
from plant import interface

ROOT = Path(__file__).resolve().parents[2]
HOST_C = Path(__file__).parent / "c_host" / "native_host.c"
VR = {v.name: i for i, v in enumerate(interface.PLANT)}
STATES = [name for name, *_ in interface.STATE]
STATE_VR = [VR[n] for n in STATES]


@pytest.fixture(scope="module")
def native(tmp_path_factory):
    """The two native FMUs built by build.py (FMI 2.0, FMI 3.0), each extracted."""
    import build

    out = build.build_native(tmp_path_factory.mktemp("native"))
    assert out, "build.py built no native plant: it needs a C compiler"
    fmus = {}
    for fmi, name in ((2, "CartPolePlantNative.fmu"), (3, "CartPolePlantNative3.fmu")):
        path = out[name]
        fmus[fmi] = {"path": path, "dir": extract(str(path)),
                     "md": read_model_description(str(path))}
    return fmus


class Log:
    def __init__(self):
        self.messages = []

    def __call__(self, *args):
        self.messages.append(args)

    def text(self):
        return " | ".join(str(m[-1]) for m in self.messages)


def _instance(native, fmi, model_exchange=False):
    f = native[fmi]
    md = f["md"]
    log = Log()
    if fmi == 2:
        cls = FMU2Model if model_exchange else FMU2Slave
        mi = (md.modelExchange if model_exchange else md.coSimulation).modelIdentifier
        fmu = cls(guid=md.guid, unzipDirectory=f["dir"], modelIdentifier=mi, instanceName="p")
        from fmpy.fmi2 import fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, defaultCallbacks
        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(lambda env, name, status, cat, msg: log(
            status, msg.decode()))
        cb.allocateMemory = defaultCallbacks.allocateMemory
        cb.freeMemory = defaultCallbacks.freeMemory
        fmu._keep = cb
        fmu.instantiate(callbacks=cb)
    else:
        cls = FMU3Model if model_exchange else FMU3Slave
        mi = (md.modelExchange if model_exchange else md.coSimulation).modelIdentifier
        fmu = cls(guid=md.guid, unzipDirectory=f["dir"], modelIdentifier=mi, instanceName="p")
        fmu.instantiate(logMessage=lambda env, status, cat, msg: log(status, msg.decode()))
    fmu.log = log
    return fmu


@contextlib.contextmanager
def _running(native, fmi, model_exchange=False):
    """An instance of the FMI ``fmi`` native plant, freed after the block."""
    fmu = _instance(native, fmi, model_exchange)
    try:
        yield fmu
    finally:
        fmu.freeInstance()


def _init(fmu, fmi, reals=None, ints=None):
    reals, ints = reals or {}, ints or {}
    if fmi == 2:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        if ints:
            fmu.setInteger([VR[k] for k in ints], list(ints.values()))
        if reals:
            fmu.setReal([VR[k] for k in reals], list(reals.values()))
        fmu.exitInitializationMode()
    else:
        fmu.enterInitializationMode(startTime=0.0)
        if ints:
            fmu.setInt32([VR[k] for k in ints], list(ints.values()))
        if reals:
            fmu.setFloat64([VR[k] for k in reals], list(reals.values()))
        fmu.exitInitializationMode()


def _get(fmu, fmi, names):
    vrs = [VR[n] for n in names]
    return fmu.getReal(vrs) if fmi == 2 else fmu.getFloat64(vrs)


def _set_u(fmu, fmi, u):
    (fmu.setReal if fmi == 2 else fmu.setFloat64)([VR["u"]], [u])


def _step(fmu, fmi, t, h):
    if fmi == 2:
        fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h)
    else:
        fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h)


# Random cases: physical constants over wide but physical ranges, any custom initial state
# and perturbation, substeps, step sizes and forces.
physical = st.fixed_dictionaries({
    "m_p": st.floats(0.01, 5.0), "m_c": st.floats(0.1, 50.0), "L": st.floats(0.05, 3.0),
    "g": st.floats(1.0, 20.0)})
scenario_values = st.fixed_dictionaries({
    "theta0": st.floats(-3.0, 3.0), "omega0": st.floats(-5.0, 5.0),
    "x0": st.floats(-2.0, 2.0), "v0": st.floats(-2.0, 2.0),
    "d1_amp": st.floats(-1.0, 1.0), "d2_amp": st.floats(-1.0, 1.0),
    "d_freq": st.floats(0.0, 10.0), "d_phase": st.floats(-4.0, 4.0),
    "df1_amp": st.floats(-1.0, 1.0), "df2_amp": st.floats(-1.0, 1.0)})
forces = st.lists(st.floats(-50.0, 50.0), min_size=1, max_size=30)


@pytest.mark.parametrize("fmi", [2, 3])
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(p=physical, sc=scenario_values, us=forces, substeps=st.integers(1, 8),
       h=st.sampled_from([1e-3, 2.5e-4, 0.01, 0.0123]))
def test_co_simulation_steps_like_the_python_plant_bit_for_bit(native, fmi, p, sc, us,
                                                               substeps, h):
    with _running(native, fmi) as fmu:
        _init(fmu, fmi, {**p, **sc}, {"scenario": 3, "substeps": substeps})
        ref = plant.CartPole(plant.CartPoleParams(**p), plant.scenario_from_parameters(
            "custom", **sc), substeps=substeps)
        assert _get(fmu, fmi, STATES) == ref.x
        for k, u in enumerate(us):
            _set_u(fmu, fmi, u)
            _step(fmu, fmi, k * h, h)
            expected = ref.advance(u, h, k * h)
            got = _get(fmu, fmi, STATES)
            if not all(map(math.isfinite, expected)):
                break
            assert got == expected, (k, got, expected)


@pytest.mark.parametrize("fmi", [2, 3])
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(p=physical, sc=scenario_values, x=st.lists(st.floats(-10.0, 10.0), min_size=4,
                                                   max_size=4),
       t=st.floats(0.0, 100.0), u=st.floats(-100.0, 100.0))
def test_model_exchange_derivatives_are_the_python_rhs_bit_for_bit(native, fmi, p, sc, x, t, u):
    with _running(native, fmi, model_exchange=True) as fmu:
        _init(fmu, fmi, {**p, **sc}, {"scenario": 3})
        fmu.enterContinuousTimeMode()
        _set_u(fmu, fmi, u)
        fmu.setTime(t)
        fmu.setContinuousStates((ctypes.c_double * 4)(*x), 4)
        dx = (ctypes.c_double * 4)()
        if fmi == 2:
            fmu.getDerivatives(dx, 4)
        else:
            fmu.getContinuousStateDerivatives(dx, 4)
        pert = plant.scenario_from_parameters("custom", **sc).perturbation
        assert list(dx) == list(plant.model.rhs(t, x, u, plant.CartPoleParams(**p), pert))
        # and the same as the derivative variables, by value reference
        n = len(interface.PLANT)
        assert _get_vrs(fmu, fmi, range(n, n + 4)) == list(dx)


def _get_vrs(fmu, fmi, vrs):
    return (fmu.getReal if fmi == 2 else fmu.getFloat64)(list(vrs))


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("name", ["none", "nominal", "robust"])
def test_a_named_scenario_runs_and_reads_back_like_the_python_plant(native, fmi, name):
    with _running(native, fmi) as fmu:
        _init(fmu, fmi, ints={"scenario": interface.code("plant", "scenario", name)})
        values = plant.scenario_parameters(plant.SCENARIOS[name])
        assert dict(zip(values, _get(fmu, fmi, list(values)))) == values
        ref = plant.CartPole(plant.CartPoleParams(), plant.SCENARIOS[name])
        for k in range(200):
            _set_u(fmu, fmi, 3.0 * math.sin(k / 10))
            _step(fmu, fmi, k * 1e-3, 1e-3)
            assert _get(fmu, fmi, STATES) == ref.advance(3.0 * math.sin(k / 10), 1e-3, k * 1e-3)


@pytest.mark.parametrize("fmi", [2, 3])
def test_every_parameter_start_unit_and_range_is_the_python_plants(native, fmi):
    md = native[fmi]["md"]
    by_vr = {v.valueReference: v for v in md.modelVariables}
    for vr, var in enumerate(interface.PLANT):
        got = by_vr[vr]
        assert (got.name, got.causality, got.variability) == (var.name, var.causality,
                                                               var.variability)
        assert got.type == {"Real": "Real" if fmi == 2 else "Float64",
                            "Integer": "Integer" if fmi == 2 else "Int32"}[var.type]
        assert got.unit == var.unit
        if var.causality != "output":
            assert float(got.start) == var.start
        for bound in ("min", "max"):
            want = getattr(var, bound)
            assert (None if getattr(got, bound) is None else float(getattr(got, bound))) == \
                (None if want is None else float(want)), (var.name, bound)
    assert md.coSimulation and md.modelExchange
    # model exchange: each derivative names its state
    assert [(d.variable.name, d.variable.derivative.name) for d in md.derivatives] == \
        [(f"der({n})", n) for n in STATES]
    assert validate_fmu(str(native[fmi]["path"])) == []


@pytest.mark.parametrize("fmi", [2, 3])
def test_fmu_manipulation_toolbox_finds_no_problem(native, fmi):
    """FMU Manipulation Toolbox's checkers (XSD and semantics) on both FMUs."""
    import logging

    from fmu_manipulation_toolbox.checker import get_checkers
    from fmu_manipulation_toolbox.operations import FMU

    class Errors(logging.Handler):
        def __init__(self):
            super().__init__(logging.ERROR)
            self.messages = []

        def emit(self, record):
            self.messages.append(record.getMessage())

    errors = Errors()
    logger = logging.getLogger("fmu_manipulation_toolbox")
    logger.addHandler(errors)
    try:
        with FMU(str(native[fmi]["path"])) as fmu:
            checkers = [c() for c in get_checkers()]
            for checker in checkers:
                fmu.apply_operation(checker)
    finally:
        logger.removeHandler(errors)
    assert errors.messages == []
    assert checkers[0].compliant_with_version == f"{fmi}.0"


# ---- the state mask and the parameter rule --------------------------------------------------

def _status(call):
    try:
        call()
    except Exception as exc:        # fmpy raises FMICallException with the status
        return getattr(exc, "status", exc)
    return 0


@pytest.mark.parametrize("fmi", [2, 3])
def test_a_step_before_initialization_is_an_error_naming_the_phase(native, fmi):
    with _running(native, fmi) as fmu:
        assert _status(lambda: _step(fmu, fmi, 0.0, 1e-3)) == 3
        assert f"fmi{fmi}DoStep is not allowed in instantiated (co-simulation): it is allowed " \
               "in step mode" in fmu.log.text()


@pytest.mark.parametrize("fmi", [2, 3])
def test_wrong_sets_are_refused_naming_the_variable_and_the_rule(native, fmi):
    with _running(native, fmi) as fmu:
        _init(fmu, fmi)
        set_real = fmu.setReal if fmi == 2 else fmu.setFloat64
        set_int = fmu.setInteger if fmi == 2 else fmu.setInt32
        assert _status(lambda: set_real([VR["m_p"]], [1.0])) == 3
        assert "m_p (value reference 5) is a fixed parameter" in fmu.log.text()
        assert _status(lambda: set_real([VR["theta"]], [1.0])) == 3
        assert "theta (value reference 1) is an output" in fmu.log.text()
        assert _status(lambda: set_real([999], [1.0])) == 3
        assert "value reference 999 is unknown" in fmu.log.text()
        assert _status(lambda: set_int([VR["m_p"]], [1])) == 3
        assert f"m_p (value reference 5) is a Real variable" in fmu.log.text() or \
            "is a Float64 variable" in fmu.log.text()
        assert _get(fmu, fmi, ["m_p"]) == [interface.variable("plant", "m_p").start]


@pytest.mark.parametrize("fmi", [2, 3])
def test_a_model_exchange_call_on_a_co_simulation_instance_is_refused(native, fmi):
    with _running(native, fmi) as fmu:
        _init(fmu, fmi)
        lib = fmu.dll
        fn = getattr(lib, f"fmi{fmi}SetTime")
        fn.argtypes = [ctypes.c_void_p, ctypes.c_double]
        assert fn(fmu.component, 1.0) == 3
        assert f"fmi{fmi}SetTime is not allowed in step mode (co-simulation)" in fmu.log.text()


@pytest.mark.parametrize("fmi", [2, 3])
def test_a_bad_parameter_fails_initialization_and_every_later_step(native, fmi):
    with _running(native, fmi) as fmu:
        assert _status(lambda: _init(fmu, fmi, {"m_p": -1.0})) == 3
        assert "parameter m_p=-1 is not allowed: it must lie in (0, 10000] kg" in fmu.log.text()
        assert _status(lambda: _step(fmu, fmi, 0.0, 1e-3)) == 3
        assert "refused: parameter m_p=-1" in fmu.log.messages[-1][-1]


@pytest.mark.parametrize("fmi", [2, 3])
def test_a_named_scenario_refuses_a_parameter_set_to_another_value(native, fmi):
    with _running(native, fmi) as fmu:
        assert _status(lambda: _init(fmu, fmi, {"theta0": 0.1}, {"scenario": 1})) == 3
        assert "parameter theta0=0.10000000000000001 is not used: scenario='nominal' fixes " \
               "theta0=" in fmu.log.text()
        assert "set scenario=3 (custom)" in fmu.log.text()
    with _running(native, fmi) as fmu:      # the scenario's own value is no conflict
        _init(fmu, fmi, {"theta0": plant.SCENARIOS["nominal"].x0[0]}, {"scenario": 1})


@pytest.mark.parametrize("fmi", [2, 3])
def test_a_force_that_is_not_finite_is_discarded_and_the_state_kept(native, fmi):
    with _running(native, fmi) as fmu:
        _init(fmu, fmi)
        before = _get(fmu, fmi, STATES)
        _set_u(fmu, fmi, float("nan"))
        assert _status(lambda: _step(fmu, fmi, 0.0, 1e-3)) == 2
        assert "input u=nan is not allowed" in fmu.log.text()
        assert _get(fmu, fmi, STATES) == before
        _set_u(fmu, fmi, 0.0)
        assert _status(lambda: _step(fmu, fmi, 0.0, -1e-3)) == 3
        assert "h > 0" in fmu.log.text()


@pytest.mark.parametrize("fmi", [2, 3])
def test_fmu_states_restore_and_serialize_and_refuse_garbage(native, fmi):
    with _running(native, fmi) as fmu:
        _init(fmu, fmi)
        _set_u(fmu, fmi, 2.0)
        _step(fmu, fmi, 0.0, 1e-3)
        get = fmu.getFMUstate if fmi == 2 else fmu.getFMUState
        set_ = fmu.setFMUstate if fmi == 2 else fmu.setFMUState
        free = fmu.freeFMUstate if fmi == 2 else fmu.freeFMUState
        ser = fmu.serializeFMUstate if fmi == 2 else fmu.serializeFMUState
        deser = fmu.deSerializeFMUstate if fmi == 2 else fmu.deserializeFMUState
        state = get()
        saved = bytes(ser(state))
        at = _get(fmu, fmi, STATES)
        _step(fmu, fmi, 1e-3, 1e-3)
        after = _get(fmu, fmi, STATES)
        set_(state)
        assert _get(fmu, fmi, STATES) == at
        free(state)
        restored = deser(saved)
        _step(fmu, fmi, 1e-3, 1e-3)
        set_(restored)
        _step(fmu, fmi, 1e-3, 1e-3)
        assert _get(fmu, fmi, STATES) == after
        free(restored)
        assert _status(lambda: deser(b"\0" * len(saved))) == 3
        assert "not a state of this FMU" in fmu.log.text()
        assert _status(lambda: set_(ctypes.c_void_p(12345))) == 3
        assert "was not handed out by this instance" in fmu.log.text()


def test_a_wrong_guid_is_refused_with_a_message(native):
    md = native[2]["md"]
    fmu = FMU2Slave(guid="{not-it}", unzipDirectory=native[2]["dir"],
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="p")
    with pytest.raises(Exception):
        fmu.instantiate()


# ---- hosts ----------------------------------------------------------------------------------

@pytest.mark.parametrize("fmi", [2, 3])
def test_fmpy_runs_model_exchange_with_its_own_solver_close_to_the_rk4_steps(native, fmi):
    """fmpy's CVode on the ME interface against the CS RK4: the same trajectory to the
    integrators' accuracy (the nominal scenario, unforced, 1 s)."""
    path = str(native[fmi]["path"])
    me = simulate_fmu(path, fmi_type="ModelExchange", stop_time=1.0, output_interval=0.01,
                      relative_tolerance=1e-8)
    cs = simulate_fmu(path, fmi_type="CoSimulation", stop_time=1.0, output_interval=0.01,
                      step_size=1e-3)
    for name in STATES:
        assert np.allclose(me[name][-1], cs[name][-1], rtol=1e-5, atol=1e-6), name
    ref = plant.CartPole(plant.CartPoleParams(), plant.SCENARIOS["nominal"])
    for k in range(1000):
        ref.advance(0.0, 1e-3, k * 1e-3)
    assert np.allclose([cs[n][-1] for n in STATES], ref.x, rtol=1e-9, atol=1e-12)


def test_the_closed_loop_gives_the_python_plants_numbers_bit_for_bit(native, tmp_path):
    """`cartpole simulate`'s master with the native plant: the Python plant FMU's result."""
    import build
    from cartpole.cosim.case import Case
    from cartpole.cosim.master import cosimulate

    dist = ROOT / "dist"
    ctrl, py_plant = dist / "CartPoleController.fmu", dist / "CartPolePlant.fmu"
    if not (ctrl.is_file() and py_plant.is_file()):
        pytest.fail("build the FMUs first: python build.py")
    case = Case("astdtsmc", "robust", stop_time=2.0)
    ref = cosimulate(case, str(ctrl), str(py_plant))
    got = cosimulate(case, str(ctrl), str(native[2]["path"]))
    assert np.array_equal(np.asarray(ref), np.asarray(got))
    del build


@pytest.mark.libcosim
def test_libcosim_runs_the_native_plant_like_the_python_plant(native):
    """libcosim's fixed-step engine (FMI 2 CS) on the controller and the native plant."""
    from cartpole.cosim.case import Case
    from cartpole.cosim.engines import run_libcosim

    ctrl, py_plant = ROOT / "dist" / "CartPoleController.fmu", ROOT / "dist" / "CartPolePlant.fmu"
    case = Case("dtsmc", "nominal", stop_time=1.0)
    ref = run_libcosim(case, str(ctrl), str(py_plant))
    got = run_libcosim(case, str(ctrl), str(native[2]["path"]))
    for name in STATES:
        assert np.array_equal(ref[name], got[name]), name


def _rk4_through_derivatives(fmu, fmi, x, t0, step, substeps):
    """The host's own classical RK4 on the model-exchange interface: plant.model.rk4_step's
    stages and times, so it gives the co-simulation step's doubles."""
    set_x = lambda y: fmu.setContinuousStates((ctypes.c_double * 4)(*y), 4)
    dx = (ctypes.c_double * 4)()
    get_dx = fmu.getDerivatives if fmi == 2 else fmu.getContinuousStateDerivatives

    def f(t, y):
        fmu.setTime(t)
        set_x(y)
        get_dx(dx, 4)
        return list(dx)

    h = step / substeps
    for i in range(substeps):
        t, hh = t0 + i * h, 0.5 * h
        k1 = f(t, x)
        k2 = f(t + hh, [a + hh * b for a, b in zip(x, k1)])
        k3 = f(t + hh, [a + hh * b for a, b in zip(x, k2)])
        k4 = f(t + h, [a + h * b for a, b in zip(x, k3)])
        h6 = h / 6.0
        x = [a + h6 * (b + 2.0 * c + 2.0 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]
    set_x(x)
    return x


@pytest.mark.parametrize("fmi,kind", [(2, "me"), (3, "cs"), (3, "me")])
def test_the_closed_loop_through_every_interface_gives_the_masters_numbers(native, fmi, kind):
    """The controller FMU and the native plant through FMI 3.0 CS, or model exchange with
    the host's RK4: the master's FMI 2.0 CS closed loop, bit for bit."""
    from cartpole.cosim.case import Case
    from cartpole.cosim.master import (CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, FmuInstance,
                                       cosimulate)

    ctrl_fmu = ROOT / "dist" / "CartPoleController.fmu"
    case = Case("astdtsmc", "nominal", stop_time=0.5)
    ref = cosimulate(case, str(ctrl_fmu), str(native[2]["path"]))
    ref_x, ref_u = np.column_stack([ref[n] for n in STATES]), ref["u"]
    ctrl = FmuInstance(ctrl_fmu, "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS)
    fmu = _instance(native, fmi, model_exchange=kind == "me")
    try:
        ctrl.initialize(case.controller_values(), 0.0, case.stop_time)
        values = case.plant_values()
        ints = {k: v for k, v in values.items()
                if interface.variable("plant", k).type == "Integer"}
        _init(fmu, fmi, {k: v for k, v in values.items() if k not in ints}, ints)
        if kind == "me":
            fmu.enterContinuousTimeMode()
        x, h = _get(fmu, fmi, STATES), case.step
        for k in range(case.n_steps):
            assert x == list(ref_x[k]), k
            ctrl.in_values[:] = x
            u = ctrl.step(k * h, h)[0]
            assert u == ref_u[k], k
            _set_u(fmu, fmi, u)
            if kind == "cs":
                _step(fmu, fmi, k * h, h)
                x = _get(fmu, fmi, STATES)
            else:
                x = _rk4_through_derivatives(fmu, fmi, x, k * h, h, case.substeps)
        assert x == list(ref_x[case.n_steps])
    finally:
        ctrl.close()
        fmu.freeInstance()


def _c_host(tmp_path, cc, name, extra=()):
    exe = tmp_path / name
    subprocess.run([cc, "-O1", "-Wall", "-Werror", "-o", str(exe), str(HOST_C), *extra],
                   check=True)
    return exe


def _host_args(native, fmi, kind, steps=500):
    md = native[fmi]["md"]
    names = {v.valueReference: v.name for v in md.modelVariables}
    assert [names[i] for i in (0, 1, 2, 3, 4, 9, 20)] == ["u", *STATES, "scenario", "substeps"]
    return [str(fmi), kind, md.guid, str(steps), "0.001", "1.5", "2", "4"]


def _reference(steps=500):
    ref = plant.CartPole(plant.CartPoleParams(), plant.SCENARIOS["robust"], substeps=4)
    return [tuple(ref.advance(1.5, 1e-3, k * 1e-3)) for k in range(steps)]


def _parse(out):
    return [tuple(float.fromhex(v) for v in line.split()) for line in out.split("\n") if line]


@pytest.mark.gcc
@pytest.mark.parametrize("fmi,kind", [(2, "cs"), (2, "me"), (3, "cs"), (3, "me")])
def test_a_plain_c_host_gets_the_python_plants_numbers_through_every_interface(
        native, tmp_path, fmi, kind):
    """CS steps, and ME through the host's own classical RK4, bit for bit the reference."""
    cc = shutil.which("gcc") or shutil.which("cc")
    exe = _c_host(tmp_path, cc, "native_host", ["-ldl"])
    folder = {2: "linux64", 3: "x86_64-linux"}[fmi]
    binary = Path(native[fmi]["dir"]) / "binaries" / folder / "CartPolePlantNative.so"
    proc = subprocess.run([str(exe), str(binary), *_host_args(native, fmi, kind)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert _parse(proc.stdout) == _reference()


WINE = shutil.which("wine64") or shutil.which("wine")
MINGW = shutil.which("x86_64-w64-mingw32-gcc")


@pytest.mark.skipif(not (WINE and MINGW), reason="needs wine and mingw-w64 (.ci/run installs "
                    "gcc-mingw-w64-x86-64 and wine64)")
def test_the_win64_dll_runs_in_a_windows_host_under_wine(native, tmp_path):
    """The mingw-w64 DLL in our C host cross-built for Windows, FMI 2 CS and FMI 3 ME.

    Bit for bit the Linux binary's numbers here: Wine's msvcrt sin and cos gave the same
    doubles as glibc's on these runs; a Windows C runtime whose sin or cos differed in the
    last bit would make the trajectories differ from there on (the only libm calls)."""
    exe = _c_host(tmp_path, MINGW, "native_host.exe")
    env = {"WINEPREFIX": str(tmp_path / "wine"), "WINEDEBUG": "-all", "PATH": "/usr/bin:/bin",
           "HOME": str(tmp_path)}
    for fmi, kind in ((2, "cs"), (3, "me")):
        folder = {2: "win64", 3: "x86_64-windows"}[fmi]
        dll = Path(native[fmi]["dir"]) / "binaries" / folder / "CartPolePlantNative.dll"
        proc = subprocess.run([WINE, str(exe), str(dll), *_host_args(native, fmi, kind)],
                              capture_output=True, text=True, timeout=300, env=env)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert _parse(proc.stdout) == _reference(), (fmi, kind)


def test_the_native_build_is_reproducible(native, tmp_path):
    """Rebuilding unchanged sources gives the same bytes (no timestamps, no image base
    hashed from the temporary path in the DLL)."""
    import build

    again = build.build_native(tmp_path)
    for fmi in (2, 3):
        assert again[native[fmi]["path"].name].read_bytes() == native[fmi]["path"].read_bytes()


# ---- the state mask, call by call, against its own table ------------------------------------

PHASE_BITS = {"INSTANTIATED": 1, "INIT": 2, "STEP": 4, "EVENT": 8, "CONT": 16, "TERMINATED": 32}
GROUPS = {"ANY": 63, "RUNNING": 4 | 8 | 16, "READABLE": 2 | 4 | 8 | 16 | 32,
          "SETTABLE": 1 | 2 | 4 | 8 | 16}


def _mask_table() -> dict:
    """CP_CALLS of the C source: ``{call: mask}``, read from the one table."""
    import re

    text = (ROOT / "fmu_src" / "native" / "cartpole_plant.c").read_text()
    body = text[text.index("#define CP_CALLS(X)"):text.index("#define CALL_ID")]
    table = {}
    for name, mask in re.findall(r"X\((\w+),\s*([^)]*)\)", body):
        table[name] = sum({**PHASE_BITS, **GROUPS}.get(p.strip(), 0) for p in mask.split("|")
                          if p.strip() != "0")
    return table


# How to reach each phase from instantiated, by interface: the calls in order.
PATHS = {
    (2, "cs"): {"INSTANTIATED": [], "INIT": ["enter"], "STEP": ["enter", "exit"],
                "TERMINATED": ["enter", "exit", "terminate"]},
    (2, "me"): {"INSTANTIATED": [], "INIT": ["enter"], "EVENT": ["enter", "exit"],
                "CONT": ["enter", "exit", "cont"], "TERMINATED": ["enter", "exit", "terminate"]},
}
PATHS[3, "cs"], PATHS[3, "me"] = PATHS[2, "cs"], PATHS[2, "me"]
# Calls of simple signatures, each tried in every phase: (name, argument types, arguments).
PROBES = {
    2: [("fmi2SetupExperiment", [ctypes.c_int, ctypes.c_double, ctypes.c_double, ctypes.c_int,
                                 ctypes.c_double], (0, 0.0, 0.0, 0, 1.0)),
        ("fmi2EnterInitializationMode", [], ()), ("fmi2ExitInitializationMode", [], ()),
        ("fmi2Terminate", [], ()), ("fmi2DoStep", [ctypes.c_double, ctypes.c_double,
                                                   ctypes.c_int], (0.0, 1e-3, 1)),
        ("fmi2EnterEventMode", [], ()), ("fmi2EnterContinuousTimeMode", [], ()),
        ("fmi2SetTime", [ctypes.c_double], (0.0,))],
    3: [("fmi3EnterInitializationMode", [ctypes.c_bool, ctypes.c_double, ctypes.c_double,
                                         ctypes.c_bool, ctypes.c_double],
         (False, 0.0, 0.0, False, 1.0)),
        ("fmi3ExitInitializationMode", [], ()), ("fmi3Terminate", [], ()),
        ("fmi3EnterContinuousTimeMode", [], ()), ("fmi3EnterStepMode", [], ()),
        ("fmi3EvaluateDiscreteStates", [], ()), ("fmi3SetTime", [ctypes.c_double], (0.0,))],
}


def _bare(native, fmi, kind):
    """A ctypes instance of the binary with a logger that keeps the messages."""
    folder = {2: "linux64", 3: "x86_64-linux"}[fmi]
    lib = ctypes.CDLL(str(Path(native[fmi]["dir"]) / "binaries" / folder /
                          "CartPolePlantNative.so"))
    messages = []
    guid = native[fmi]["md"].guid.encode()
    if fmi == 2:
        logger = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int,
                                  ctypes.c_char_p, ctypes.c_char_p)(
            lambda env, name, status, cat, msg: messages.append(msg.decode()))
        cb = (ctypes.c_void_p * 5)(ctypes.cast(logger, ctypes.c_void_p), None, None, None, None)
        lib.fmi2Instantiate.restype = ctypes.c_void_p
        lib.fmi2Instantiate.argtypes = [ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                                        ctypes.c_char_p, ctypes.c_void_p, ctypes.c_int,
                                        ctypes.c_int]
        c = lib.fmi2Instantiate(b"p", 0 if kind == "me" else 1, guid, b"", ctypes.byref(cb),
                                0, 0)
        keep = (logger, cb)
    else:
        logger = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_int, ctypes.c_char_p,
                                  ctypes.c_char_p)(
            lambda env, status, cat, msg: messages.append(msg.decode()))
        if kind == "me":
            fn = lib.fmi3InstantiateModelExchange
            fn.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_char_p, ctypes.c_bool,
                           ctypes.c_bool, ctypes.c_void_p, ctypes.c_void_p]
            args = (b"p", guid, None, False, False, None, ctypes.cast(logger, ctypes.c_void_p))
        else:
            fn = lib.fmi3InstantiateCoSimulation
            fn.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_char_p, ctypes.c_bool,
                           ctypes.c_bool, ctypes.c_bool, ctypes.c_bool, ctypes.c_void_p,
                           ctypes.c_size_t, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
            args = (b"p", guid, None, False, False, False, False, None, 0, None,
                    ctypes.cast(logger, ctypes.c_void_p), None)
        fn.restype = ctypes.c_void_p
        c = fn(*args)
        keep = (logger,)
    assert c, messages
    return lib, c, messages, keep


def _call(lib, c, name, argtypes, args):
    fn = getattr(lib, name)
    fn.argtypes = [ctypes.c_void_p, *argtypes]
    fn.restype = ctypes.c_int
    return fn(c, *args)


@pytest.mark.parametrize("fmi,kind", [(2, "cs"), (2, "me"), (3, "cs"), (3, "me")])
def test_every_call_is_refused_exactly_outside_the_phases_of_its_mask(native, fmi, kind):
    """Each probe in each reachable phase: refused with Error and 'is not allowed in' iff
    its row of CP_CALLS leaves that phase out."""
    masks = _mask_table()
    probe = {p[0]: p for p in PROBES[fmi]}
    steps = {step: probe[f"fmi{fmi}{call}"] for step, call in (
        ("enter", "EnterInitializationMode"), ("exit", "ExitInitializationMode"),
        ("terminate", "Terminate"), ("cont", "EnterContinuousTimeMode"))}
    checked = 0
    for phase, path in PATHS[fmi, kind].items():
        for name, argtypes, args in PROBES[fmi]:
            lib, c, messages, keep = _bare(native, fmi, kind)
            try:
                for step in path:
                    assert _call(lib, c, *steps[step]) == 0, (phase, step, messages)
                del messages[:]
                status = _call(lib, c, name, argtypes, args)
                refused = any("is not allowed in" in m for m in messages)
                allowed = bool(masks[name] & PHASE_BITS[phase])
                assert refused == (not allowed), (name, phase, status, messages)
                if refused:
                    assert status == 3
                checked += 1
            finally:
                getattr(lib, f"fmi{fmi}FreeInstance").argtypes = [ctypes.c_void_p]
                getattr(lib, f"fmi{fmi}FreeInstance")(c)
    assert checked >= 20
