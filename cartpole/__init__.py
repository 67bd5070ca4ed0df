"""Masters and command line of the cart-pole sliding-mode project.

- :func:`cosimulate`: the fmpy co-simulation of the controller and plant FMUs;
- :func:`simulate_inprocess`: the same loop on the library objects, no FMI;
- :func:`indices`: IAE/ITAE and the other indices of ``indices.csv``;
- :class:`CartpoleError`: the base of every error the project raises on purpose;
- :func:`tables`: the columns and units of every CSV file the project writes.

``__version__`` is the installed distribution's (pyproject.toml's ``version``, its one place;
read from that file when the package runs from a checkout that was never installed).
"""
from importlib.metadata import PackageNotFoundError as _NotInstalled, version as _version


def _project_version() -> str:
    try:
        return _version("cartpole-smc")
    except _NotInstalled:
        import tomllib
        from pathlib import Path

        with open(Path(__file__).resolve().parents[1] / "pyproject.toml", "rb") as f:
            return tomllib.load(f)["project"]["version"]


__version__ = _project_version()

from cartpole.cosim.case import Case
from cartpole.errors import CartpoleError
from cartpole.cosim.inprocess import simulate_inprocess
from cartpole.cosim.master import CoSimulation, CoSimulationError, cosimulate
from cartpole.results.records import FIELDS, INDEX_COLUMNS, RESULT_DTYPE, indices, read_csv, write_csv

__all__ = ["__version__", "CartpoleError", "Case", "tables", "simulate_inprocess", "CoSimulation", "CoSimulationError", "cosimulate", "FIELDS",
           "INDEX_COLUMNS", "RESULT_DTYPE", "indices", "read_csv", "write_csv"]


def tables() -> dict:
    """Every kind of CSV file the project writes, ``{key: cartpole.results.columns.Table}``,
    each its writer's own (``docs/data.md`` is
    ``cartpole.results.columns.document(tables().values())``)."""
    # Here, above every layer: the HIL master and the studies own their tables.
    from cartpole.hil.loop import HIL_LOG
    from cartpole.results.columns import RUN
    from cartpole.studies.limit_cycle import FORCE_PSD, LIMIT_CYCLE
    from cartpole.studies.reproduce import INDICES
    from cartpole.studies.rig_study import RIG_STUDY
    from cartpole.studies.sweep import SWEEP

    return {t.key: t for t in (RUN, INDICES, HIL_LOG, SWEEP, RIG_STUDY, LIMIT_CYCLE, FORCE_PSD)}
