"""``cartpole rig-tune``: how the rig presets' gains were found (grids of sim-rig HIL runs)."""
from __future__ import annotations

from cartpole.cli.common import ExitStatus, RESULTS, add_fmu_options, check_fmu, check_output_folder, count

__all__ = ["add_parser", "run"]


def add_parser(sub, **fmt) -> None:
    """The ``rig-tune`` subcommand and its options."""
    p = sub.add_parser("rig-tune", help="the rig presets' tuning study: grids of virtual-clock "
                       "HIL runs on the sim rig through the controller FMU", **fmt)
    p.add_argument("--workers", type=count, default=2, metavar="N", help="processes")
    p.add_argument("--stage", choices=("gains", "swingup", "pump", "coulomb", "3"), default=None,
                   help="gains: every method's catch gains over rig variants, on Dask, into "
                   "--out; swingup: every method's swing-up gains, the same way; pump: the "
                   "swing-up's pump settings, the same way (ASTDTSMC); coulomb: the master's "
                   "share of the rig's Coulomb friction, the same way (ASTDTSMC, both "
                   "presets); 3: the "
                   "swing-up's handover settings over the current presets "
                   "(default: stages 1 to 3 of the ASTDTSMC swing-up presets)")
    p.add_argument("--out", default=str(RESULTS / "rig_tune"), metavar="DIR",
                   help="output folder of --stage gains, swingup, pump and coulomb")
    add_fmu_options(p, plant=False)
    p.set_defaults(func=run)


def run(args) -> int:
    """Run :func:`cartpole.studies.tune.tune` or, with ``--stage gains`` (``swingup``,
    ``pump``, ``coulomb``), :func:`cartpole.studies.tune.tune_gains`
    (:func:`~cartpole.studies.tune.tune_swingup_gains`, :func:`~cartpole.studies.tune.tune_pump`,
    :func:`~cartpole.studies.tune.tune_coulomb`)."""
    from cartpole.studies import sweep, tune

    sweep.check_workers(args.workers, "--workers")
    check_fmu(args.controller_fmu, "controller")
    studies = {"gains": tune.tune_gains, "swingup": tune.tune_swingup_gains,
               "pump": tune.tune_pump, "coulomb": tune.tune_coulomb}
    if args.stage in studies:
        studies[args.stage](check_output_folder(args.out), args.workers, args.controller_fmu)
        return ExitStatus.OK
    return tune.tune(args.workers, args.controller_fmu, 3 if args.stage == "3" else None)
