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
    p = sub.add_parser("fmus", help="write the controller FMU, the plant FMUs and the SSPs into a "
                       "folder (for another tool)", **fmt,
                       description=f"Copy the FMI 2.0 files ({', '.join(paths.FILES.values())}) "
                       f"and the FMI 3.0 ones ({', '.join(paths.FMI3_FILES.values())}) into "
                       "--out: those installed with cartpole (a non-editable pip install builds "
                       "them into the wheel), else dist/ of the working directory (python "
                       "build.py writes it).")
    p.add_argument("--fmi-version", choices=("2", "3", "both"), default="both",
                   help="which standard's files to write (default %(default)s)")
    p.add_argument("--out", metavar="DIR", default=DEFAULT_OUT,
                   help=f"folder to write them into, created if missing; files of the same "
                   f"name there are replaced (default {DEFAULT_OUT}/)")
    p.set_defaults(func=run)


def write_fmus(out, fmi_version: str = "both") -> list[Path]:
    """Copy the default FMUs and SSPs (:func:`cartpole.cosim.paths.default`; FMI 2.0:
    :data:`~cartpole.cosim.paths.FILES`, FMI 3.0: :data:`~cartpole.cosim.paths.FMI3_FILES`
    beside them) into ``out``, under the same relative names.

    Each is written under a temporary name and renamed, so ``out`` never holds a part of
    one. Returns the written paths. ``fmi_version``: ``"2"``, ``"3"`` or ``"both"``.

    Raises
    ------
    UsageError
        When a default file is missing, naming where it was looked for.
    """
    if fmi_version not in ("2", "3", "both"):
        raise UsageError(f"fmi_version {fmi_version!r} is not allowed: 2, 3 or both")
    folder = paths.default("controller").parent
    names = ([*paths.FILES.values()] if fmi_version in ("2", "both") else []) + \
        ([*paths.FMI3_FILES.values()] if fmi_version in ("3", "both") else [])
    sources = {name: folder / name for name in names}
    missing = [str(p) for p in sources.values() if not p.is_file()]
    if missing:
        raise UsageError(f"no FMUs to write: {', '.join(missing)} not found (cartpole installed "
                         "with `pip install .` ships them; in a checkout, run `python build.py`)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, source in sources.items():
        target = out / name
        target.parent.mkdir(exist_ok=True)
        with outputs.published(target, "--out") as part:    # the output policy's
            shutil.copyfile(source, part)
        written.append(target)
    return written


def run(args) -> int:
    """Write the files and print each path."""
    out = check_output_folder(args.out)
    for path in write_fmus(out, args.fmi_version):
        print(path)
    return ExitStatus.OK
