"""A Markdown table of an FMU's variables, read from its modelDescription."""
from __future__ import annotations

import zipfile
from pathlib import Path

from cartpole.errors import FmuFileError, FmuNotFoundError
from plant import interface

__all__ = ["FmuFileError", "CONTROLLER_INPUTS", "CONTROLLER_OUTPUTS", "PLANT_INPUTS",
           "PLANT_OUTPUTS", "model_description", "check_fmu", "variable_table",
           "update_readme"]

# The Real variables a master exchanges every step (the controller's `fault` flag is read
# apart): what an FMU given as the controller or the plant must have.
CONTROLLER_INPUTS = interface.names(interface.CONTROLLER, "input")
CONTROLLER_OUTPUTS = interface.names(interface.CONTROLLER, "output", "Real")
PLANT_INPUTS = interface.names(interface.PLANT, "input")
PLANT_OUTPUTS = interface.names(interface.PLANT, "output")


def model_description(fmu_path, label: str = "", inputs=(), outputs=(),
                      co_simulation: bool = False):
    """The parsed modelDescription of ``fmu_path``, or a one-line :class:`FmuFileError`.

    Parameters
    ----------
    fmu_path : str or Path
    label : str
        What the file should be (``'controller'``, ``'plant'``), for the messages.
    inputs, outputs : sequence of str
        Variables the FMU must have with that causality (the ones a master exchanges).
    co_simulation : bool
        Require an FMI 2.0 or 3.0 co-simulation FMU (what our masters load).

    Returns
    -------
    fmpy.model_description.ModelDescription

    Raises
    ------
    FmuFileError
        If the path is missing, a folder, not a zip archive, holds no valid
        modelDescription.xml, or lacks what ``inputs``, ``outputs`` and
        ``co_simulation`` ask for.
    """
    from fmpy import read_model_description

    path = Path(fmu_path)
    what = f"{label} FMU {str(path)!r}" if label else f"FMU {str(path)!r}"
    if not path.exists():
        raise FmuNotFoundError(f"{what} not found"
                           + (": build it with `python build.py`" if label else ""))
    if path.is_dir():
        raise FmuFileError(f"{what} is a folder: give the .fmu file")
    if not zipfile.is_zipfile(path):
        raise FmuFileError(f"{what} is not an FMU: not a zip archive")
    try:
        md = read_model_description(str(path))
    except Exception as exc:      # fmpy raises KeyError, lxml or its own errors: all mean "not an FMU"
        raise FmuFileError(f"{what} is not an FMU: {' '.join(str(exc).split())}") from None
    if co_simulation and (md.fmiVersion not in ("2.0", "3.0") or md.coSimulation is None):
        raise FmuFileError(f"{what} is not an FMI 2.0 or 3.0 co-simulation FMU (FMI {md.fmiVersion}"
                           f"{'' if md.coSimulation else ', no co-simulation'})")
    causality = {v.name: v.causality for v in md.modelVariables}
    for names, kind in ((inputs, "input"), (outputs, "output")):
        for name in names:
            if causality.get(name) != kind:
                raise FmuFileError(f"{what} is not a {label or 'suitable'} FMU: it has no "
                                   f"{kind} {name!r}")
    return md


def check_fmu(path, kind: str) -> Path:
    """Refuse a controller or plant FMU that is missing, not an FMU, or the other one.

    Returns
    -------
    Path

    Raises
    ------
    cartpole.errors.FmuFileError
        (:class:`~cartpole.errors.FmuNotFoundError`, also a ``FileNotFoundError``, when
        there is no file); the message names the path and what is wrong.
    """
    inputs, outputs = {"controller": (CONTROLLER_INPUTS, CONTROLLER_OUTPUTS),
                       "plant": (PLANT_INPUTS, PLANT_OUTPUTS),
                       "native_plant": (PLANT_INPUTS, PLANT_OUTPUTS)}[kind]
    model_description(path, kind, inputs, outputs, co_simulation=True)
    return Path(path)


def variable_table(fmu_path) -> str:
    """One row per variable: name, causality, type, unit, start, min, max, description.

    Raises
    ------
    FmuFileError
        If ``fmu_path`` is not a readable FMU.
    """
    md = model_description(fmu_path)
    lines = ["| name | causality | type | unit | start | min | max | description |",
             "|---|---|---|---|---|---|---|---|"]
    for v in md.modelVariables:
        cells = [f"`{v.name}`", v.causality, v.type, v.unit or "", v.start or "",
                 v.min or "", v.max or "", (v.description or "").replace("|", "\\|")]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


def update_readme(readme, fmu_paths) -> None:
    """Replace the table under each Markdown heading "### `NAME.fmu`" by the FMU's own."""
    import re

    text = Path(readme).read_text()
    for path in map(Path, fmu_paths):
        heading = f"### `{path.name}`\n\n"
        start = text.index(heading) + len(heading)
        end = re.compile(r"\n\n").search(text, start).start()
        text = text[:start] + variable_table(path) + text[end:]
    from cartpole.results.outputs import write_text

    write_text(readme, text, "readme")
