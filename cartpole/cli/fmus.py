"""``cartpole fmus``: write the FMUs and the SSP where a tool wants them.

A wheel ships them (built at wheel build, so no compiler is needed where they are
used); in a checkout they are those ``python build.py`` wrote into ``dist/``.
"""
from __future__ import annotations

import shutil
from pathlib import Path

from cartpole.cli.common import UsageError, check_output_folder
from cartpole.cosim import paths
from cartpole.results import outputs

__all__ = ["add_parser", "run", "write_fmus"]

DEFAULT_OUT = "results/fmus"

from cartpole.errors import ExitStatus


def add_parser(sub, **fmt) -> None:
    """The ``fmus`` subcommand and its options."""
    p = sub.add_parser("fmus", help="write the controller FMU, the plant FMU and the SSP into a "
                       "folder (for another tool)", **fmt,
                       description=f"Copy {', '.join(paths.FILES.values())} into --out: "
                       "those installed with cartpole (a non-editable pip install builds them "
                       "into the wheel), else dist/ of the working directory (python build.py "
                       "writes it).")
    p.add_argument("--out", metavar="DIR", default=DEFAULT_OUT,
                   help=f"folder to write them into, created if missing; files of the same "
                   f"name there are replaced (default {DEFAULT_OUT}/)")
    p.set_defaults(func=run)


def write_fmus(out) -> list[Path]:
    """Copy the default FMUs and SSP (:func:`cartpole.cosim.paths.default`) into ``out``.

    Each is written under a temporary name and renamed, so ``out`` never holds a part of
    one. Returns the written paths.

    Raises
    ------
    UsageError
        When a default file is missing, naming where it was looked for.
    """
    sources = {kind: paths.default(kind) for kind in paths.FILES}
    missing = [str(p) for p in sources.values() if not p.is_file()]
    if missing:
        raise UsageError(f"no FMUs to write: {', '.join(missing)} not found (cartpole installed "
                         "with `pip install .` ships them; in a checkout, run `python build.py`)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for kind, source in sources.items():
        target = out / paths.FILES[kind]
        with outputs.published(target, "--out") as part:    # the output policy's
            shutil.copyfile(source, part)
        written.append(target)
    return written


def run(args) -> int:
    """Write the files and print each path."""
    out = check_output_folder(args.out)
    for path in write_fmus(out):
        print(path)
    return ExitStatus.OK
