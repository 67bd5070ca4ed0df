"""Where the built FMUs are found when none is given: the one place that says so.

A wheel (``pip install .``, not editable) ships them, built at wheel build, in
``cartpole/fmus/`` (:data:`INSTALLED`): where that folder holds them, they are the
default. Otherwise (a checkout, an editable install) ``python build.py`` writes them
into ``dist/``, and a default is that folder relative to the working directory (so
``cartpole`` run from the repository's root finds them).
"""
from __future__ import annotations

from pathlib import Path
from cartpole.errors import InvalidValueError

__all__ = ["DIST", "INSTALLED", "FILES", "FMI3_DIR", "FMI3_FILES", "installed", "default", "resolve",
           "beside", "CONTROLLER_FMU", "PLANT_FMU", "NATIVE_PLANT_FMU", "SSP", "default_help"]

DIST = Path("dist")             # relative: resolved against the working directory when used
INSTALLED = Path(__file__).resolve().parents[1] / "fmus"    # filled by build_hooks.py
FILES = {"controller": "CartPoleController.fmu", "plant": "CartPolePlant.fmu",
         "ssp": "CartPole.ssp",
         # the plant in C (FMI 2.0 CS and ME; CartPolePlantNative3.fmu beside it is FMI 3.0)
         "native_plant": "CartPolePlantNative.fmu"}
# The folder under dist/ of the FMI 3.0 builds (build.py's FMI3_DIR; a test holds them equal).
FMI3_DIR = "fmi3"
# The FMI 3.0 builds, relative to the folder of FILES (the SSP there bundles the FMI 3.0 pair).
FMI3_FILES = {"controller": f"{FMI3_DIR}/CartPoleController.fmu", "ssp": f"{FMI3_DIR}/CartPole.ssp",
              "native_plant": "CartPolePlantNative3.fmu"}


def installed() -> bool:
    """True when this cartpole was installed from a wheel that ships the FMUs and the SSP."""
    return all((INSTALLED / name).is_file() for name in FILES.values())


def default(kind: str, root=None) -> Path:
    """The default path of the ``controller`` or ``plant`` FMU or of the ``ssp``: the
    installed one (:func:`installed`), else under ``dist/`` of the working directory; under
    ``dist/`` of ``root`` (a checkout) when given."""
    try:
        name = FILES[kind]
    except KeyError:
        raise InvalidValueError(f"kind {kind!r} is not allowed: choose from {', '.join(FILES)}") from None
    if root is not None:
        return Path(root) / DIST / name
    return INSTALLED / name if installed() else DIST / name


def beside(path, kind: str) -> Path:
    """The file of ``kind`` in the folder of ``path`` (the SSP beside the FMUs it bundles)."""
    return Path(path).parent / FILES[kind]


def resolve(path, kind: str) -> Path:
    """``path`` as given, or the default of ``kind`` when it is None."""
    return default(kind) if path is None else Path(path)


# The defaults as strings, for signatures and argparse (which prints them as given).
CONTROLLER_FMU = str(default("controller"))
PLANT_FMU = str(default("plant"))
NATIVE_PLANT_FMU = str(default("native_plant"))
SSP = str(default("ssp"))


def default_help(kind: str) -> str:
    """What a default resolves to, for a help line: ``dist/X.fmu in the working directory``
    (for the controller, with where its FMI 3.0 build lies), or the installed file."""
    if installed():
        return f"{default(kind)}, installed with cartpole"
    fmi3 = (f"; FMI 3.0: {DIST / FMI3_DIR / FILES[kind]}" if kind == "controller" else "")
    return f"{default(kind)} in the working directory{fmi3}"

