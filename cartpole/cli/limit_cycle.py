"""``cartpole limit-cycle``: the rig's force cycle, one factor at a time, beside the
linearized loop's prediction, on Dask."""
from __future__ import annotations

from cartpole.cli.common import (RESULTS, add_fmu_options, count, methods_argument, positive,
                                 run_rig_runs)

__all__ = ["add_parser", "run"]


def add_parser(sub, **fmt) -> None:
    """The ``limit-cycle`` subcommand and its options."""
    from cartpole.studies.limit_cycle import FACTORS, LimitCycleStudy

    d = LimitCycleStudy()
    p = sub.add_parser(
        "limit-cycle", help="the sim rig's force cycle per method, one factor switched at a "
        f"time from the calibrated catch ({', '.join(FACTORS)}), beside the linearized "
        "loop's prediction, on Dask",
        description="Each method's catch preset on the calibrated sim rig (1 kHz, virtual "
        "clock), one factor switched at a time from that baseline; per method and level the "
        "force cycle's frequency, RMS above 2 Hz, peak-to-peak and theta's std, beside the "
        "linearized sampled loop's prediction with the encoders' quantization as white "
        "noise (cartpole.studies.limit_cycle).", **fmt)
    p.add_argument("--out", default=str(RESULTS / "limit_cycle"), metavar="DIR",
                   help="output folder: results.csv, limit_cycle.md, force_psd.csv and "
                   "force_psd.png")
    p.add_argument("--methods", type=methods_argument, metavar="M1,M2,...",
                   help=f"control laws, names or codes (default: {','.join(d.methods)})")
    p.add_argument("--stop-time", type=positive, metavar="S", dest="stop_time",
                   help=f"length of each run [s] (default: {d.stop_time:g})")
    p.add_argument("--workers", type=count, metavar="N",
                   help="LocalCluster workers (default: one per core)")
    p.add_argument("--resume", action="store_true", help="skip the runs already in results.csv")
    add_fmu_options(p, plant=False)
    p.set_defaults(func=run)


def run(args) -> int:
    """Run the limit-cycle study of ``args``; status 3 while runs are left to resume."""
    from cartpole.studies.limit_cycle import LimitCycleStudy, run_limit_cycle

    fields = {k: getattr(args, k) for k in ("methods", "stop_time")
              if getattr(args, k) is not None}

    def run_it(study, out):
        return len(run_limit_cycle(study, out, workers=args.workers, resume=args.resume,
                                   controller_fmu=args.controller_fmu)["rows"])

    return run_rig_runs(args, "limit-cycle study", lambda: LimitCycleStudy(**fields), run_it,
                        "limit_cycle.md", "results.csv, csv-metadata.json, limit_cycle.md, "
                        "force_psd.csv, force_psd.png")
