"""``cartpole simulate``: one case through the FMUs (or in-process), streamed to a CSV."""
from __future__ import annotations

import argparse
import math

from plant import interface

from cartpole.cli.common import (RESULTS, UsageError,
                                 add_fmu_options, add_method_option,
                                 add_super_twisting_options, check_fmus, check_output_file,
                                 count, deferred_signals, positive, published,
                                 scenario_argument, ExitStatus)

__all__ = ["OWN_FLAG", "settable_parameters", "check_set_names", "add_parser", "run"]


def _assignment(text: str):
    """``NAME=VALUE`` of ``--set``: a name and a finite number."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=VALUE")
    try:
        number = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: VALUE must be a number") from None
    if not math.isfinite(number):
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed: VALUE must be a finite "
                                         "number")
    return name, number


def settable_parameters() -> dict:
    """``--set`` names: ``{'controller': [...], 'plant': [...]}``.

    The plant's physical constants share their names with the controller's nominal
    model; ``--set`` gives them to the plant. Parameters with a flag of their own
    (``method``, ``Ts``, ``discretization``, ``u_max``, ``scenario``, ``substeps``) are
    not settable here.
    """
    import dataclasses

    import controller
    import plant

    from cartpole.cosim.case import PHYSICAL_PARAMETERS

    plant_names = list(PHYSICAL_PARAMETERS + plant.INITIAL_STATE_PARAMETERS
                       + plant.PERTURBATION_PARAMETERS)
    gains = [f.name for f in dataclasses.fields(controller.ControllerParams)
             if f.name not in OWN_FLAG and f.name not in plant_names]
    return {"controller": gains, "plant": plant_names}


# Parameters set by their own flag: --set of them is refused, so one value has one place.
OWN_FLAG = {"method": "--method", "Ts": "--step", "discretization": "--discretization",
            "u_max": "--u-max", "scenario": "--scenario", "substeps": "--substeps"}


def check_set_names(assignments, method: str | None = None) -> None:
    """Refuse a ``--set`` name that no FMU takes (listing those they take), given twice, or
    (with ``method``) a gain that method's law does not read, naming the methods that do.

    Parameters
    ----------
    assignments : list of (str, float)
    method : str, optional

    Raises
    ------
    UsageError
    """
    allowed = settable_parameters()
    seen = set()
    for name, _ in assignments:
        if name in OWN_FLAG:
            raise UsageError(f"--set {name}=...: {name!r} has its own flag, use "
                             f"{OWN_FLAG[name]}")
        if not any(name in names for names in allowed.values()):
            raise UsageError(f"--set {name}=...: parameter {name!r} is not allowed: choose "
                             + "; ".join(f"{fmu}: {', '.join(names)}"
                                         for fmu, names in allowed.items()))
        if name in seen:
            raise UsageError(f"--set {name}=... is given twice: give each parameter once")
        seen.add(name)
    if method is not None:
        import controller

        try:
            controller.check_used(method, {n: v for n, v in assignments
                                           if n in allowed["controller"]}, strict=True)
        except ValueError as exc:
            raise UsageError(f"--set {exc} (--method {method})") from None


def add_parser(sub, **fmt) -> None:
    """The ``simulate`` subcommand and its options."""
    p = sub.add_parser("simulate", help="run one case through the FMUs", **fmt)
    add_method_option(p, "astdtsmc")
    p.add_argument("--scenario", type=scenario_argument, default="nominal",
                   metavar="{nominal,robust,none}", help="plant scenario, or its FMU code (0 "
                   "none, 1 nominal, 2 robust); --set of theta0 ... df2_amp makes it custom")
    p.add_argument("--stop-time", type=positive, default=10.0, metavar="S", help="horizon [s]")
    p.add_argument("--step", type=positive, default=1e-3, metavar="S",
                   help="communication step and sample period [s]")
    p.add_argument("--substeps", type=count, default=4, metavar="N", help="plant RK4 steps per step")
    p.add_argument("--set", type=_assignment, action="append", default=[], metavar="NAME=VALUE",
                   help="an FMU parameter (controller gain or plant parameter); repeatable "
                   "(default: none, the presets)")
    p.add_argument("--inprocess", action="store_true",
                   help="run the same loop in-process, without FMUs")
    p.add_argument("--out", default=str(RESULTS / "run.csv"), metavar="FILE",
                   help="result CSV, written only if the run finishes")
    add_fmu_options(p)
    add_super_twisting_options(p)
    p.set_defaults(func=run)



def run(args) -> int:
    """Run the case of ``args``; prints its indices and what it wrote."""
    from cartpole.cosim.case import Case, PHYSICAL_PARAMETERS
    from cartpole.cosim.inprocess import simulate_inprocess
    from cartpole.cosim.master import STREAM_BUFFER_STEPS, CoSimulation, CoSimulationError
    from cartpole.results.records import INDEX_COLUMNS, INDEX_UNITS, indices, write_csv
    import controller
    import plant
    from controller import ControllerFault

    from cartpole.results.columns import RUN, metadata_path, write_file_metadata

    check_set_names(args.set, args.method)
    out = check_output_file(args.out)
    check_output_file(metadata_path(out), "--out")      # written beside it
    if not args.inprocess:
        check_fmus(args)
    gains, plant_values = {}, {}
    plant_names = set(PHYSICAL_PARAMETERS + plant.SCENARIO_PARAMETERS)
    gains.update(discretization=interface.code("controller", "discretization", args.discretization), u_max=args.u_max)
    for name, value in args.set:           # every value as given, 0 included
        (plant_values if name in plant_names else gains)[name] = value
    case = Case(args.method, args.scenario, stop_time=args.stop_time, step=args.step,
                substeps=args.substeps, gains=gains, plant=plant_values)
    case.check_room(out, args.inprocess)
    # A run that faults writes no file: --out only ever holds a finished run.
    if args.inprocess:
        try:
            with deferred_signals(defer=False):  # pure Python: interrupted at once
                result = simulate_inprocess(case)
        except ControllerFault as exc:
            raise ControllerFault(f"{exc}; {out} was not written") from None
        with published(out) as part:
            write_csv(result, part)
        values = indices(result)
        # No FMU to ask: the values the library objects ran.
        ran = {"controller": controller.fmu_parameters(case.controller_params()),
               "plant": case.plant_values()}
    else:                                # streamed: memory does not grow with the horizon
        with CoSimulation(case, args.controller_fmu, args.plant_fmu,
                          buffer_steps=STREAM_BUFFER_STEPS) as sim, deferred_signals() as stop:
            ran = sim.parameters()       # read back from the FMUs after initialization
            try:
                with published(out) as part:
                    values = sim.stream(part, stop=stop)
            except KeyboardInterrupt as exc:
                raise KeyboardInterrupt(f"{exc}; {out} was not written") from None
            except CoSimulationError as exc:
                rerun = (f"; the same command with --stop-time {sim.time:.10g} writes the rows "
                         "before it") if sim.time > 0 else ""
                raise CoSimulationError(f"{exc}; {out} was not written{rerun}") from None
    meta = write_file_metadata(out, RUN, {"parameters that ran": ran})
    units = dict(zip(INDEX_COLUMNS, INDEX_UNITS))     # the indices' units, defined once
    for key, value in values.items():
        print(f"{key:18s} {value:.6g} {units[key]}".rstrip())
    print(f"wrote {out} ({case.n_steps + 1} rows) and {meta} (units, parameters that ran)")
    return ExitStatus.OK

