"""Controller FMU: the four sliding-mode laws and the LQR baseline behind FMI 2 co-simulation.

Kept thin: the laws live in the bundled ``controller`` package. build.py
bundles this module as ``<module>_lib.slave``, beside that package (and ``plant``,
the nominal model), so that this FMU never imports a copy of the project loaded
by its host.
"""
import math

from . import controller
from . import fmu_support as support
from .plant import interface
from .plant import model as plant_model

# What the host may set besides the choices `method`, `gains`, `discretization`, `estimator`.
VALUES = tuple(n for n in interface.names(interface.CONTROLLER, "parameter")
               if n not in ("method", "gains", "discretization", "estimator"))


# The gains a host may set between steps (variability="tunable"), by value reference on use.
TUNABLE = frozenset(interface.TUNABLE_GAINS)

MAX_SAMPLES_PER_STEP = 1_000_000
# The force, then the law's diagnostics as do_step writes them (law.S1, ..., law.w).
OUTPUTS = ("u", "S1", "S2", "z", "beta_hat", "w")
_INF = math.inf


class CartPoleController(support.Slave):
    author = "cartpole-smc"
    description = ("Sampled sliding-mode controllers of the cart pole (DSMC, DTSMC, ADTSMC, "
                   "ASTDTSMC; Mobayen et al., ISA Trans. 2018) and an LQR baseline. gains = 1 runs the Table 1 "
                   "preset of `method`, gains = 0 the gain parameters as given; every "
                   "parameter reads back the value that runs.")
    default_experiment = support.DefaultExperiment(start_time=0.0, stop_time=10.0, step_size=1e-3)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.declare(interface.CONTROLLER, interface.UNITS)
        # A step reads its inputs and writes its outputs with one slice each.
        self._inputs = self.shared_slice(interface.names(interface.CONTROLLER, "input"))
        self._outputs = self.shared_slice(OUTPUTS)
        self._diagnostics = self.shared_slice(OUTPUTS[1:])
        self._law = None
        self._samples = 0

    def _make_law(self, set_by_host=()):
        params = controller.params_from_parameters(
            self.method, self.gains, set_by_host, discretization=self.discretization,
            estimator=self.estimator, **self.parameter_values(VALUES))
        return controller.make_controller(params, model=plant_model.drift_and_gain)

    def exit_initialization_mode(self):
        self.error = None
        self.fault = False
        self._law = None
        self._samples = 0
        try:
            self._law = self._make_law(self.set_by_host)
        except ValueError as exc:
            self.fail(f"parameter {exc}")
            return
        # Every parameter now reads back what runs (the preset's gains with gains = 1).
        self.publish({n: getattr(self._law.p, n) for n in interface.PRESET_GAINS})
        self.log(f"effective parameters: {self._law.p.as_dict()}")

    def accept_reals(self, call, vrs, values):
        # Before initialization every parameter is only recorded; once the law runs, a
        # tunable gain reaches it now (the next doStep uses it), all of the call or none.
        law = self._law
        if law is not None:
            tuned = {}
            for vr, value in zip(vrs, values):
                var = self.vars.get(vr)
                if var is not None and var.local_name in TUNABLE:
                    tuned[var.local_name] = value
            if tuned:
                refusal = self._retune(law, tuned)
                if refusal is not None:
                    self.log(f"{call}: {refusal}; nothing was changed", support.Status.error)
                    return False
        return True

    def _retune(self, law, tuned):
        """Give the running law its new tunable gains; why not, or None."""
        if self.gains != 0:
            return (f"{', '.join(tuned)} is tunable only with gains = 0 (custom): gains = 1 "
                    "runs the preset of `method`")
        try:
            controller.retune(law, **tuned)
        except ValueError as exc:
            return f"parameter {exc}"
        self.log(f"tuned {', '.join(f'{n}={v!r}' for n, v in tuned.items())}")
        return None

    def internal_state(self):
        return {"law": None if self._law is None else list(self._law.get_state()),
                "samples": self._samples}

    def check_internal_state(self, internal):
        if not (isinstance(internal, dict) and set(internal) == {"law", "samples"}):
            raise ValueError("the state's internal part is not this FMU's (wrong fields)")
        samples, law = internal["samples"], internal["law"]
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 0:
            raise ValueError(f"the state's samples={samples!r} is not allowed: a whole "
                             "number >= 0")
        # its length is the law's, which the restored parameters choose (set_state checks it)
        if law is not None and not support.finite_numbers(law):
            raise ValueError(f"the state's law state {str(law)[:200]} is not allowed: "
                             "finite numbers")

    def restore_internal_state(self, state):
        self._samples = state["samples"]
        self._law = None
        if state["law"] is not None:
            self._law = self._make_law()
            self._law.set_state(state["law"])

    def do_step(self, current_time, step_size):
        law = self._law
        if law is None:
            return self.refuse_step(current_time)
        Ts = law.p.Ts
        # the common case in one comparison (false for NaN too); step_allowed says why not
        if not (0.0 <= step_size < _INF and -_INF < current_time < _INF) and \
                not self.step_allowed(current_time, step_size, zero_ok=True):
            return False
        # Take every sample start + k Ts that falls in [t, t + h), deciding to the
        # nearest half period so that a master's rounded or accumulated time
        # (t += h) neither skips nor repeats one: one sample per step when h == Ts.
        due = (current_time + step_size - self.start_time) / Ts + 0.5
        if due - self._samples > MAX_SAMPLES_PER_STEP:  # a bound on the work of one call
            self.log(f"doStep(t={current_time!r}, h={step_size!r}) is not allowed: it would "
                     f"take {due - self._samples:.3g} samples of Ts={Ts!r} s, at most "
                     f"{MAX_SAMPLES_PER_STEP} in one call", support.Status.error)
            return False
        due = math.floor(due)
        shared = self._reals
        if self._samples >= due:          # no sample in this step: u holds
            shared[self._diagnostics] = (law.S1, law.S2, law.z, law.beta, law.w)
            return True
        theta, omega, x, v = shared[self._inputs]
        while self._samples < due:
            try:
                u = law.step(theta, omega, x, v)
            except (controller.ControllerFault, ArithmeticError, ValueError) as exc:
                # Never pass a non-finite or singular force on: hold zero, latch the fault.
                why = exc if isinstance(exc, controller.ControllerFault) else (
                    f"the law's arithmetic left the finite numbers on the measurement theta="
                    f"{theta!r}, omega={omega!r}, x={x!r}, v={v!r} (allowed: a measurement "
                    "the law can compute a finite force from)")
                self.u = 0.0
                self.fault = True
                self._law = None
                self.fail(f"t={current_time:.9g} s: {why}; u set to 0",
                          support.Status.discard)
                return False
            self._samples += 1
        shared[self._outputs] = (u, law.S1, law.S2, law.z, law.beta, law.w)
        return True
