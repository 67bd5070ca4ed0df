"""The controller FMU's tunable gains: declared tunable, set between steps through FMI,
validated, refused out of range with fmi2Error and a logged message, nothing else changed."""
import xml.etree.ElementTree as ET
import zipfile

import pytest
from fmpy.fmi2 import fmi2Real, fmi2ValueReference

import controller
from cartpole.cosim.master import CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, FmuInstance
from cartpole.hil.live.tuning import set_gain, tunable_gains
from plant import interface


def _instance(fmus, method="astdtsmc", **gains):
    c = FmuInstance(fmus[0], "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS,
                    logging_on=False)
    c.initialize(controller.fmu_parameters(controller.preset(method, **gains)), 0.0, 10.0)
    return c


def _steps(c, n, t0=0.0):
    out = []
    for k in range(n):
        c.in_values[0], c.in_values[1] = 0.05 - 0.001 * k, -0.2
        out.append(c.step(t0 + k * 1e-3, 1e-3)[0])
    return out


def test_the_model_description_declares_exactly_the_tunable_gains(fmus):
    with zipfile.ZipFile(fmus[0]) as z:
        root = ET.fromstring(z.read("modelDescription.xml"))
    tunable = [sv.get("name") for sv in root.iter("ScalarVariable")
               if sv.get("variability") == "tunable"]
    assert tunable == list(interface.TUNABLE_GAINS)
    assert all(sv.get("causality") == "parameter" for sv in root.iter("ScalarVariable")
               if sv.get("variability") == "tunable")


def test_a_gain_set_between_steps_runs_from_the_next_step(fmus):
    tuned, twin = _instance(fmus), _instance(fmus)
    try:
        assert _steps(tuned, 20) == _steps(twin, 20)
        ok, old, new, message = set_gain(tuned, "L1", 80.0)
        assert (ok, old, new, message) == (True, 50.0, 80.0, "")
        assert tunable_gains(tuned)["L1"][0] == 80.0
        after, untouched = _steps(tuned, 5, 0.02), _steps(twin, 5, 0.02)
        assert after[0] != untouched[0]
        # The law's state was kept: the same as a law retuned in Python at that sample.
        law = controller.make_controller(controller.preset("astdtsmc"))
        for k in range(20):
            law.step(0.05 - 0.001 * k, -0.2, 0.0, 0.0)
        controller.retune(law, L1=80.0)
        assert after[0] == pytest.approx(law.step(0.05, -0.2, 0.0, 0.0), rel=1e-12)
    finally:
        tuned.close()
        twin.close()


@pytest.mark.parametrize("value, why", [(-1.0, "it must be > 0"), (0.0, "it must be > 0"),
                                        (float("nan"), "it must be a finite number"),
                                        (float("inf"), "it must be a finite number")])
def test_an_out_of_range_gain_is_refused_with_fmi2error_and_nothing_changes(fmus, value, why):
    tuned, twin = _instance(fmus), _instance(fmus)
    try:
        _steps(tuned, 10), _steps(twin, 10)
        var = tuned.vars["L1"]
        status = tuned.set_real(tuned.component, (fmi2ValueReference * 1)(var.valueReference),
                                1, (fmi2Real * 1)(value))
        assert status == 3                              # fmi2Error
        assert any(f"L1={value!r} is not allowed: {why}" in m for m in tuned.log), tuned.log
        assert tunable_gains(tuned)["L1"][0] == 50.0
        assert _steps(tuned, 5, 0.01) == _steps(twin, 5, 0.01)
    finally:
        tuned.close()
        twin.close()


def test_one_refused_value_of_a_call_refuses_the_whole_call(fmus):
    c = _instance(fmus)
    try:
        vrs = [c.vars[n].valueReference for n in ("L1", "L2")]
        status = c.set_real(c.component, (fmi2ValueReference * 2)(*vrs), 2,
                            (fmi2Real * 2)(70.0, -3.0))
        assert status == 3
        assert (tunable_gains(c)["L1"][0], tunable_gains(c)["L2"][0]) == (50.0, 1.0)
    finally:
        c.close()


def test_a_fixed_parameter_stays_refused_after_initialization(fmus):
    c = _instance(fmus)
    try:
        var = c.vars["gamma1"]
        status = c.set_real(c.component, (fmi2ValueReference * 1)(var.valueReference), 1,
                            (fmi2Real * 1)(0.5))
        assert status == 3 and any("is a fixed parameter" in m for m in c.log), c.log
    finally:
        c.close()


def test_lqr_and_the_paper_preset_take_no_gain_mid_run(fmus):
    lqr = _instance(fmus, "lqr")
    try:
        assert tunable_gains(lqr, "lqr") == {}
        ok, _, _, message = set_gain(lqr, "K", 20.0)
        assert not ok and "LQR" in message
    finally:
        lqr.close()
    paper = FmuInstance(fmus[0], "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS,
                        logging_on=False)
    try:
        paper.initialize({"method": 4, "gains": 1}, 0.0, 10.0)
        ok, old, new, message = set_gain(paper, "L1", 60.0)
        assert not ok and old == new == 50.0 and "gains = 0" in message
    finally:
        paper.close()
