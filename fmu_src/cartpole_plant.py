"""Plant FMU: the perturbed cart pole of eq. (29), RK4 between communication points.

Kept thin: the model lives in the bundled ``plant`` package; build.py bundles
this module as ``<module>_lib.slave`` beside it.
"""
import math

from pythonfmu.default_experiment import DefaultExperiment

from . import fmu_support as support
from . import plant
from .plant import interface

_INF = math.inf


class CartPolePlant(support.Slave):
    author = "cartpole-smc"
    description = ("Cart pole of eq. (29) (Mobayen et al., ISA Trans. 2018) with the paper's "
                   "perturbations, fixed-step RK4. A named scenario fixes the initial state and "
                   "perturbations, scenario = 3 (custom) runs them as given; every parameter "
                   "reads back the value that runs.")
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=10.0, step_size=1e-3)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.declare(interface.PLANT, interface.UNITS)
        # A step writes the state with one slice.
        self._state = self.shared_slice(interface.names(interface.PLANT, "output"))
        self._sim = None

    def _make_sim(self, set_by_host=()):
        params = plant.CartPoleParams(**self.parameter_values(plant.PHYSICAL_PARAMETERS))
        sc = plant.scenario_from_parameters(self.scenario, set_by_host,
                                            **self.parameter_values(plant.SCENARIO_PARAMETERS))
        return plant.CartPole(params, sc, substeps=int(self.substeps))

    def exit_initialization_mode(self):
        self.error = None
        self._sim = None
        try:
            self._sim = self._make_sim(self.set_by_host)
        except ValueError as exc:
            self.fail(f"parameter {exc}")
            return
        # Every parameter now reads back what runs (the scenario's values if named).
        self.publish(plant.scenario_parameters(self._sim.scenario))
        self._publish()
        self.log(f"plant {self._sim.params}, scenario {self._sim.scenario}")

    def internal_state(self):
        return None if self._sim is None else list(self._sim.get_state())

    def check_internal_state(self, internal):
        if internal is not None and not (support.finite_numbers(internal)
                                         and len(internal) == 5):
            raise ValueError(f"the state's plant state {str(internal)[:200]} is not allowed: "
                             "the time and the four states, five finite numbers")

    def restore_internal_state(self, state):
        self._sim = None
        if state is not None:
            self._sim = self._make_sim()
            self._sim.set_state(state)

    def _publish(self):
        self._reals[self._state] = self._sim.x

    def do_step(self, current_time, step_size):
        if self._sim is None:
            return self.refuse_step(current_time)
        # the common case in one comparison (false for NaN too); step_allowed says why not
        if not (0.0 < step_size < _INF and -_INF < current_time < _INF) and \
                not self.step_allowed(current_time, step_size, zero_ok=False):
            return False
        u = self.u
        if not -_INF < u < _INF:
            self.log(f"t={current_time:.9g} s: input u={u!r} is not allowed: the force "
                     "must be a finite number; the state is left as it was",
                     support.Status.discard)
            return False
        sim = self._sim
        before = sim.get_state()
        try:
            x = sim.advance(u, step_size, current_time)
            ok = all(-_INF < v < _INF for v in x) and -_INF < sim.t < _INF
        except (ArithmeticError, ValueError):    # a sine of an overflowed argument, ...
            ok = False
        if not ok:
            sim.set_state(before)
            self.log(f"fmi2DoStep(t={current_time!r}, h={step_size!r}) with u={u!r}: the "
                     f"state would leave the finite numbers (from theta, omega, x, v = "
                     f"{', '.join(repr(v) for v in before[1:])}, {sim.substeps} RK4 substeps "
                     f"of {step_size / sim.substeps!r} s); allowed: a step and a force whose "
                     "integration stays finite; the state is left as it was",
                     support.Status.discard)
            return False
        self._publish()
        return True
