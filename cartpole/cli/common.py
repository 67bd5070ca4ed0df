"""What every subcommand shares: the parser, the argument types and the checks run
before anything is created.

Each argument type refuses a bad value with a message naming it; each check raises
:class:`~cartpole.errors.UsageError`, which :func:`cartpole.cli.main` prints as one line.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

import controller
import plant.scenarios as plant_scenarios
from plant import interface

from cartpole.cosim import describe, paths
from cartpole.errors import ExitStatus, FmuFileError, InvalidValueError, UsageError
from cartpole.results import outputs
from cartpole.results.outputs import check_writable
from cartpole.signals import deferred_signals

__all__ = ["RESULTS", "ExitStatus", "USAGE_STATUS", "INCOMPLETE_STATUS", "STARTUP_STATUS",
           "INTERRUPTED_STATUS",
           "UsageError", "Parser", "HelpFormatter", "one_line", "finite", "whole", "positive", "non_negative",
           "count", "non_negative_count", "port_number", "method_argument", "scenario_argument",
           "discretization_argument", "methods_argument", "check_output_file", "run_rig_runs",
           "check_output_folder", "check_fmu", "check_fmus", "make_parents",
           "deferred_signals", "published", "add_method_option",
           "add_super_twisting_options", "add_fmu_options", "add_key_file_option"]

RESULTS = Path("results")                 # every default output lies under it (git-ignored)
# The exit statuses, from their one table (cartpole.errors.ExitStatus).
USAGE_STATUS = ExitStatus.USAGE           # argparse's status for a usage error; ours too
INCOMPLETE_STATUS = ExitStatus.INCOMPLETE  # a HIL run stopped early; a study left runs to do
STARTUP_STATUS = ExitStatus.STARTUP       # a HIL run whose rig never answered
INTERRUPTED_STATUS = ExitStatus.INTERRUPTED


def one_line(text) -> str:
    """``text`` with its white space folded: an error message of one line."""
    return " ".join(str(text).split())


class Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line on stderr (no usage dump).

    A subcommand's parser (``strict``, set by :func:`cartpole.cli.build_parser`) refuses
    an argument it does not know itself, naming the subcommand, with its usage line and the
    closest of its flags; argparse would leave it to the top-level parser, which names
    only ``cartpole``.
    """

    strict = False

    def __init__(self, *args, **kwargs):
        # A shortened flag (--stop-tim) is a typo to name, not a flag to guess.
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.exit(USAGE_STATUS, f"{self.prog}: error: {one_line(message)} "
                                f"(see {self.prog} --help)\n")

    def parse_known_args(self, args=None, namespace=None):
        namespace, extras = super().parse_known_args(args, namespace)
        if extras and self.strict:
            self.unrecognized(extras)
        return namespace, extras

    def flags(self) -> list:
        """The option strings this parser offers (not the hidden, renamed ones)."""
        return [o for a in self._actions if a.help != argparse.SUPPRESS
                for o in a.option_strings]

    def unrecognized(self, extras) -> None:
        """Exit with status 2: ``extras[0]`` is not an argument of this parser."""
        import difflib

        given = extras[0]
        flag = given.split("=", 1)[0]
        close = (difflib.get_close_matches(flag, self.flags(), n=1, cutoff=0.6)
                 if flag.startswith("-") else [])
        hint = f": did you mean {close[0]}?" if close else ""
        self.print_usage(sys.stderr)
        self.error(f"unrecognized argument {given!r}{hint}")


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

def _number(low: float | None = None, strict: bool = False, integer: bool = False,
            high: float | None = None):
    kind = "a whole number" if integer else "a finite number"
    bound = "" if low is None else f" {'>' if strict else '>='} {low:g}"
    bound += "" if high is None else f"{' and' if bound else ''} <= {high:g}"

    def parse(text: str):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {kind}{bound}") from None
        if not math.isfinite(value) or (low is not None and (value < low or strict
                                                             and value == low)) or (
                high is not None and value > high):
            raise argparse.ArgumentTypeError(f"{text!r} is not allowed: give {kind}{bound}")
        return value
    return parse


finite = _number()
whole = _number(integer=True)
positive = _number(0, strict=True)
non_negative = _number(0)
count = _number(1, integer=True)
non_negative_count = _number(0, integer=True)
port_number = _number(0, integer=True, high=65535)
share = _number(0, high=1)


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


def _given_path(text, option: str, what: str) -> Path:
    """``text`` as a path; an empty one (Path('') is the current folder) is refused."""
    if not str(text).strip():
        raise UsageError(f"{option} {str(text)!r} is not allowed: give {what}")
    return Path(text)


def check_output_file(path, option: str = "--out") -> Path:
    """Refuse an output file that breaks the output policy (:mod:`cartpole.results.outputs`:
    a new name or a regular file, never a link, folder, device or FIFO) or cannot be
    created; creates nothing.

    Raises
    ------
    UsageError
    """
    path = _given_path(path, option, "a file name")
    try:
        return outputs.check_file(path, option)
    except InvalidValueError as exc:
        raise UsageError(str(exc)) from None


def check_output_folder(path, option: str = "--out") -> Path:
    """Refuse an output folder that is a file, cannot be created, or holds a link, a device
    or a FIFO (:func:`cartpole.results.outputs.check_folder`); creates nothing.

    Raises
    ------
    UsageError
    """
    path = _given_path(path, option, "a folder")
    try:
        return outputs.check_folder(path, option)
    except InvalidValueError as exc:
        raise UsageError(str(exc)) from None


def check_fmu(path, label: str) -> None:
    """Refuse a controller or plant FMU that is missing, not an FMU, or the other one.

    Raises
    ------
    UsageError
    """
    try:
        describe.check_fmu(_given_path(path, f"--{label}-fmu", "an .fmu file"), label)
    except FmuFileError as exc:
        raise UsageError(f"--{label}-fmu: {exc}") from None


def run_rig_runs(args, name: str, make_study, run, page: str, files: str) -> int:
    """A study of HIL runs on the sim rig through the controller FMU, on Dask (``rig-study``,
    ``limit-cycle``): ``make_study()`` checked (its ValueError a usage error naming
    ``name``), the workers, ``--out`` and the FMU checked, ``run(study, out)`` run (it
    returns the rows' count), ``DIR/page`` printed, then ``files`` written. Status 3 while
    runs are left to resume, 130 on Ctrl-C."""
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
        return INTERRUPTED_STATUS
    print((out / page).read_text())
    print(f"wrote {out}/{files}")
    return INCOMPLETE_STATUS if done < len(study.runs()) else ExitStatus.OK


def check_fmus(args) -> None:
    """:func:`check_fmu` of ``--controller-fmu`` and ``--plant-fmu``."""
    check_fmu(args.controller_fmu, "controller")
    check_fmu(args.plant_fmu, "plant")


def make_parents(path) -> Path:
    """Create the parent folders of an output file (call once the run starts)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path




# Write an output under a temporary name, renamed only on success (the output policy's).
published = outputs.published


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


def add_key_file_option(p):
    """``--key-file``: the key a ``udp://`` rig shares with its node (``hil``, ``rig-check``)."""
    from cartpole.hil.protocol import DEFAULT_KEY_FILE

    p.add_argument("--key-file", default=str(DEFAULT_KEY_FILE), metavar="PATH",
                   help="udp rigs: the key shared with the node, hex digits, mode 0600 "
                   "(cartpole rig-emulator creates it on loopback) (default %(default)s)")


def add_fmu_options(p, plant: bool = True):
    """``--controller-fmu`` and (unless ``plant`` is False) ``--plant-fmu``, defaulting to
    :mod:`cartpole.cosim.paths`."""
    p.add_argument("--controller-fmu", default=paths.CONTROLLER_FMU, metavar="FMU",
                   help=f"controller FMU (default: {paths.default_help('controller')})")
    if plant:
        p.add_argument("--plant-fmu", default=paths.PLANT_FMU, metavar="FMU",
                       help=f"plant FMU (default: {paths.default_help('plant')})")
