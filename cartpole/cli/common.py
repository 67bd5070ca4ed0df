"""What every subcommand shares: the parser, the argument types and the checks run
before anything is created.

Each argument type refuses a bad value with a message naming it; each check raises
:class:`~cartpole.errors.UsageError`, which :func:`cartpole.cli.main` prints as one line.
"""
from __future__ import annotations

import argparse
import contextlib
import math
import os
from pathlib import Path

import controller
import plant.scenarios as plant_scenarios
from plant import interface

from cartpole.cosim import paths
from cartpole.errors import FmuFileError, InvalidValueError, UsageError
from cartpole.results.outputs import check_writable
from cartpole.signals import deferred_signals

__all__ = ["RESULTS", "USAGE_STATUS", "INCOMPLETE_STATUS",
           "UsageError", "Parser", "HelpFormatter", "one_line", "positive", "non_negative",
           "count", "non_negative_count", "method_argument", "scenario_argument",
           "discretization_argument", "methods_argument", "check_output_file", "run_rig_runs",
           "check_output_folder", "check_fmu", "check_fmus", "make_parents",
           "deferred_signals", "published", "add_method_option",
           "add_super_twisting_options", "add_fmu_options"]

RESULTS = Path("results")                 # every default output lies under it (git-ignored)
USAGE_STATUS = 2                          # argparse's status for a usage error; ours too
INCOMPLETE_STATUS = 3                     # a HIL run stopped early; a study left runs to do


def one_line(text) -> str:
    """``text`` with its white space folded: an error message of one line."""
    return " ".join(str(text).split())


class Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line on stderr (no usage dump)."""

    def error(self, message):
        self.exit(USAGE_STATUS, f"{self.prog}: error: {one_line(message)} "
                                f"(see {self.prog} --help)\n")


class HelpFormatter(argparse.HelpFormatter):
    """Appends ``(default: X)`` to every help line that does not state its default."""

    def __init__(self, prog):
        super().__init__(prog, max_help_position=30)

    def _get_help_string(self, action):
        text = action.help or ""
        if ("default" in text or action.default in (None, False, argparse.SUPPRESS)
                or action.default == []):
            return text
        return text + " (default: %(default)s)"


# ---- argument types: each refuses a bad value with a message naming it ----------------

def _number(low: float | None = None, strict: bool = False, integer: bool = False):
    kind = "a whole number" if integer else "a finite number"
    bound = "" if low is None else f" {'>' if strict else '>='} {low:g}"

    def parse(text: str):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {kind}") from None
        if not math.isfinite(value) or (low is not None and (value < low or strict
                                                             and value == low)):
            raise argparse.ArgumentTypeError(f"{text!r} is not allowed: give {kind}{bound}")
        return value
    return parse


positive = _number(0, strict=True)
non_negative = _number(0)
count = _number(1, integer=True)
non_negative_count = _number(0, integer=True)


def _code_argument(fmu: str, kind: str, codes: dict):
    """An argument type: a name of ``codes`` (``{FMU code: name}``, those of the FMU's
    parameter ``kind`` the command offers) or its code, decoded by the interface."""
    def parse(text: str) -> str:
        value = text.strip()
        try:
            name = interface.decode(fmu, kind, int(value) if value.lstrip("-").isdigit()
                                    else value)
        except ValueError:
            name = None
        if name in codes.values():
            return name
        raise argparse.ArgumentTypeError(
            f"{kind} {text!r} is not allowed: choose one of "
            + ", ".join(f"{n} ({c})" for c, n in codes.items()))
    parse.__doc__ = f"A {kind} by name or by its FMU code."
    return parse


method_argument = _code_argument("controller", "method", controller.METHOD_CODES)
# The named scenarios: custom (code 3) is what --set of a scenario parameter makes.
scenario_argument = _code_argument("plant", "scenario", {
    c: n for c, n in plant_scenarios.SCENARIO_CODES.items() if n in plant_scenarios.SCENARIOS})
discretization_argument = _code_argument("controller", "discretization",
                                         controller.DISCRETIZATION_CODES)


def methods_argument(text: str) -> list:
    """``M1,M2,...``: methods by name or code, each once."""
    names = [method_argument(part) for part in text.split(",")]
    if len(set(names)) < len(names):
        raise argparse.ArgumentTypeError(f"{text!r} names a method twice")
    return names


def _writable_ancestor(folder: Path, option: str, path) -> None:
    """The nearest existing ancestor of ``folder`` must be a folder we can create files in."""
    try:
        check_writable(folder, option, path)
    except InvalidValueError as exc:
        raise UsageError(str(exc)) from None


def _given_path(text, option: str, what: str) -> Path:
    """``text`` as a path; an empty one (Path('') is the current folder) is refused."""
    if not str(text).strip():
        raise UsageError(f"{option} {str(text)!r} is not allowed: give {what}")
    return Path(text)


def check_output_file(path, option: str = "--out") -> Path:
    """Refuse an output file that is a folder or cannot be created; creates nothing.

    Raises
    ------
    UsageError
    """
    path = _given_path(path, option, "a file name")
    if path.is_dir():
        raise UsageError(f"{option} {str(path)!r} is a folder: give a file name")
    if path.exists() and not os.access(path, os.W_OK):
        raise UsageError(f"{option} {str(path)!r} is not writable")
    _writable_ancestor(path.parent, option, path)
    return path


def check_output_folder(path, option: str = "--out") -> Path:
    """Refuse an output folder that is a file or cannot be created; creates nothing.

    Raises
    ------
    UsageError
    """
    path = _given_path(path, option, "a folder")
    if path.exists() and not path.is_dir():
        raise UsageError(f"{option} {str(path)!r} is a file: give a folder")
    _writable_ancestor(path, option, path)
    return path


def check_fmu(path, label: str) -> None:
    """Refuse a controller or plant FMU that is missing, not an FMU, or the other one.

    Raises
    ------
    UsageError
    """
    try:
        paths.check_fmu(_given_path(path, f"--{label}-fmu", "an .fmu file"), label)
    except FmuFileError as exc:
        raise UsageError(f"--{label}-fmu: {exc}") from None


def run_rig_runs(args, name: str, make_study, run, page: str, files: str) -> int:
    """A study of HIL runs on the sim rig through the controller FMU, on Dask (``rig-study``,
    ``limit-cycle``): ``make_study()`` checked (its ValueError a usage error naming
    ``name``), the workers, ``--out`` and the FMU checked, ``run(study, out)`` run (it
    returns the rows' count), ``DIR/page`` printed, then ``files`` written. Status 3 while
    runs are left to resume, 130 on Ctrl-C."""
    import sys

    from cartpole.studies.sweep import check_workers

    try:
        study = make_study()
    except ValueError as exc:
        raise UsageError(f"the {name}: {exc}") from None
    check_workers(args.workers, "--workers")
    out = check_output_folder(args.out)
    check_fmu(args.controller_fmu, "controller")
    try:
        done = run(study, out)
    except KeyboardInterrupt:
        print("interrupted: the finished runs are in results.csv; the same command with "
              "--resume runs the rest", file=sys.stderr)
        return 130
    print((out / page).read_text())
    print(f"wrote {out}/{files}")
    return INCOMPLETE_STATUS if done < len(study.runs()) else 0


def check_fmus(args) -> None:
    """:func:`check_fmu` of ``--controller-fmu`` and ``--plant-fmu``."""
    check_fmu(args.controller_fmu, "controller")
    check_fmu(args.plant_fmu, "plant")


def make_parents(path) -> Path:
    """Create the parent folders of an output file (call once the run starts)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path




@contextlib.contextmanager
def published(path):
    """Write an output file under a temporary name, renamed to ``path`` only on success.

    Yields the temporary path (``.NAME.part`` beside ``path``); on an exception it is
    removed, so ``path`` only ever holds a finished output (an earlier one is kept).
    """
    path = make_parents(path)
    part = path.with_name(f".{path.name}.part")
    try:
        yield part
    except BaseException:
        part.unlink(missing_ok=True)
        raise
    os.replace(part, path)


# ---- options that several subcommands take, with the same meaning --------------------------

def add_method_option(p, default, help_default=None):
    """``--method``: a control law by name or FMU code."""
    p.add_argument("--method", type=method_argument, default=default, metavar="METHOD",
                   help=f"control law: {', '.join(controller.METHODS)}, or its FMU code "
                   f"{min(controller.METHOD_CODES)}-{max(controller.METHOD_CODES)} "
                   f"(default: {help_default or '%(default)s'})")


def add_super_twisting_options(p):
    """``--discretization`` and ``--u-max`` of the super-twisting law."""
    p.add_argument("--discretization", type=discretization_argument, default="explicit",
                   metavar="{explicit,implicit}", help="of ASTDTSMC's super-twisting term, or "
                   "its FMU code 1-2 (default: %(default)s, the paper's forward Euler)")
    p.add_argument("--u-max", type=non_negative, default=0.0, metavar="N", help="force limit of the "
                   "controller [N], conditioned on by the implicit law (default: %(default)s, none)")


def add_fmu_options(p, plant: bool = True):
    """``--controller-fmu`` and (unless ``plant`` is False) ``--plant-fmu``, defaulting to
    :mod:`cartpole.cosim.paths`."""
    p.add_argument("--controller-fmu", default=paths.CONTROLLER_FMU, metavar="FMU",
                   help=f"controller FMU (default: {paths.default_help('controller')})")
    if plant:
        p.add_argument("--plant-fmu", default=paths.PLANT_FMU, metavar="FMU",
                       help=f"plant FMU (default: {paths.default_help('plant')})")
