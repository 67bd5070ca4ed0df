"""The same two FMUs in other co-simulation engines, results in our row layout.

- :func:`run_libcosim`: OSP libcosim (C++) through ``libcosimpy``, the FMUs
  connected by hand, or loaded from ``CartPole.ssp`` (``ssp=...``);
- :func:`run_simulate_ssp`: FMPy's ``simulate_ssp`` on ``CartPole.ssp``.

Both engines couple Jacobi-style: every FMU steps on the values exchanged at
the end of the previous step, so the plant applies each force one step late.
libcosim starts from the FMUs' initial outputs (our ``coupling='jacobi'``);
FMPy's ``simulate_ssp`` starts every connector at 0 (our
``coupling='jacobi', zero_initial_connectors=True``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from cartpole.cosim import paths
from cartpole.cosim.case import Case
from cartpole.cosim.master import CONTROLLER_OUTPUTS, PLANT_OUTPUTS
from cartpole.results.records import FIELDS, as_result
from cartpole.errors import InvalidValueError, RunError

NS_PER_S = 1_000_000_000


def _fmi_versions(controller_fmu, plant_fmu, ssp) -> dict:
    """``{what: fmiVersion}`` of the FMUs a run would load (those inside ``ssp`` with it)."""
    import io
    import xml.etree.ElementTree as ET
    import zipfile

    def version(data) -> str:
        with zipfile.ZipFile(data) as z:
            return ET.fromstring(z.read("modelDescription.xml")).get("fmiVersion")

    if ssp is None:
        return {str(controller_fmu): version(controller_fmu), str(plant_fmu): version(plant_fmu)}
    with zipfile.ZipFile(ssp) as z:
        return {f"{ssp}:{n}": version(io.BytesIO(z.read(n))) for n in z.namelist()
                if n.endswith(".fmu")}


def _rows(case: Case, times, x, u) -> np.ndarray:
    """Our layout from per-step plant outputs ``x`` (rows k: x_k) and controller
    outputs ``u`` (row k: the sample taken at t_k)."""
    n = case.n_steps
    rows = np.empty((n + 1, len(FIELDS)))
    rows[:, 0] = times
    rows[:, 1:5] = x
    rows[:, 5:] = u
    return as_result(rows)


def run_libcosim(case: Case, controller_fmu=paths.CONTROLLER_FMU,
                 plant_fmu=paths.PLANT_FMU, ssp=None) -> np.ndarray:
    """Run ``case`` in libcosim's fixed-step (Jacobi) algorithm.

    With ``ssp``, the system, connections and default parameter sets come from
    that ``CartPole.ssp``; the case's values are then applied over them.
    """
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    # libcosimpy 0.0.6 loads FMI 1.0 and 2.0 FMUs only; an FMI 3.0 one crashes the process
    for what, version in _fmi_versions(controller_fmu, plant_fmu, ssp).items():
        if version != "2.0":
            raise InvalidValueError(f"libcosim runs FMI 2.0 FMUs only: {what} is FMI "
                                    f"{version}; give the FMI 2.0 FMU (dist/)")
    log_output_level(CosimLogLevel.WARNING)
    step_ns = int(round(case.step * NS_PER_S))
    n = case.n_steps
    if ssp is None:
        ex = CosimExecution.from_step_size(step_size=step_ns)
        c = ex.add_local_slave(CosimLocalSlave(fmu_path=str(Path(controller_fmu).resolve()),
                                               instance_name="controller"))
        p = ex.add_local_slave(CosimLocalSlave(fmu_path=str(Path(plant_fmu).resolve()),
                                               instance_name="plant"))
    else:
        ex = CosimExecution.from_ssp_file(str(Path(ssp).resolve()), step_size=step_ns)
        index = {i.name.decode(): i.index for i in ex.slave_infos()}
        c, p = index["controller"], index["plant"]
    cv = {v.name.decode(): (v.reference, v.type) for v in ex.slave_variables(c)}
    pv = {v.name.decode(): (v.reference, v.type) for v in ex.slave_variables(p)}
    if ssp is None:
        for name in PLANT_OUTPUTS:
            ex.connect_real_variables(p, pv[name][0], c, cv[name][0])
        ex.connect_real_variables(c, cv["u"][0], p, pv["u"][0])
    for slave, names, values in ((c, cv, case.controller_values()), (p, pv, case.plant_values())):
        for name, value in values.items():
            ref, _ = names[name]
            if isinstance(value, int) and not isinstance(value, bool):
                ex.integer_initial_value(slave, ref, value)
            else:
                ex.real_initial_value(slave, ref, float(value))
    series = CosimObserver.create_time_series(buffer_size=n + 2)
    ex.add_observer(series)
    for name in PLANT_OUTPUTS:
        series.start_time_series(p, pv[name][0], CosimVariableType.REAL)
    for name in CONTROLLER_OUTPUTS:
        series.start_time_series(c, cv[name][0], CosimVariableType.REAL)
    if not ex.simulate_until(target_time=n * step_ns):
        raise RunError(f"libcosim stopped before t={case.stop_time} s")

    def samples(slave, ref):
        # libcosimpy 0.0.6 trims one sample off the end for each step number 0 it
        # returns: fetch step 0 (asking for two) and steps 1..n apart.
        t0, _, v0 = series.time_series_real_samples(slave, ref, from_step=0, sample_count=2)
        t1, _, v1 = series.time_series_real_samples(slave, ref, from_step=1, sample_count=n)
        times, values = list(t0) + list(t1), list(v0) + list(v1)
        if len(values) != n + 1:
            raise RunError(f"libcosim recorded {len(values)} samples, expected {n + 1}")
        return np.asarray(times) / NS_PER_S, np.asarray(values)

    times, _ = samples(p, pv["theta"][0])
    x = np.column_stack([samples(p, pv[name][0])[1] for name in PLANT_OUTPUTS])
    after = np.column_stack([samples(c, cv[name][0])[1] for name in CONTROLLER_OUTPUTS])
    # libcosim's step k shows the controller's outputs after k steps: the sample of t_(k-1).
    u = np.vstack([after[1:], after[-1:]])
    return _rows(case, times, x, u)


def ssp_parameter_set(ssp, method: str, scenario: str):
    """FMPy ``ParameterSet`` of the SSP's sets for ``method`` and ``scenario``, with the
    component prefixes ``simulate_ssp`` expects (it ignores the SSD's ParameterBindings)."""
    from fmpy.ssp.ssd import ParameterSet, read_ssv

    combined = ParameterSet(name=f"{method}+{scenario}")
    for component, name in (("controller", method), ("plant", scenario)):
        for parameter in read_ssv(str(ssp), resource=f"resources/{name}.ssv").parameters:
            parameter.name = f"{component}.{parameter.name}"
            combined.parameters.append(parameter)
    return combined


def run_simulate_ssp(case: Case, ssp=paths.SSP) -> np.ndarray:
    """Run the SSP in FMPy's ``simulate_ssp``, with the parameter sets of ``case.method``
    and ``case.scenario`` (the case's other overrides are not applied: FMPy takes one set)."""
    from fmpy.ssp.simulation import simulate_ssp

    if case.gains or case.plant or case.substeps != 4:
        raise InvalidValueError("run_simulate_ssp runs the SSP's parameter sets only: the case may "
                         "not override gains, plant parameters or substeps")
    n = case.n_steps
    r = simulate_ssp(str(ssp), stop_time=case.stop_time, step_size=case.step,
                     parameter_set=ssp_parameter_set(ssp, case.method, case.scenario))
    if len(r) < n:
        raise RunError(f"simulate_ssp returned {len(r)} steps, expected {n}")
    r = r[:n]
    # Row k of simulate_ssp holds the values after the step from t_k: plant x_(k+1),
    # controller outputs of the sample at t_k.
    from plant import scenario_from_parameters
    x0 = scenario_from_parameters(case.scenario).x0
    x = np.vstack([np.asarray(x0)[None, :],
                   np.column_stack([r[f"plant.{name}"] for name in PLANT_OUTPUTS])])
    after = np.column_stack([r[f"controller.{name}"] for name in CONTROLLER_OUTPUTS])
    u = np.vstack([after, after[-1:]])
    times = np.arange(n + 1) * case.step
    return _rows(case, times, x, u)
