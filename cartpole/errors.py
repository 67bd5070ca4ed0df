"""The project's errors: one base class, so a caller can catch every refusal of ours at once.

Each keeps the built-in base its callers catch (``ValueError`` for a refused value,
``RuntimeError`` for a run that failed), so ``except ValueError`` goes on working.
"""
from __future__ import annotations

import enum

__all__ = ["CartpoleError", "InvalidValueError", "RunError", "UsageError", "FmuFileError",
           "FmuNotFoundError", "StartupError", "ExitStatus", "exit_status_table"]


class CartpoleError(Exception):
    """The base of every error this project raises on purpose; the message is one line."""


class InvalidValueError(CartpoleError, ValueError):
    """A refused value (a case, a study, a rig, a setting); the message names it and what is
    allowed."""


class RunError(CartpoleError, RuntimeError):
    """A run that cannot go on (a rig that does not answer, an FMU that failed)."""


class UsageError(CartpoleError, ValueError):
    """A refused argument; the message names the bad value and what is allowed."""


class FmuFileError(CartpoleError, ValueError):
    """A path that is not a readable FMU; the message names the path and what is wrong."""


class FmuNotFoundError(FmuFileError, FileNotFoundError):
    """An FMU path where there is no file (``python build.py`` makes the default ones)."""


class StartupError(RunError):
    """A run that never started: its rig did not answer or could not be opened. Nothing was
    written; the message names the rig and what to check."""


class ExitStatus(enum.IntEnum):
    """The exit statuses of the ``cartpole`` command: the one table of them.

    Each member is its status and its :attr:`meaning`; :func:`exit_status_table` renders
    them for ``docs/reference/exit-status.md``, and a test holds every status the command
    returns to this table.
    """

    OK = 0, "the command did what it was asked"
    USAGE = 2, ("a refused argument or input file, an FMU's refusal of a parameter, or a run "
                "that failed (one line on stderr names the bad value; argparse's status)")
    INCOMPLETE = 3, ("the run or study stopped early: a HIL run's safety stop (e-stop, a "
                     "limit, sensor silence, lateness), a rig-check step that saw something "
                     "unexpected, a study with runs left to `--resume`")
    STARTUP = 4, ("a HIL run or rig check that never started: its rig did not answer or "
                  "could not be opened (no node at `udp://HOST:PORT`, no card); nothing was "
                  "written")
    INTERRUPTED = 130, ("interrupted by Ctrl-C or SIGTERM (128 + SIGINT, the shells' rule); "
                        "the rig emulator, a service, ends on them with 0")

    def __new__(cls, value: int, meaning: str):
        member = int.__new__(cls, value)
        member._value_ = value
        member.meaning = meaning
        return member


def exit_status_table() -> str:
    """The Markdown table of :class:`ExitStatus`: status, name, meaning."""
    lines = ["| status | name | meaning |", "|---|---|---|"]
    lines += [f"| {s.value} | `{s.name}` | {s.meaning} |" for s in ExitStatus]
    return "\n".join(lines) + "\n"

