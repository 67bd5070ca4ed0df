"""A gain the chosen law does not read is refused, naming the laws that read it: on the
command line, in a Case, in a rig study's candidates, in a HIL config and in the controller
FMU (fmi2Error with the message through the FMI logger), never run as if unset."""
import pytest

import controller
from plant import interface

from cartpole.cli import main
from cartpole.cosim.case import Case
from cartpole.cosim.master import CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, CoSimulationError, \
    FmuInstance
from cartpole.errors import ExitStatus, InvalidValueError


def test_the_table_names_laws_that_exist_and_parameters_the_fmu_has():
    names = {v.name for v in interface.CONTROLLER if v.causality == "parameter"}
    for name, users in interface.USED_BY.items():
        assert name in names and users and set(users) <= set(controller.METHODS), name
    assert controller.methods_using("K") == ("dsmc", "dtsmc", "adtsmc")
    assert controller.methods_using("Ts") == controller.METHODS     # every law reads it


@pytest.mark.parametrize("name", sorted(interface.USED_BY))
def test_each_law_reads_what_the_table_says(name):
    """The table against the laws: a law that ignores a parameter runs the same with another
    value of it; one that reads it runs differently (the same sample, one value changed)."""
    import dataclasses

    # a value that matters where it is read: those that start at 0 (off) switched on, the
    # floor eps above |x1 - z|, the others halved
    other = {"discretization": "implicit", "zdot_cutoff": 5.0, "phi_st": 50.0,
             "eps": 10.0}.get(name)
    samples = [(0.3 - 0.01 * k, -0.2 + 0.02 * k, 0.1 + 0.01 * k, 0.05 * k) for k in range(5)]
    for method in controller.METHODS:
        # eps floors |x1 - z|^(gamma1 - 1): with DSMC's linear gamma1 = 1 it has no effect
        base = controller.preset(method, u_max=0.0, **({"gamma1": 0.9} if name == "eps" else {}))
        value = other if other is not None else getattr(base, name) * 0.5
        changed = dataclasses.replace(base, **{name: value})
        forces = []
        for params in (base, changed):
            law = controller.make_controller(params)
            forces.append([law.step(*x) for x in samples])
        reads = forces[0] != forces[1]
        assert reads == (method in interface.USED_BY[name]), (name, method, forces)


def test_check_used_is_strict_for_a_user_and_lenient_for_a_start_value():
    with pytest.raises(ValueError, match=r"K=5.0 is not used by ASTDTSMC: it is a parameter of "
                                         r"DSMC, DTSMC, ADTSMC only"):
        controller.check_used("astdtsmc", {"K": 5.0})
    controller.check_used("astdtsmc", {"K": 10.0})                    # its start value
    with pytest.raises(ValueError, match="K=10.0 is not used by ASTDTSMC"):
        controller.check_used("astdtsmc", {"K": 10.0}, strict=True)    # a user named it
    controller.check_used("dsmc", {"K": 5.0, "m_p": 1.0}, strict=True)


def test_simulate_refuses_a_gain_the_method_does_not_use(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "--inprocess", "--set", "K=5"]) == ExitStatus.USAGE
    err = capsys.readouterr().err
    assert err == ("cartpole simulate: error: --set K=5.0 is not used by ASTDTSMC: it is a "
                   "parameter of DSMC, DTSMC, ADTSMC only; leave it unset, or choose one of "
                   "those methods (--method astdtsmc)\n")
    assert main(["simulate", "--inprocess", "--method", "lqr", "--set", "lambda1=3"]) == 2
    assert "lambda1=3.0 is not used by LQR: it is a parameter of DSMC, DTSMC, ADTSMC, " \
           "ASTDTSMC only" in capsys.readouterr().err
    assert main(["simulate", "--inprocess", "--method", "dsmc", "--discretization",
                 "implicit"]) == 2
    assert "discretization='implicit' is not used by DSMC: it is a parameter of ASTDTSMC " \
           "only" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
    # the method that uses it runs
    assert main(["simulate", "--inprocess", "--method", "dsmc", "--set", "K=5",
                 "--stop-time", "0.01"]) == ExitStatus.OK


def test_a_case_a_rig_study_and_a_hil_config_refuse_it():
    from cartpole.hil.master import HilConfig
    from cartpole.studies.rig_study import RigStudy

    with pytest.raises(InvalidValueError, match="L1=5.0 is not used by DSMC"):
        Case("dsmc", gains={"L1": 5.0})
    Case("dsmc", gains={"L1": 50.0})                 # the start value: as if unset, allowed
    with pytest.raises(InvalidValueError, match=r"candidate \{'K': 5.0\} of astdtsmc: K=5.0 "
                                                r"is not used by ASTDTSMC"):
        RigStudy(methods=["astdtsmc"], candidates={"astdtsmc": [{"K": 5.0}]})
    with pytest.raises(InvalidValueError, match="discretization='implicit' is not used by "
                                                "LQR"):
        HilConfig(method=5, discretization=2)


def _initialize(path, values):
    fmu = FmuInstance(path, "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS,
                      logging_on=False)
    try:
        fmu.initialize(values, 0.0, 1.0)
        return fmu.parameters()
    finally:
        fmu.close()


@pytest.mark.parametrize("gains", [0, 1])
def test_the_controller_fmu_refuses_a_gain_of_another_law_with_fmi2error(fmus, gains):
    """The FMU checks at fmi2ExitInitializationMode, once method and every parameter are set,
    so the order a host sets them in does not matter."""
    with pytest.raises(CoSimulationError, match=r"fmi2ExitInitializationMode.*K=5.0 is not "
                       r"used by ASTDTSMC: it is a parameter of DSMC, DTSMC, ADTSMC only"):
        _initialize(fmus[0], {"K": 5.0, "method": 4, "gains": gains})
    with pytest.raises(CoSimulationError, match=r"q_x=0.3 is not used by DTSMC"):
        _initialize(fmus[0], {"method": 2, "gains": gains, "q_x": 0.3})
    # A host that sets every start value (many tools do) runs.
    starts = interface.starts(interface.CONTROLLER)
    ran = _initialize(fmus[0], {**{n: starts[n] for n in interface.USED_BY}, "method": 4,
                                "gains": gains})
    assert ran["K"] == starts["K"]
