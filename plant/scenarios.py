"""The paper's simulation scenarios (docs/reading.md, "The plant")."""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

from . import interface
from .model import Perturbation

DEG = math.pi / 180.0


@dataclass(frozen=True)
class Scenario:
    """Initial state and perturbations of one simulation study.

    Parameters
    ----------
    name : str
    x0 : tuple of 4 floats
        Initial state ``(x1, x2, x3, x4)`` [rad, rad/s, m, m/s].
    perturbation : Perturbation
    """

    name: str
    x0: tuple
    perturbation: Perturbation


# Flat parameters of the plant FMU (and of cartpole.Case) that make a scenario.
INITIAL_STATE_PARAMETERS = tuple(name for name, *_ in interface.INITIAL_STATE)
PERTURBATION_PARAMETERS = tuple(name for name, *_ in interface.PERTURBATIONS)
SCENARIO_PARAMETERS = INITIAL_STATE_PARAMETERS + PERTURBATION_PARAMETERS
# The plant FMU's start values of those parameters are the nominal scenario.
_NOMINAL = interface.starts(interface.PLANT)

SCENARIOS = {
    # Table 2, Figs 2-5: -60 deg, d = 0.0873 sin t, df1 = 0.5 sin x1, df2 = 0.5 sin x3.
    "nominal": Scenario("nominal", tuple(_NOMINAL[k] for k in INITIAL_STATE_PARAMETERS),
                        Perturbation(**{k: _NOMINAL[k] for k in PERTURBATION_PARAMETERS})),
    # Figs 6-9: d = 0.1 cos t.
    "robust": Scenario("robust", (-40.0 * DEG, 0.0, 0.0, 0.0),
                       Perturbation(d1_amp=0.1, d2_amp=0.1, d_freq=1.0, d_phase=math.pi / 2,
                                    df1_amp=0.7, df2_amp=0.8)),
    # The nominal start without any perturbation.
    "none": Scenario("none", (-60.0 * DEG, 0.0, 0.0, 0.0), Perturbation()),
}

# Integer codes of the plant FMU's `scenario` parameter; 3 (custom) runs the
# initial state and perturbations given as parameters.
SCENARIO_CODES = interface.codes(interface.PLANT, "scenario")
CUSTOM = SCENARIO_CODES[3]


def scenario(name: str, x0=None, **perturbation) -> Scenario:
    """A scenario by name, with optional overrides.

    Parameters
    ----------
    name : {'none', 'nominal', 'robust'}
    x0 : tuple of 4 floats, optional
        Replaces the scenario's initial state.
    **perturbation
        Fields of :class:`Perturbation` to replace.

    Raises
    ------
    ValueError
        For an unknown name or field, or a non-finite value.
    """
    try:
        sc = SCENARIOS[name]
    except (KeyError, TypeError):
        raise ValueError(f"scenario={name!r} is not allowed: choose one of "
                         f"{', '.join(SCENARIOS)}") from None
    if x0 is not None:
        x0 = tuple(float(v) for v in x0)
        if len(x0) != 4 or not all(math.isfinite(v) for v in x0):
            raise ValueError(f"x0={x0!r} is not allowed: it must be 4 finite numbers")
        sc = replace(sc, x0=x0)
    if perturbation:
        allowed = Perturbation.__dataclass_fields__
        for key in perturbation:
            if key not in allowed:
                raise ValueError(f"perturbation field {key!r} is not allowed: choose from "
                                 f"{', '.join(allowed)}")
        sc = replace(sc, perturbation=replace(sc.perturbation, **perturbation))
    return sc


def scenario_parameters(sc: Scenario) -> dict:
    """The flat parameters of ``sc``: ``{theta0: ..., df2_amp: ...}``."""
    values = dict(zip(INITIAL_STATE_PARAMETERS, sc.x0))
    values.update({k: getattr(sc.perturbation, k) for k in PERTURBATION_PARAMETERS})
    return values


def scenario_from_parameters(name, set_by_host=(), **values) -> Scenario:
    """A scenario from the plant FMU's flat parameters: the FMU's rule.

    Parameters
    ----------
    name : str or int
        ``'none'``, ``'nominal'``, ``'robust'`` or ``'custom'``, or its FMU code
        (0, 1, 2, 3). A named scenario fixes every parameter of
        ``SCENARIO_PARAMETERS``; ``'custom'`` takes each as given (0 included),
        those not given keeping the nominal scenario's values (the FMU's start
        values).
    set_by_host : collection of str
        Names the host set explicitly. With a named scenario, one set to a value
        other than the scenario's is refused, never silently replaced.
    **values
        Any of ``SCENARIO_PARAMETERS``.

    Raises
    ------
    ValueError
        Naming the first value that is not allowed.
    """
    name = interface.decode(interface.PLANT, "scenario", name)
    for key, value in values.items():
        if key not in SCENARIO_PARAMETERS:
            raise ValueError(f"scenario parameter {key!r} is not allowed: choose from "
                             f"{', '.join(SCENARIO_PARAMETERS)}")
        if isinstance(value, bool) or not (isinstance(value, (int, float))
                                           and math.isfinite(value)):
            raise ValueError(f"{key}={value!r} is not allowed: it must be a finite number")
        var = interface.variable(interface.PLANT, key)     # the range the FMU declares
        if not var.min <= value <= var.max:
            raise ValueError(f"{key}={value!r} is not allowed: {interface.allowed(var)}")
    if name == CUSTOM:
        given = {**scenario_parameters(SCENARIOS["nominal"]), **values}
        return Scenario(CUSTOM, tuple(float(given[k]) for k in INITIAL_STATE_PARAMETERS),
                        Perturbation(**{k: float(given[k]) for k in PERTURBATION_PARAMETERS}))
    base = scenario(name)
    fixed = scenario_parameters(base)
    for key in SCENARIO_PARAMETERS:
        if key in set_by_host and key in values and values[key] != fixed[key]:
            raise ValueError(f"{key}={values[key]!r} is not used: scenario={name!r} fixes "
                             f"{key}={fixed[key]!r}; set scenario=3 (custom) to run your own "
                             "initial state and perturbations")
    return base
