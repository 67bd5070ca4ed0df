"""Parameters without sentinels: every legal value (0 included) is used as given, recorded as
read back from the FMUs, and a preset never silently replaces a value a host set."""
import ast
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import controller
import plant
from cartpole import CoSimulationError
from cartpole.cosim.case import PHYSICAL_PARAMETERS, Case
from cartpole.cosim.inprocess import simulate_inprocess
from cartpole.cosim.master import CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, CoSimulation, FmuInstance

STEPS = 20


def _read_back(fmus, case):
    with CoSimulation(case, *fmus) as sim:
        return sim.parameters()


@pytest.mark.parametrize("method", controller.METHODS)
def test_paper_gains_read_back_as_the_preset(fmus, method):
    back = _read_back(fmus, Case(method))["controller"]
    want = controller.preset(method)
    assert back["gains"] == 1
    assert {n: back[n] for n in controller.PRESET_GAINS} == {
        n: getattr(want, n) for n in controller.PRESET_GAINS}


@pytest.mark.parametrize("name", ["none", "nominal", "robust"])
def test_named_scenario_reads_back_its_values(fmus, name):
    back = _read_back(fmus, Case(scenario=name))["plant"]
    assert {n: back[n] for n in plant.SCENARIO_PARAMETERS} == plant.scenario_parameters(
        plant.scenario(name))


def _initialize(path, label, inputs, outputs, values):
    fmu = FmuInstance(path, label, inputs, outputs, logging_on=False)
    try:
        fmu.initialize(values, 0.0, 1.0)
    finally:
        fmu.close()


def test_paper_gains_refuse_a_gain_the_host_set_even_to_its_start_value(fmus):
    # K's start value is 10; DTSMC's preset is 64: the host's explicit 10 is not dropped.
    with pytest.raises(CoSimulationError, match=r"fmi2ExitInitializationMode.*K=10.0 is not "
                                                r"used: gains=1 \(paper\) runs the Table 1 "
                                                r"preset of DTSMC, K=64.0"):
        _initialize(fmus[0], "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS,
                    {"method": 2, "K": 10.0})


def test_named_scenario_refuses_a_value_the_host_set(fmus):
    start = math.radians(-60.0)                     # theta0's start value; robust has -40 deg
    with pytest.raises(CoSimulationError, match=r"theta0=-1.047.* is not used: "
                                                r"scenario='robust' fixes theta0=-0.698"):
        _initialize(fmus[1], "plant", ("u",), ("theta",), {"scenario": 2, "theta0": start})


def test_zero_runs_as_zero(fmus):
    case = Case("astdtsmc", "nominal", stop_time=0.5, plant={"theta0": 0.0, "d1_amp": 0.0})
    with CoSimulation(case, *fmus) as sim:
        back = sim.parameters()["plant"]
        sim.run()
        result = sim.result()
    assert (back["scenario"], back["theta0"], back["d1_amp"], back["d2_amp"]) == (
        3, 0.0, 0.0, 0.0873)
    assert result["theta"][0] == 0.0
    nominal = simulate_inprocess(Case("astdtsmc", "nominal", stop_time=0.5))
    assert nominal["theta"][0] == pytest.approx(math.radians(-60.0))


# Values each parameter may take (its allowed range, 0 included where allowed), kept to
# what a 20-step run survives.
POSITIVE = st.floats(0.05, 100.0)
MASS = st.floats(0.01, 10.0)
SIGNED = st.just(0.0) | st.floats(-1.0, 1.0)
CONTROLLER_VALUES = {
    **{n: POSITIVE for n in ("lambda1", "lambda2", "K", "phi1", "phi2", "L1", "L2", "Gamma",
                             "phi_z")},
    "gamma1": st.floats(0.5, 1.0), "gamma2": st.floats(0.5, 1.0),
    "kappa1": st.floats(0.01, 1.0), "z_U": st.floats(0.01, 0.99), "eps": st.floats(1e-6, 0.1),
    "m_p": MASS, "m_c": MASS, "L": MASS, "g": st.floats(0.1, 20.0),
    "u_max": st.just(0.0) | st.floats(0.0, 100.0),
    "discretization": st.sampled_from(controller.DISCRETIZATIONS),
    **{n: st.floats(0.05, 10.0) for n in ("q_theta", "q_omega", "q_x", "q_v", "r_u")},
    "estimator": st.sampled_from(controller.ESTIMATORS),
    "zdot_cutoff": st.just(0.0) | st.floats(0.0, 1000.0),
    "phi_st": st.just(0.0) | st.floats(0.0, 10.0),
}
PLANT_VALUES = {
    "m_p": MASS, "m_c": MASS, "L": MASS, "g": st.floats(0.1, 20.0),
    "theta0": st.just(0.0) | st.floats(-0.5, 0.5),
    **{n: SIGNED for n in ("omega0", "x0", "v0", "d1_amp", "d2_amp", "df1_amp", "df2_amp")},
    "d_freq": st.just(0.0) | st.floats(-10.0, 10.0),
    "d_phase": st.just(0.0) | st.floats(-math.pi, math.pi),
}
CASE_VALUES = {"method": st.sampled_from(controller.METHODS),
               "step": st.floats(1e-4, 1e-2), "substeps": st.integers(1, 8)}


def test_every_fmu_parameter_has_a_strategy(fmus):
    from fmpy import read_model_description

    names = set()
    for which, path in zip(("controller", "plant"), fmus):
        names |= {(which, v.name) for v in read_model_description(str(path)).modelVariables
                  if v.causality == "parameter"}
    covered = ({("controller", n) for n in CONTROLLER_VALUES}
               | {("plant", n) for n in PLANT_VALUES}
               | {("controller", "method"), ("controller", "Ts"), ("plant", "substeps")})
    # The preset choices themselves follow from the values: tested above.
    assert names - covered == {("controller", "gains"), ("plant", "scenario")}


@pytest.fixture(scope="module")
def sim(fmus):
    with CoSimulation(Case(stop_time=STEPS * 1e-3), *fmus) as s:
        yield s


def _case(**over):
    step = over.pop("step", 1e-3)
    gains, plant_values = over.pop("gains", {}), over.pop("plant", {})
    return Case(stop_time=STEPS * step, step=step, gains=gains, plant=plant_values, **over)


def _check_recorded_and_used(sim, case, which, fmu_name, value):
    sim.reset(case)
    back = sim.parameters()[which][fmu_name]
    assert back == value, f"{which} {fmu_name}: set {value!r}, the FMU runs {back!r}"
    sim.run()
    fmu_run = sim.result()
    library_run = simulate_inprocess(case)
    # The FMU runs the very value: its run is the library's run with it, bit for bit.
    assert np.array_equal(fmu_run.view("f8"), library_run.view("f8"), equal_nan=True)


PROPERTY = settings(max_examples=15, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.mark.parametrize("name", sorted(CONTROLLER_VALUES))
@PROPERTY
@given(data=st.data())
def test_every_controller_value_is_recorded_and_used(sim, name, data):
    value = data.draw(CONTROLLER_VALUES[name], label=name)
    # a method whose law reads it (another's is refused: tests/cli/test_unused_parameters.py)
    method = data.draw(st.sampled_from(controller.methods_using(name)), label="method")
    if name == "kappa1" and method == "adtsmc":
        value = min(value, 1.0 / controller.preset(method).gamma1)
    case = _case(method=method, gains={name: value})
    codes = {n: {label: c for c, label in table.items()} for n, table in (
        ("discretization", controller.DISCRETIZATION_CODES),
        ("estimator", controller.ESTIMATOR_CODES))}
    _check_recorded_and_used(sim, case, "controller", name,
                             codes[name][value] if name in codes else value)


@pytest.mark.parametrize("name", sorted(PLANT_VALUES))
@PROPERTY
@given(data=st.data())
def test_every_plant_value_is_recorded_and_used(sim, name, data):
    value = data.draw(PLANT_VALUES[name], label=name)
    scenario = data.draw(st.sampled_from(sorted(plant.SCENARIOS)), label="scenario")
    case = _case(scenario=scenario, plant={name: value})
    _check_recorded_and_used(sim, case, "plant", name, value)
    if name not in PHYSICAL_PARAMETERS:
        assert sim.parameters()["plant"]["scenario"] == 3       # custom: runs it as given


@pytest.mark.parametrize("name, fmu_name", [("method", "method"), ("step", "Ts"),
                                            ("substeps", "substeps")])
@PROPERTY
@given(data=st.data())
def test_case_values_are_recorded_and_used(sim, name, fmu_name, data):
    value = data.draw(CASE_VALUES[name], label=name)
    which = "plant" if name == "substeps" else "controller"
    want = {n: c for c, n in controller.METHOD_CODES.items()}.get(value, value)
    _check_recorded_and_used(sim, _case(**{name: value}), which, fmu_name, want)


def test_effective_parameters_logged_by_the_fmu_match_the_read_back(fmus):
    case = Case("dtsmc", gains={"K": 0.5, "u_max": 0.0})
    with CoSimulation(case, *fmus) as sim:
        logged = [m for m in sim.ctrl.log if "effective parameters:" in m]
        back = sim.parameters()["controller"]
    effective = ast.literal_eval(logged[-1].split("effective parameters: ", 1)[1])
    assert effective["K"] == back["K"] == 0.5 and effective["u_max"] == back["u_max"] == 0.0
