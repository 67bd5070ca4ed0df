"""``cartpole rig-study``: every method on the sim rig over rig variants, on Dask."""
from __future__ import annotations

from cartpole.cli.common import (add_fmu_options, RESULTS, count, methods_argument,
                                 non_negative_count, positive, run_rig_runs)

__all__ = ["add_parser", "run"]


def _presets(text: str) -> list:
    import argparse

    from cartpole.studies.rig_study import PRESET_NAMES

    names = text.split(",")
    if not names or not set(names) <= set(PRESET_NAMES) or len(set(names)) < len(names):
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed: give {' and/or '.join(PRESET_NAMES)}, "
                                         "each once, comma-separated")
    return names


def add_parser(sub, **fmt) -> None:
    """The ``rig-study`` subcommand and its options."""
    from cartpole.studies.rig_study import RATES_HZ, RigStudy

    d = RigStudy()
    p = sub.add_parser("rig-study", help="every method on the sim rig over rig variants "
                       "(masses, pole length, friction, encoder noise, loop rate), on Dask",
                       **fmt)
    p.add_argument("--out", default=str(RESULTS / "rig_study"), metavar="DIR",
                   help="output folder")
    p.add_argument("--methods", type=methods_argument, metavar="M1,M2,...",
                   help=f"control laws, names or codes (default: {','.join(d.methods)})")
    p.add_argument("--presets", type=_presets, metavar="P1,P2",
                   help=f"rig experiments (default: {','.join(d.presets)})")
    p.add_argument("--variants", type=non_negative_count, metavar="N",
                   help=f"rig variants besides the calibrated one (default: {d.variants})")
    p.add_argument("--edge-rigs", action="store_true", default=None,
                   help="also the calibrated rig with twice and with half the friction, "
                        "and at 500 Hz")
    p.add_argument("--rate", type=positive, metavar="HZ",
                   help="every drawn variant's loop rate [Hz] (default: drawn from "
                        f"{', '.join(f'{r:g}' for r in RATES_HZ)})")
    p.add_argument("--seed", type=non_negative_count, metavar="N",
                   help=f"seed of the variants' draw (default: {d.seed})")
    p.add_argument("--stop-time-catch", type=positive, metavar="S", dest="duration_catch",
                   help=f"length of each catch [s] (default: {d.duration_catch:g})")
    p.add_argument("--stop-time-swingup", type=positive, metavar="S", dest="duration_swingup",
                   help=f"length of each swing-up [s] (default: {d.duration_swingup:g})")
    p.add_argument("--clock", choices=("virtual", "real"), help="virtual: as fast as it "
                   "computes; real: the wall clock, as on a bench (use --workers 1 on a quiet "
                   f"machine) (default: {d.clock})")
    p.add_argument("--workers", type=count, metavar="N",
                   help="LocalCluster workers (default: one per core)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="address of a running dask "
                   "scheduler, e.g. tcp://HOST:8786 (default: start a LocalCluster)")
    p.add_argument("--resume", action="store_true", help="skip the runs already in results.csv")
    add_fmu_options(p, plant=False)
    p.set_defaults(func=run)


def run(args) -> int:
    """Run the rig study of ``args``; status 3 while runs are left to resume."""
    from cartpole.studies.rig_study import RigStudy, run_rig_study

    fields = {k: getattr(args, k) for k in ("methods", "presets", "variants", "edge_rigs", "rate",
                                            "seed", "duration_catch", "duration_swingup",
                                            "clock")
              if getattr(args, k) is not None}

    def run_it(study, out):
        result = run_rig_study(study, out, workers=args.workers, scheduler=args.scheduler,
                               resume=args.resume, controller_fmu=args.controller_fmu)
        return sum(e["runs"] for e in result["table"])

    return run_rig_runs(args, "rig study", lambda: RigStudy(**fields), run_it, "rig_study.md",
                        "results.csv, csv-metadata.json, table.md, rig_study.md, rig_study.png")
