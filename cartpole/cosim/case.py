"""One closed-loop case: which law, which plant, how long, how finely."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import controller
import plant
from cartpole.errors import InvalidValueError

PHYSICAL_PARAMETERS = plant.PHYSICAL_PARAMETERS     # the plant FMU's physical constants
# A billion steps: 11 hours through the FMUs here, about 200 GB of CSV.
MAX_STEPS = 1e9
INDICES_COLUMNS = 6           # whole-run columns the indices hold at once, in-process


@dataclass
class Case:
    """A closed-loop run, described by the flat parameters of the two FMUs.

    The same values configure the FMUs and the in-process objects. Every value
    in ``gains`` and ``plant`` is used as given (0 included): ``gains``
    overrides the paper preset of ``method``, and a scenario parameter
    (``theta0`` ... ``df2_amp``) overrides the named ``scenario``. The FMUs get
    the choice in plain FMI terms: with no gain overridden, ``gains = 1`` (the
    paper preset, applied by the FMU); otherwise ``gains = 0`` (custom) and
    every gain of the resolved preset. Likewise the plant gets the scenario's
    code, or ``scenario = 3`` (custom) and every scenario parameter.

    Parameters
    ----------
    method : %(methods)s
    scenario : %(scenarios)s
    stop_time : float
        Horizon [s].
    step : float
        Communication step [s]; also the controller's sample period ``Ts``.
    substeps : int
        RK4 steps of the plant per communication step.
    gains : dict
        Controller FMU parameters over the paper preset of ``method`` (fields of
        ``controller.ControllerParams`` except ``method`` and ``Ts``;
        ``discretization`` by name or FMU code). One the law of ``method`` does not
        read (``controller.methods_using``) must keep its start value.
    plant : dict
        Plant FMU parameters: ``m_p``, ``m_c``, ``L``, ``g`` and the scenario
        parameters of ``plant.INITIAL_STATE_PARAMETERS`` and
        ``plant.PERTURBATION_PARAMETERS``.
    """

    method: str = "astdtsmc"
    scenario: str = "nominal"
    stop_time: float = 10.0
    step: float = 1e-3
    substeps: int = 4
    gains: dict = field(default_factory=dict)
    plant: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.method not in controller.METHODS:
            raise InvalidValueError(f"method={self.method!r} is not allowed: choose one of "
                             f"{', '.join(controller.METHODS)}")
        if self.scenario not in plant.SCENARIOS:
            raise InvalidValueError(f"scenario={self.scenario!r} is not allowed: choose one of "
                             f"{', '.join(plant.SCENARIOS)}")
        if not (self.step > 0 and math.isfinite(self.step)):
            raise InvalidValueError(f"step={self.step!r} is not allowed: it must be a finite number > 0")
        if not (self.stop_time > 0 and math.isfinite(self.stop_time)):
            raise InvalidValueError(f"stop_time={self.stop_time!r} is not allowed: "
                             "it must be a finite number > 0")
        n = self.stop_time / self.step
        if n > MAX_STEPS:
            raise InvalidValueError(f"stop_time={self.stop_time!r} with step={self.step!r} is not "
                             f"allowed: {n:.3g} steps, at most {MAX_STEPS:.0e} (a shorter "
                             "horizon or a longer step)")
        if abs(n - round(n)) > 1e-9 * n:
            raise InvalidValueError(f"stop_time={self.stop_time!r} is not allowed: it must be a whole "
                             f"number of steps of {self.step!r} s")
        if "Ts" in self.gains or "method" in self.gains:
            raise InvalidValueError("gains may not hold 'Ts' or 'method': the sample period is `step` "
                             "and the method is `method`")
        if "gains" in self.gains:
            raise InvalidValueError("gains may not hold 'gains': a gain given here overrides the "
                             "preset, and the FMU's choice follows from that")
        allowed_plant = set(PHYSICAL_PARAMETERS + plant.SCENARIO_PARAMETERS)
        for key in self.plant:
            if key not in allowed_plant:
                raise InvalidValueError(f"plant parameter {key!r} is not allowed: choose from "
                                 f"{', '.join(sorted(allowed_plant))}")
        # Validate everything now rather than at the first step.
        params = self.controller_params()
        try:                             # a gain the law ignores would run as if unset
            controller.check_used(self.method, {k: getattr(params, k) for k in self.gains})
        except ValueError as exc:
            raise InvalidValueError(str(exc)) from None
        self.plant_model()

    @property
    def n_steps(self) -> int:
        return int(round(self.stop_time / self.step))

    def check_room(self, path, inprocess: bool = False, name: str = "--out") -> None:
        """Refuse a run whose CSV at ``path`` cannot fit on its disk (``n_steps + 1``
        rows of at most :data:`~cartpole.results.records.CSV_ROW_BYTES`), or, run
        ``inprocess`` (every row held), whose rows cannot fit in the memory available:
        before it starts, in one line naming the numbers and the limit.

        Raises
        ------
        InvalidValueError
        """
        from cartpole.results.outputs import check_room
        from cartpole.results.records import CSV_ROW_BYTES, FIELDS

        rows = self.n_steps + 1
        what = (f"the run of {self.stop_time:g} s at step {self.step:g} s")
        # In-process: the rows' array and the indices' temporaries over whole columns.
        memory = rows * 8 * (len(FIELDS) + INDICES_COLUMNS) if inprocess else None
        check_room(path, rows, CSV_ROW_BYTES, memory, name, what)

    def controller_values(self) -> dict:
        """Start values of the controller FMU."""
        values = controller.fmu_parameters(self.controller_params())
        if any(name in controller.PRESET_GAINS for name in self.gains):
            return values
        # The FMU applies the paper preset itself; the other values go as resolved.
        return {**{k: v for k, v in values.items() if k not in controller.PRESET_GAINS},
                "gains": 1}

    def plant_values(self) -> dict:
        """Start values of the plant FMU."""
        params, sc = self.plant_model()
        code = plant.interface.code("plant", "scenario", sc.name)
        values = {"scenario": code, "substeps": self.substeps,
                  **{k: getattr(params, k) for k in PHYSICAL_PARAMETERS}}
        if sc.name == plant.scenarios.CUSTOM:    # a named scenario fixes them in the FMU
            values.update(plant.scenario_parameters(sc))
        return values

    def controller_params(self) -> controller.ControllerParams:
        """The constants that run: the preset of ``method`` with ``gains`` over it."""
        return controller.preset(self.method, Ts=self.step, **self.gains)

    def plant_model(self):
        """``(plant.CartPoleParams, plant.Scenario)`` of this case."""
        physical = {k: v for k, v in self.plant.items() if k in PHYSICAL_PARAMETERS}
        refine = {k: v for k, v in self.plant.items() if k not in PHYSICAL_PARAMETERS}
        sc = plant.scenario(self.scenario)
        if refine:
            sc = plant.scenario_from_parameters(
                plant.scenarios.CUSTOM, **{**plant.scenario_parameters(sc), **refine})
        return plant.CartPoleParams(**physical), sc

    def make_controller(self) -> controller.SlidingModeController:
        return controller.make_controller(self.controller_params())

    def make_plant(self, cart_driven: bool = True) -> plant.CartPole:
        """The plant; ``cart_driven=False`` is docs/reading.md's unphysical diagnostic."""
        params, sc = self.plant_model()
        return plant.CartPole(params, sc, substeps=self.substeps, cart_driven=cart_driven)


def _choices(names) -> str:
    return "{" + ", ".join(repr(n) for n in names) + "}"


# The choices as the controller and the plant define them: help(Case) lists every method.
Case.__doc__ %= {"methods": _choices(controller.METHODS), "scenarios": _choices(plant.SCENARIOS)}
