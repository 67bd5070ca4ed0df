"""The `cartpole` command."""
from __future__ import annotations

import argparse
import sys

METHOD_CHOICES = ("dsmc", "dtsmc", "adtsmc", "astdtsmc")
SCENARIO_CHOICES = ("nominal", "robust", "none")


def _assignment(text: str):
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=VALUE")
    try:
        return name, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: VALUE must be a number") from None


def _add_fmu_options(p):
    p.add_argument("--controller-fmu", default="dist/CartPoleController.fmu",
                   help="controller FMU (default %(default)s)")
    p.add_argument("--plant-fmu", default="dist/CartPolePlant.fmu",
                   help="plant FMU (default %(default)s)")


def cmd_simulate(args) -> int:
    from .case import Case, PHYSICAL_PARAMETERS
    from .inprocess import simulate_inprocess
    from .master import cosimulate
    from .results import indices, write_csv
    import plant

    gains, plant_values = {}, {}
    plant_names = set(PHYSICAL_PARAMETERS + plant.INITIAL_STATE_PARAMETERS
                      + plant.PERTURBATION_PARAMETERS)
    for name, value in args.set:
        (plant_values if name in plant_names else gains)[name] = value
    case = Case(args.method, args.scenario, stop_time=args.stop_time, step=args.step,
                substeps=args.substeps, gains=gains, plant=plant_values)
    if args.inprocess:
        result = simulate_inprocess(case)
    else:
        result = cosimulate(case, args.controller_fmu, args.plant_fmu)
    write_csv(result, args.out)
    for key, value in indices(result).items():
        print(f"{key:18s} {value:.6g}")
    print(f"wrote {args.out} ({len(result)} rows)")
    return 0


def cmd_reproduce(args) -> int:
    from .reproduce import reproduce

    report = reproduce(args.out, args.stop_time, args.controller_fmu, args.plant_fmu)
    print(f"wrote {report.parent}/indices.csv, figures and {report}")
    return 0


def cmd_bench(args) -> int:
    from .bench import main as bench_main

    return bench_main(args)


def cmd_describe(args) -> int:
    from .describe import variable_table

    print(variable_table(args.fmu))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cartpole", description="Sliding-mode control of the "
                                     "cart pole through FMUs (Mobayen et al., ISA Trans. 2018).")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="run one case through the FMUs")
    p.add_argument("--method", choices=METHOD_CHOICES, default="astdtsmc")
    p.add_argument("--scenario", choices=SCENARIO_CHOICES, default="nominal")
    p.add_argument("--stop-time", type=float, default=10.0, help="horizon [s]")
    p.add_argument("--step", type=float, default=1e-3,
                   help="communication step and sample period [s]")
    p.add_argument("--substeps", type=int, default=4, help="plant RK4 steps per step")
    p.add_argument("--set", type=_assignment, action="append", default=[], metavar="NAME=VALUE",
                   help="an FMU parameter (controller gain or plant parameter); repeatable")
    p.add_argument("--inprocess", action="store_true",
                   help="run the same loop in-process, without FMUs")
    p.add_argument("--out", default="run.csv", help="result CSV (default %(default)s)")
    _add_fmu_options(p)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("reproduce", help="the paper's simulation study through the FMUs")
    p.add_argument("--out", default="results", help="output folder (default %(default)s)")
    p.add_argument("--stop-time", type=float, default=10.0, help="horizon [s]")
    _add_fmu_options(p)
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("describe", help="print an FMU's variables as a Markdown table")
    p.add_argument("fmu", help="path of the .fmu file")
    p.set_defaults(func=cmd_describe)

    p = sub.add_parser("bench", help="cost per step: FMU co-simulation against in-process")
    p.add_argument("--stop-time", type=float, default=2.0, help="horizon of one run [s]")
    p.add_argument("--repeat", type=int, default=5, help="runs per row (median)")
    p.add_argument("--json", help="also write the figures as JSON")
    _add_fmu_options(p)
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"cartpole {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
