"""Every FMU parameter out of range: fmi2Error and a log message naming it and its range."""
import math

import pytest
from fmpy import read_model_description

import controller
import plant
from cartpole import CoSimulationError
from cartpole.cosim.master import CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, PLANT_OUTPUTS, FmuInstance

POSITIVE = "it must be > 0"
FINITE = "it must be a finite number"
MASS = "it must lie in (0, 10000] kg"            # the plant's and the law's model alike
CONTROLLER_BAD = {
    "method": (7, "use 1 (DSMC), 2 (DTSMC), 3 (ADTSMC), 4 (ASTDTSMC)"),
    "gains": (2, "use 0 (custom), 1 (paper)"),
    "Ts": (2.0, "it must lie in (0, 1] s"), "phi_z": (-15.0, POSITIVE), "z_U": (1.0, "it must lie in (0, 1)"),
    "eps": (-1e-4, POSITIVE), "m_p": (-0.05, MASS), "m_c": (2e4, MASS),
    "L": (-0.5, "it must lie in (0, 100] m"), "g": (-9.8, "it must lie in (0, 100] m/s2"), "lambda1": (-6.0, POSITIVE),
    "lambda2": (-0.7, POSITIVE), "gamma1": (1.5, "it must lie in (0, 1]"),
    "gamma2": (-0.5, "it must lie in (0, 1]"), "K": (-10.0, POSITIVE), "phi1": (-5.0, POSITIVE),
    "phi2": (-5.0, POSITIVE), "kappa1": (-0.41, POSITIVE), "L1": (-50.0, POSITIVE),
    "L2": (-1.0, POSITIVE), "Gamma": (-10.0, POSITIVE),
    "discretization": (3, "use 1 (explicit), 2 (implicit)"),
    "u_max": (-5.0, "it must be >= 0 (0: no limit)"),
    **{n: (v, f"it must lie in [1e-06, 1e+06] {u}") for n, v, u in (
        ("q_theta", -0.1, "rad"), ("q_omega", 0.0, "rad/s"), ("q_x", -1.0, "m"),
        ("q_v", -0.5, "m/s"), ("r_u", 0.0, "N"))},
    "estimator": (3, "use 0 (inputs), 1 (difference), 2 (kalman)"),
    "zdot_cutoff": (-1.0, "it must be >= 0 (0: unfiltered)"),
    "phi_st": (-0.1, "it must be >= 0 (0: the paper's law)"),
}
PLANT_BAD = {
    "m_p": (-0.05, MASS), "m_c": (2e4, MASS), "L": (100.5, "it must lie in (0, 100] m"),
    "g": (math.inf, FINITE),
    "scenario": (4, "use 0 (none), 1 (nominal), 2 (robust), 3 (custom)"),
    "theta0": (math.inf, FINITE), "omega0": (-math.inf, FINITE), "x0": (math.nan, FINITE),
    "v0": (math.inf, FINITE), "d1_amp": (math.inf, FINITE), "d2_amp": (math.nan, FINITE),
    "d_freq": (math.inf, FINITE), "d_phase": (math.nan, FINITE), "df1_amp": (math.inf, FINITE),
    "df2_amp": (-math.inf, FINITE), "substeps": (0, "it must be an integer from 1 to 10000"),
}
FMUS = {"controller": (0, CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, CONTROLLER_BAD),
        "plant": (1, ("u",), PLANT_OUTPUTS, PLANT_BAD)}


@pytest.mark.parametrize("which", FMUS)
def test_every_parameter_has_a_bad_value_case(fmus, which):
    index, _, _, bad = FMUS[which]
    md = read_model_description(str(fmus[index]))
    assert {v.name for v in md.modelVariables if v.causality == "parameter"} == set(bad)


CASES = [(which, name) for which, (_, _, _, bad) in FMUS.items() for name in bad]


@pytest.mark.parametrize("which, name", CASES)
def test_out_of_range_parameter_is_fmi2error_naming_it(fmus, which, name):
    index, inputs, outputs, bad = FMUS[which]
    value, allowed = bad[name]
    # A gain or scenario value is checked against its range where it is used as given.
    values = {name: value}
    if name in controller.PRESET_GAINS:
        values = {"gains": 0, **values}
    elif name in plant.SCENARIO_PARAMETERS:
        values = {"scenario": 3, **values}
    fmu = FmuInstance(fmus[index], which, inputs, outputs, logging_on=False)
    try:
        with pytest.raises(CoSimulationError) as err:
            fmu.initialize(values, 0.0, 1.0)
    finally:
        fmu.close()
    msg = str(err.value)
    assert "fmi2ExitInitializationMode failed with status error" in msg
    assert f"[error] parameter {name}={value!r} is not allowed: {allowed}" in msg


def _declared(path):
    md = read_model_description(str(path))
    return [(v.name, v.type, v.min, v.max) for v in md.modelVariables
            if v.causality == "parameter"]


@pytest.mark.parametrize("which", FMUS)
def test_the_declared_range_is_the_accepted_range(fmus, which):
    """Each bound a host reads is accepted, and the next value beyond it refused."""
    index, inputs, outputs, _ = FMUS[which]
    declared = _declared(fmus[index])
    # Issue 11: a host reads a maximum for Ts and substeps (the work of one doStep) and for
    # the physical constants.
    bounded = {"controller": {"Ts", "m_p", "m_c", "L", "g"},
               "plant": {"substeps", "m_p", "m_c", "L", "g"}}[which]
    assert bounded <= {name for name, _, _, hi in declared if hi is not None}, declared
    fmu = FmuInstance(fmus[index], which, inputs, outputs, logging_on=False)
    cases = []
    for name, kind, lo, hi in declared:
        for bound, outward in ((lo, -math.inf), (hi, math.inf)):
            if bound is None:
                continue
            inside = int(bound) if kind == "Integer" else float(bound)
            outside = inside + (1 if outward > 0 else -1) if kind == "Integer" else \
                math.nextafter(inside, outward)
            cases += [(name, inside, True), (name, outside, False)]
    assert len(cases) >= 14
    try:
        for name, value, accepted in cases:
            values = {name: value}
            if name in controller.PRESET_GAINS:
                values = {"gains": 0, **values}
            elif name in plant.SCENARIO_PARAMETERS:
                values = {"scenario": 3, **values}
            if which == "controller" and name != "method":   # a law that reads it
                values["method"] = values.get("method", controller.METHODS.index(
                    controller.methods_using(name)[0]) + 1)
            fmu.fmu.reset()
            fmu.errors_logged = 0
            fmu.log.clear()
            if accepted:
                fmu.initialize(values, 0.0, 1.0)
                assert fmu.parameters()[name] == value
            else:
                with pytest.raises(CoSimulationError, match=f"{name}={value!r} is not allowed"):
                    fmu.initialize(values, 0.0, 1.0)
    finally:
        fmu.close()
