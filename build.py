"""Build the controller FMU, the plant FMU and the SSP of the closed loop into dist/.

The controller is also built in FMI 3.0 (pythonfmu3) into dist/fmi3/; the SSP of the
FMI 3 pair is written there once an FMI 3 plant (dist/fmi3/CartPolePlant.fmu) is there.

    python build.py [--dest DIR]

Each FMU bundles the project packages it needs under a private package name
``<slave module>_lib``, where the slave module's name carries a hash of
everything bundled: two different builds (or the host's own copy of the
project) loaded in one process never share modules. The output is
byte-for-byte reproducible: rebuilding unchanged sources rewrites the same files.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent

# FMU name -> (slave source, project packages bundled next to fmu_support). Both bundle
# `plant`, and with it plant/interface.py, the variables every slave declares.
FMUS = {
    "CartPoleController": ("fmu_src/cartpole_controller.py", ("controller", "plant")),
    "CartPolePlant": ("fmu_src/cartpole_plant.py", ("plant",)),
}
# The SSP's component of each FMU (its key in plant.interface.FMUS).
COMPONENTS = {"CartPoleController": "controller", "CartPolePlant": "plant"}
SUPPORT = "fmu_src/fmu_support.py"
LICENSES = "fmu_src/licenses"             # the texts of the licences of what pythonfmu bundles
CORE = "fmu_src/fmu_core.py"              # bundled beside each adapter, which imports it
METADATA = "fmu_src/fmu_metadata.py"      # bundled beside fmu_support, which imports it
STATES = "fmu_src/fmi_states.py"          # likewise: the state machine, also the shim's
INTERFACE = "plant/interface.py"

# The module pythonfmu loads. It holds no code: pythonfmu 0.7.0 runs it again at
# every fmi2Instantiate, and a class defined here would be made anew (and leaked)
# each time; an import only binds the one class again.
ENTRY = '''"""pythonfmu's entry module of {name}: the slave is {lib}.slave."""
from {lib} import fmu_support as _support
from {lib}.slave import {cls}

_support.settle_instantiation(globals(), locals(), "{cls}")
'''
SHIM = "fmu_src/shim/fmi2_shim.c"
LOADER = "fmu_src/shim/python_loader.h"   # included by both shims

# The FMI 3.0 controller (pythonfmu3): the same slave module, its own adapter bundled as
# the FMU's fmu_support, into dest/fmi3/.
FMUS3 = {"CartPoleController": ("fmu_src/cartpole_controller.py", ("controller", "plant"))}
SUPPORT3 = "fmu_src/fmu_support3.py"
STATES3 = "fmu_src/fmi3_states.py"
SHIM3 = "fmu_src/shim/fmi3_shim.c"
FMI3_DIR = "fmi3"
# pythonfmu3 finds the slave class by a line "class NAME(... Fmi3Slave ...):" in the entry
# module (a regular expression over its text), so the entry module defines one: the slave
# with nothing added. pythonfmu3 imports the module once per process.
ENTRY3 = '''"""pythonfmu3's entry module of {name}: the slave is {lib}.slave."""
from pythonfmu3 import Fmi3Slave

from {lib}.slave import {cls} as _Slave


class {cls}(_Slave, Fmi3Slave):
    """{name} as pythonfmu3 loads it: {lib}.slave.{cls}, nothing added."""
'''

STEP_IO = "fmu_src/shim/step_io.h"       # cartpole_doStepIO, the shim's and the native plant's
FMI2_TYPES = "fmu_src/shim/fmi2_types.h"  # FMI 2.0's types, likewise
# The native plant FMU (C, no interpreter): its source, and the module that writes its C
# header and modelDescriptions from plant/interface.py.
NATIVE = "fmu_src/native_plant.py"


def _sources(slave: str, packages, fmi: int = 2) -> list[Path]:
    # fmi_states (with fmi3_states, which it renders as FMI3_COSIMULATION) in both
    files = [ROOT / slave, ROOT / CORE, ROOT / METADATA, ROOT / LOADER, ROOT / STATES,
             ROOT / STATES3, ROOT / "LICENSE", *sorted((ROOT / LICENSES).iterdir())]
    files += ([ROOT / SUPPORT, ROOT / SHIM, ROOT / STEP_IO, ROOT / FMI2_TYPES] if fmi == 2
              else [ROOT / SUPPORT3, ROOT / SHIM3])
    for pkg in packages:
        files += sorted((ROOT / pkg).rglob("*.py"))
    return files


def _project() -> dict:
    import tomllib

    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["project"]


def project_version() -> str:
    """The project's version, from pyproject.toml (its one place): the FMUs' ``version``."""
    return _project()["version"]


def copyright_line() -> str:
    """The copyright line of LICENSE (its one place): the FMUs' ``copyright``."""
    return next(line.strip() for line in (ROOT / "LICENSE").read_text().splitlines()
                if line.startswith("Copyright"))


def generation_time(files) -> str:
    """The FMUs' ``generationDateAndTime``: ``SOURCE_DATE_EPOCH`` when set (the reproducible
    builds convention), else when the newest of the bundled sources was last changed, so
    that rebuilding unchanged sources gives the same bytes."""
    import datetime

    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    try:
        stamp = int(epoch) if epoch else max(int(f.stat().st_mtime) for f in files)
    except ValueError:
        raise SystemExit(f"build.py: SOURCE_DATE_EPOCH={epoch!r} is not allowed: it must be "
                         "a whole number of seconds since 1970") from None
    when = datetime.datetime.fromtimestamp(stamp, datetime.timezone.utc)
    return when.strftime("%Y-%m-%dT%H:%M:%SZ")


def about(files) -> dict[str, str]:
    """The modelDescription's attributes about the FMU: ``copyright``, ``license`` (of
    everything bundled), ``generationTool`` and ``generationDateAndTime``."""
    from importlib.metadata import version

    metadata = _load(METADATA)
    return {"copyright": copyright_line(), "license": metadata.license_expression(),
            "generationTool": f"cartpole-smc {project_version()} build.py "
                              f"(pythonfmu {version('pythonfmu')})",
            "generationDateAndTime": generation_time(files)}


def licenses(exporter: str = "pythonfmu") -> dict[str, bytes]:
    """``documentation/licenses/``: the text of each licence of ``fmu_metadata.BUNDLED``.

    The exporter's (pythonfmu, or pythonfmu3 for the FMI 3.0 FMU; both MIT) is read from the
    installed distribution, whose files the FMU bundles."""
    from importlib.metadata import distribution

    dist = distribution(exporter)
    mit = next((f for f in dist.files or () if f.name.upper().startswith("LICENSE")), None)
    if mit is None:
        raise SystemExit(f"build.py: the installed {exporter} has no LICENSE file to bundle")
    texts = {"cartpole-smc.txt": (ROOT / "LICENSE").read_bytes(),
             "pythonfmu.txt": dist.locate_file(mit).read_bytes()}
    for name in ("MPL-2.0.txt", "BSD-2-Clause-FMI.txt"):
        texts[name] = (ROOT / LICENSES / name).read_bytes()
    assert sorted(texts) == sorted(row[3] for row in _load(METADATA).BUNDLED)
    return {f"documentation/licenses/{name}": data for name, data in texts.items()}


def _digest(files, entry: str = ENTRY) -> str:
    h = hashlib.sha256(entry.encode() + project_version().encode())
    for f in files:
        h.update(str(f.relative_to(ROOT)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def guid(name: str, fmi: int = 2) -> str:
    """The GUID (FMI 3.0: instantiation token) of the FMU ``name``: a hash of everything it
    bundles and the version (the modelDescription's, and the shim's, which refuses any
    other in fmi2Instantiate / fmi3InstantiateCoSimulation)."""
    slave, packages = (FMUS if fmi == 2 else FMUS3)[name]
    digest = _digest(_sources(slave, packages, fmi), ENTRY if fmi == 2 else ENTRY3)
    return "{%s-%s-%s-%s-%s}" % (digest[:8], digest[8:12], digest[12:16], digest[16:20],
                                 digest[20:32])


def _reproducible_zip(path: Path, replace: dict | None = None) -> None:
    """Rewrite a zip with sorted entries and fixed timestamps; ``replace`` sets entries."""
    with zipfile.ZipFile(path) as z:
        entries = {i.filename: z.read(i) for i in z.infolist() if not i.is_dir()}
    entries.update(replace or {})
    entries = sorted(entries.items())
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in entries:
            info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            z.writestr(info, data)


# The shim's names for FMI's types, causalities and variabilities (its T_, C_, V_ enums).
_C_TYPES = ("Real", "Integer", "Boolean", "String")
_C_CAUSALITIES = ("parameter", "calculatedParameter", "input", "output", "local", "independent")
_C_VARIABILITIES = ("constant", "fixed", "tunable", "discrete", "continuous")


def shim_table(component: str) -> str:
    """The C header of one FMU's variable table for the shim, from ``plant/interface.py``.

    One row per variable in value-reference order: its name, type, causality,
    variability and its slot in the memory the shim shares with the slave
    (``fmu_support.shared_layout``, the one definition of that layout), -1 if the
    variable is not shared.
    """
    variables = _interface().FMUS[component]
    layout = _load(METADATA).shared_layout(variables)
    rows = []
    for var in variables:
        slot = layout["slots"].get(var.name, -1)
        rows.append(f'    X("{var.name}", {_C_TYPES.index(var.type)}, '
                    f'{_C_CAUSALITIES.index(var.causality)}, '
                    f'{_C_VARIABILITIES.index(var.variability)}, {slot})')
    return ("/* Generated by build.py from plant/interface.py: do not edit. */\n"
            f"#define CARTPOLE_N_SHARED_REAL {layout['n_real']}\n"
            f"#define CARTPOLE_N_SHARED_BOOLEAN {layout['n_boolean']}\n"
            "#define CARTPOLE_VARIABLES(X) \\\n" + " \\\n".join(rows) + "\n")


def shim_header(name: str) -> str:
    """The whole C header of the FMU ``name``'s shim: its variable table
    (:func:`shim_table`), the state machine (``fmi_states``) and its GUID."""
    machine = _load(STATES).FMI2_COSIMULATION
    return (shim_table(COMPONENTS[name]) + machine.c_header()
            + f'#define CARTPOLE_GUID "{guid(name)}"\n')


def compile_shim(out: Path, name: str) -> Path | None:
    """Compile the linux64 shim of the FMU ``name`` (its variable table, state machine and
    GUID built in); None without a C compiler."""
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if cc is None or not sys.platform.startswith("linux"):
        return None
    header = out.with_suffix(".h")
    header.write_text(shim_header(name))
    cmd = [cc, "-std=gnu11", "-O2", "-shared", "-fPIC", "-fvisibility=hidden", "-Wall", "-Wextra",
           "-Werror", "-Wno-unused-parameter", "-include", str(header), "-o", str(out),
           str(ROOT / SHIM), "-ldl", "-lpthread", "-lm"]
    subprocess.run(cmd, check=True)
    return out


def fmi3_headers() -> Path:
    """The folder of FMI 3.0's C headers as pythonfmu3 ships them."""
    import pythonfmu3

    return Path(pythonfmu3.__file__).parent / "pythonfmu-export" / "src" / "fmi"


# Written by hand in fmi3_shim.c; every other FMI 3.0 function is generated.
_FMI3_BY_HAND = ("fmi3GetVersion", "fmi3InstantiateModelExchange", "fmi3InstantiateCoSimulation",
                 "fmi3InstantiateScheduledExecution", "fmi3FreeInstance", "fmi3SetDebugLogging")


def fmi3_functions() -> list[tuple[str, str, list[tuple[str, str]]]]:
    """Every function of FMI 3.0's fmi3FunctionTypes.h: (return type, name, [(declaration,
    parameter name)])."""
    import re

    text = re.sub(r"/\*.*?\*/", "", (fmi3_headers() / "fmi3FunctionTypes.h").read_text(),
                  flags=re.S)
    out = []
    for ret, name, params in re.findall(r"typedef\s+([\w\s*]+?)\s*(fmi3\w+)TYPE\s*\(([^;]*?)\)\s*;",
                                        text, flags=re.S):
        params = [" ".join(p.split()) for p in params.split(",")]
        params = [] if params == ["void"] else params
        out.append((" ".join(ret.split()), name,
                    [(p, re.findall(r"(\w+)\s*(?:\[\s*\])?$", p)[0]) for p in params]))
    return out


def fmi3_shim_sources(folder: Path) -> None:
    """Write the FMI 3 shim's generated table (fmi3_table.h: FMI's types, the state
    machine of fmu_src/fmi3_states.py, the pointers to pythonfmu3's functions) and its
    forwarding functions (fmi3_forward.inc) into ``folder``."""
    states = _load(STATES3)
    functions = fmi3_functions()
    unknown = set(states.CALLS) - {name for _, name, _ in functions}
    if unknown:
        raise RuntimeError(f"fmu_src/fmi3_states.py names calls FMI 3.0 does not have: "
                           f"{sorted(unknown)}")
    # pythonfmu3's: every function but those the shim answers alone
    inner = [f for f in functions if f[1] not in ("fmi3GetVersion", "fmi3InstantiateModelExchange",
                                                  "fmi3InstantiateScheduledExecution")]
    table = ['#include "fmi3PlatformTypes.h"', '#include "fmi3FunctionTypes.h"',
             states.c_table()]
    table += [f"static {name}TYPE *inner_{name};" for _, name, _ in inner]
    table.append("#define CARTPOLE_FMI3_INNER(X) " + " ".join(f"X({n})" for _, n, _ in inner))
    table.append("static void *inner_for(int call) {\n    switch (call) {")
    table += [f"    case CALL_{n}: return (void *)inner_{n};" for _, n, _ in inner
              if n in states.CALLS]
    table.append("    }\n    return NULL;\n}")
    (folder / "fmi3_table.h").write_text(
        "/* Generated by build.py: do not edit. */\n" + "\n".join(table) + "\n")
    body = ["/* Generated by build.py from fmi3FunctionTypes.h: do not edit. */"]
    for ret, name, params in functions:
        if name in _FMI3_BY_HAND:
            continue
        if ret != "fmi3Status" or not params or params[0][1] != "instance":
            raise RuntimeError(f"{name}: not a call on an instance; write it in fmi3_shim.c")
        if name not in states.CALLS:
            raise RuntimeError(f"{name} is not in fmu_src/fmi3_states.py's table")
        names = [p for _, p in params]
        checks = ""
        if re.match(r"fmi3(Get|Set)[A-Z]", name) and "nValues" in names:
            checks = (f"    if (!arrays_ok(s, CALL_{name}, valueReferences, nValueReferences, "
                      f"values, nValues)) return fmi3Error;\n")
        elif name == "fmi3DoStep":
            checks = ("    if (!eventHandlingNeeded || !terminateSimulation || !earlyReturn || "
                      "!lastSuccessfulTime)\n        return refuse(s, \"fmi3DoStep: an output "
                      "pointer is NULL\");\n")
        body.append(
            f"EXPORT fmi3Status {name}({', '.join(p for p, _ in params)}) {{\n"
            f"    Shim *s = (Shim *)instance;\n    fmi3Status status;\n"
            f"    if (!begin(s, CALL_{name}, &status)) return status;\n{checks}"
            f"    return end(s, CALL_{name}, inner_{name}("
            f"{', '.join(['s->inner'] + names[1:])}));\n}}\n")
    (folder / "fmi3_forward.inc").write_text("\n".join(body))


def compile_shim3(out: Path, token: str) -> Path | None:
    """Compile the FMI 3 controller's x86_64-linux shim for the instantiation token
    ``token``; None without a C compiler."""
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if cc is None or not sys.platform.startswith("linux"):
        return None
    fmi3_shim_sources(out.parent)
    cmd = [cc, "-std=gnu11", "-O2", "-shared", "-fPIC", "-fvisibility=hidden", "-Wall", "-Wextra",
           "-Werror", "-Wno-unused-parameter", "-D_GNU_SOURCE", "-I", str(fmi3_headers()), "-I", str(out.parent),
           "-include", str(out.parent / "fmi3_table.h"), f'-DCARTPOLE_TOKEN="{token}"',
           "-o", str(out), str(ROOT / SHIM3), "-ldl", "-lpthread"]
    subprocess.run(cmd, check=True)
    return out


def python_runtime() -> str:
    """resources/python_runtime.txt: the runtime this build ran on, for hosts without Python."""
    import sysconfig

    lib = os.path.join(sysconfig.get_config_var("LIBDIR") or "",
                       sysconfig.get_config_var("INSTSONAME") or "")
    return ("# Where the FMU's linux64 binary looks for Python when its host has none\n"
            "# (after CARTPOLE_FMU_LIBPYTHON, before the python3 on PATH). See the docs'\n"
            "# how-to/fmus-in-other-tools.\n"
            f"libpython={lib if sysconfig.get_config_var('Py_ENABLE_SHARED') else ''}\n"
            f"home={sys.base_prefix}\n")


def build_fmu(name: str, dest: Path, shim: Path | None = None, fmi: int = 2) -> Path:
    """Build one FMU into ``dest`` (FMI 2.0) or ``dest/fmi3`` (``fmi=3``) and return its path.

    FMI 2.0: with ``shim`` (a compiled ``fmi2_shim.c``), that is the FMU's linux64 binary
    and pythonfmu's binary moves beside it as ``pythonfmu-export.so``. FMI 3.0 (pythonfmu3,
    the same slave module with ``fmu_support3`` as its adapter): the shim, compiled here
    for the FMU's instantiation token where there is a C compiler, is the x86_64-linux
    binary and pythonfmu3's moves beside it as ``pythonfmu3-export.so``.
    """
    if fmi == 2:
        from pythonfmu import FmuBuilder
        slave, packages = FMUS[name]
        entry, support, platform = ENTRY, SUPPORT, "linux64"
        options = dict(canGetAndSetFMUstate=True, canSerializeFMUstate=True)
    else:
        from pythonfmu3 import FmuBuilder
        slave, packages = FMUS3[name]
        entry, support, platform = ENTRY3, SUPPORT3, "x86_64-linux"
        options = dict(canGetAndSetFMUState=True, canSerializeFMUState=True)
        dest = Path(dest) / FMI3_DIR
    sources = _sources(slave, packages, fmi)
    digest = _digest(sources, entry)
    module = f"{Path(slave).stem}_{digest[:12]}"
    with tempfile.TemporaryDirectory(prefix="cartpole_build_") as tmp:
        stage = Path(tmp)
        script = stage / f"{module}.py"
        lib = stage / f"{module}_lib"
        lib.mkdir()
        script.write_text(entry.format(name=name, lib=lib.name, cls=name))
        shutil.copy2(ROOT / slave, lib / "slave.py")
        guid_ = guid(name, fmi)
        (lib / "__init__.py").write_text(f'"""Bundled project code of {name}."""\n'
                                         f'GUID = "{guid_}"\n'
                                         f'VERSION = "{project_version()}"\n'
                                         f'ABOUT = {about(sources)!r}\n')
        runtime = stage / "python_runtime.txt"
        runtime.write_text(python_runtime())
        shutil.copy2(ROOT / support, lib / "fmu_support.py")
        shutil.copy2(ROOT / CORE, lib / "fmu_core.py")
        shutil.copy2(ROOT / METADATA, lib / "fmu_metadata.py")
        shutil.copy2(ROOT / STATES, lib / "fmi_states.py")
        shutil.copy2(ROOT / STATES3, lib / "fmi3_states.py")
        for pkg in packages:
            shutil.copytree(ROOT / pkg, lib / pkg,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        if fmi == 3:
            (stage / "shim").mkdir()
            shim = compile_shim3(stage / "shim" / f"{name}.so", guid_)
            if shim is None:
                print(f"warning: no C compiler: the FMI 3 {name} keeps pythonfmu3's own binary "
                      "and loads only in hosts that already run Python")
        dest.mkdir(parents=True, exist_ok=True)
        out = dest / f"{name}.fmu"
        staged = stage / "out" / f"{name}.fmu"
        try:
            # pythonfmu3 takes a folder and names the file after the model identifier
            FmuBuilder.build_FMU(script, dest=staged if fmi == 2 else staged.parent,
                                 project_files=[lib, runtime], **options)
        finally:
            for mod in [m for m in sys.modules if m == module or m.startswith(module + "_lib")]:
                del sys.modules[mod]
            if str(stage) in sys.path:
                sys.path.remove(str(stage))
        replace = documentation(name, staged, fmi)
        if shim is not None:
            binary = f"binaries/{platform}/{name}.so"
            exporter = "pythonfmu-export.so" if fmi == 2 else "pythonfmu3-export.so"
            with zipfile.ZipFile(staged) as z:
                replace[f"binaries/{platform}/{exporter}"] = z.read(binary)
            replace[binary] = shim.read_bytes()
        _reproducible_zip(staged, replace)
        unchanged = out.exists() and out.read_bytes() == staged.read_bytes()
        if not unchanged:
            shutil.copyfile(staged, out)
    print(f"{'unchanged' if unchanged else 'built'}: {_shown(out)} (FMI {fmi}.0, guid {guid_}, "
          f"{out.stat().st_size} bytes)")
    return out


def documentation(name: str, fmu: Path, fmi: int = 2) -> dict[str, bytes]:
    """``documentation/`` of the FMU ``name`` built at ``fmu``, from plant/interface.py.

    ``index.html`` (the version, the variables, units, parameter rule, what is
    refused, the win64 note, the licences; for FMI 3.0 the state machine of
    fmu_src/fmi3_states.py instead of the FMI 2 refusals and notes),
    ``externalDependencies.txt`` (the Python runtime it needs) and ``licenses/`` (the text
    of each licence of what it bundles).
    The model's name, description, version and GUID are read from the FMU's own
    modelDescription, so the page says what the FMU says.
    """
    import xml.etree.ElementTree as ET

    metadata, interface = _load(METADATA), _interface()
    with zipfile.ZipFile(fmu) as z:
        md = ET.fromstring(z.read("modelDescription.xml"))
    variables = interface.FMUS[COMPONENTS[name]]
    from importlib.metadata import version

    about = {k: md.get(k) for k in ("copyright", "license", "generationTool",
                                    "generationDateAndTime")}
    page = metadata.documentation_html(
        md.get("modelName"), md.get("description"), md.get("version"),
        md.get("guid") or md.get("instantiationToken"), variables, interface.UNITS,
        about={**about, "pythonfmu": version("pythonfmu")},
        states=None if fmi == 2 else _load(STATES3))
    deps = metadata.EXTERNAL_DEPENDENCIES if fmi == 2 else metadata.EXTERNAL_DEPENDENCIES_FMI3
    return {"documentation/index.html": page.encode(),
            "documentation/externalDependencies.txt": deps.encode(),
            **licenses("pythonfmu" if fmi == 2 else "pythonfmu3")}


# SSP: the closed loop of both FMUs (SSP 1.0).
SSD_NS = "http://ssp-standard.org/SSP1/SystemStructureDescription"
SSC_NS = "http://ssp-standard.org/SSP1/SystemStructureCommon"
SSV_NS = "http://ssp-standard.org/SSP1/SystemStructureParameterValues"
SSP_DEFAULTS = {"controller": "astdtsmc", "plant": "nominal"}
# OMSimulator's vendor annotation (what its own SSP export writes): SSP 1.0 cannot say whether a
# system is weakly (co-simulation) or strongly connected, and OMSimulator refuses a system that
# does not say (its issues 872, 1318). Its reader matches the prefixes literally: keep "oms:".
OMS_NS = "https://raw.githubusercontent.com/OpenModelica/OMSimulator/master/schema/oms.xsd"
OMS_ANNOTATION = "org.openmodelica"


def _ssv(name: str, values: dict, units: dict) -> bytes:
    """A parameter set: Integer values stay Integer, the rest are Real with their unit."""
    import xml.etree.ElementTree as ET

    ET.register_namespace("ssv", SSV_NS)
    ET.register_namespace("ssc", SSC_NS)
    root = ET.Element(f"{{{SSV_NS}}}ParameterSet", version="1.0", name=name)
    params = ET.SubElement(root, f"{{{SSV_NS}}}Parameters")
    for key, value in values.items():
        p = ET.SubElement(params, f"{{{SSV_NS}}}Parameter", name=key)
        if isinstance(value, int):
            ET.SubElement(p, f"{{{SSV_NS}}}Integer", value=str(value))
        else:
            attrib = {"value": repr(float(value))}
            if units.get(key):
                attrib["unit"] = units[key]
            ET.SubElement(p, f"{{{SSV_NS}}}Real", attrib)
    return ET.tostring(root, xml_declaration=True, encoding="UTF-8")


@contextlib.contextmanager
def _importable(folder: Path):
    """``folder`` first on ``sys.path`` while the block runs, and taken off after it."""
    sys.path.insert(0, str(folder))
    try:
        yield
    finally:
        sys.path.remove(str(folder))


def parameter_sets() -> dict[str, dict[str, dict]]:
    """Per component, per name: the start values of that parameter set.

    The controller's sets choose ``method`` with ``gains = 1`` (the FMU applies
    that method's Table 1 preset), so switching the method over a bound set
    never mixes two methods' gains; the plant's choose a named ``scenario``
    (which fixes the initial state and perturbations) with the physical
    parameters. Only the bundled packages are read (``controller``, ``plant``).
    """
    import inspect

    with _importable(ROOT):
        import controller
        import plant

    def controller_set(method):
        values = controller.fmu_parameters(controller.preset(method))
        return {**{k: v for k, v in values.items() if k not in controller.PRESET_GAINS},
                "gains": 1}

    substeps = inspect.signature(plant.CartPole).parameters["substeps"].default
    physical = dataclasses.asdict(plant.CartPoleParams())
    return {"controller": {m: controller_set(m) for m in controller.METHODS},
            "plant": {sc: {"scenario": plant.interface.code("plant", "scenario", sc),
                           "substeps": substeps, **physical}
                      for sc in plant.SCENARIOS}}


def _connectors(element, variables) -> None:
    """The component's inputs and outputs as SSD connectors, typed and with their units."""
    import xml.etree.ElementTree as ET

    conns = ET.SubElement(element, f"{{{SSD_NS}}}Connectors")
    for v in variables:
        if v.causality in ("input", "output"):
            c = ET.SubElement(conns, f"{{{SSD_NS}}}Connector", name=v.name, kind=v.causality)
            ET.SubElement(c, f"{{{SSC_NS}}}{v.type}", {"unit": v.unit} if v.unit else {})


def build_ssp(fmus: dict[str, Path], dest: Path) -> Path:
    """Write ``CartPole.ssp``: both FMUs, their connections, a parameter set per method/scenario.

    The connectors and connections are those of ``plant.interface``.
    ``SystemStructure.ssd`` binds ``resources/astdtsmc.ssv`` to the controller and
    ``resources/nominal.ssv`` to the plant; the other sets lie beside them.
    """
    import xml.etree.ElementTree as ET

    interface = _interface()
    ET.register_namespace("ssd", SSD_NS)
    ET.register_namespace("ssc", SSC_NS)
    components = {COMPONENTS[name]: path for name, path in fmus.items() if name in COMPONENTS}
    root = ET.Element(f"{{{SSD_NS}}}SystemStructureDescription", version="1.0", name="CartPole")
    system = ET.SubElement(root, f"{{{SSD_NS}}}System", name="CartPole",
                           description="Sliding-mode controller FMU and cart-pole plant FMU "
                                       "in closed loop")
    elements = ET.SubElement(system, f"{{{SSD_NS}}}Elements")
    for comp, fmu in components.items():
        el = ET.SubElement(elements, f"{{{SSD_NS}}}Component", name=comp,
                           source=f"resources/{fmu.name}", type="application/x-fmu-sharedlibrary")
        _connectors(el, interface.FMUS[comp])
        bindings = ET.SubElement(el, f"{{{SSD_NS}}}ParameterBindings")
        ET.SubElement(bindings, f"{{{SSD_NS}}}ParameterBinding",
                      source=f"resources/{SSP_DEFAULTS[comp]}.ssv")
    connections = ET.SubElement(system, f"{{{SSD_NS}}}Connections")
    for a, ac, b, bc in interface.connections():
        ET.SubElement(connections, f"{{{SSD_NS}}}Connection", startElement=a, startConnector=ac,
                      endElement=b, endConnector=bc)
    _oms_annotation(system, interface.variable("controller", "Ts").start)
    units = ET.SubElement(root, f"{{{SSD_NS}}}Units")
    for name in sorted({v.unit for comp in components for v in interface.FMUS[comp]
                        if v.unit and v.causality in ("input", "output")}):
        u = ET.SubElement(units, f"{{{SSC_NS}}}Unit", name=name)
        ET.SubElement(u, f"{{{SSC_NS}}}BaseUnit",
                      {k: str(e) for k, e in interface.UNITS[name].items()})
    ET.SubElement(root, f"{{{SSD_NS}}}DefaultExperiment", startTime="0.0", stopTime="10.0")

    out = Path(dest) / "CartPole.ssp"
    entries = {"SystemStructure.ssd": ET.tostring(root, xml_declaration=True, encoding="UTF-8")}
    for comp, fmu in components.items():
        entries[f"resources/{fmu.name}"] = fmu.read_bytes()
    for comp, sets in parameter_sets().items():
        for name, values in sets.items():
            entries[f"resources/{name}.ssv"] = _ssv(
                name, values, {v.name: v.unit for v in interface.FMUS[comp]})
    staged = out.with_suffix(".ssp.tmp")
    with zipfile.ZipFile(staged, "w") as z:
        for name, data in entries.items():
            z.writestr(name, data)
    _reproducible_zip(staged)
    unchanged = out.exists() and out.read_bytes() == staged.read_bytes()
    staged.replace(out)
    print(f"{'unchanged' if unchanged else 'built'}: {_shown(out)} ({out.stat().st_size} bytes)")
    return out


def build_ssp3(dest: Path) -> Path | None:
    """The FMI 3.0 pair's SSP, ``dest/fmi3/CartPole.ssp``: the FMI 3.0 controller
    (``dest/fmi3/CartPoleController.fmu``) and the native FMI 3.0 plant
    (``dest/CartPolePlantNative3.fmu``), with the same connections and parameter sets as the
    FMI 2.0 pair's; None (and a warning) when either is not built."""
    fmus = {"CartPoleController": Path(dest) / FMI3_DIR / "CartPoleController.fmu",
            "CartPolePlant": Path(dest) / _load(NATIVE).FMI3_NAME}
    missing = [str(p) for p in fmus.values() if not p.is_file()]
    if missing:
        print(f"warning: no FMI 3.0 SSP: {', '.join(missing)} not built")
        return None
    return build_ssp(fmus, Path(dest) / FMI3_DIR)


def _oms_annotation(system, step: float) -> None:
    """OMSimulator's annotation of a weakly connected system (co-simulation master ``oms-ma``,
    fixed ``step``), last in the System as the SSD schema wants its Annotations."""
    import xml.etree.ElementTree as ET

    ET.register_namespace("oms", OMS_NS)
    annotations = ET.SubElement(system, f"{{{SSD_NS}}}Annotations")
    annotation = ET.SubElement(annotations, f"{{{SSC_NS}}}Annotation", type=OMS_ANNOTATION)
    info = ET.SubElement(ET.SubElement(annotation, f"{{{OMS_NS}}}Annotations"),
                         f"{{{OMS_NS}}}SimulationInformation")
    # relativeTolerance: OMSimulator's default, which its own export writes beside the step.
    ET.SubElement(info, f"{{{OMS_NS}}}FixedStepMaster", description="oms-ma",
                  stepSize=repr(float(step)), relativeTolerance="0.0001")


def _interface():
    """plant/interface.py, loaded by its path: it imports nothing, and nothing enters sys.path."""
    return _load(INTERFACE)


def _load(path: str):
    """A module of the repo loaded by its path, outside sys.path and sys.modules."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("_cartpole_" + Path(path).stem, ROOT / path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module




def _shown(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def _native_sources() -> list[Path]:
    native = _load(NATIVE)
    return [ROOT / native.SOURCE, ROOT / STEP_IO, ROOT / FMI2_TYPES, ROOT / NATIVE,
            *sorted((ROOT / "plant").glob("*.py"))]


def compile_native(out: Path, header: Path, platform: str) -> Path | None:
    """Compile the native plant for ``platform`` ('linux', 'windows'); None without its
    compiler (the system C compiler; mingw-w64's for the win64 DLL)."""
    native = _load(NATIVE)
    cc, flags, _, libs = native.platforms()[platform]
    if platform == "linux":
        cc = os.environ.get("CC", cc)
        if not sys.platform.startswith("linux"):
            return None
    cc = shutil.which(cc) or (shutil.which("gcc") if platform == "linux" else None)
    if cc is None:
        return None
    cmd = [cc, *native.CFLAGS, *flags, "-include", str(header), "-o", str(out),
           str(ROOT / native.SOURCE), *libs]
    subprocess.run(cmd, check=True)
    return out


def build_native(dest: Path) -> dict[str, Path]:
    """Build the native plant FMUs (FMI 2.0 and FMI 3.0, each co-simulation and model
    exchange) into ``dest``: one C source, compiled for linux64 and, where mingw-w64 is
    installed, win64. Returns ``{file name: path}``; none without a C compiler."""
    native, interface = _load(NATIVE), _interface()
    with _importable(ROOT):
        import plant
    digest = _digest(_native_sources())
    guid = "{%s-%s-%s-%s-%s}" % (digest[:8], digest[8:12], digest[12:16], digest[16:20],
                                 digest[20:32])
    out = {}
    with tempfile.TemporaryDirectory(prefix="cartpole_native_") as tmp:
        header = Path(tmp) / "cartpole_plant_model.h"
        header.write_text(native.header(interface, plant, guid))
        binaries = {}
        for platform, (_, _, suffix, _) in native.platforms().items():
            built = compile_native(Path(tmp) / f"{platform}{suffix}", header, platform)
            if built is not None:
                binaries[platform] = built.read_bytes()
        if "linux" not in binaries:
            print("warning: no C compiler: the native plant FMUs are not built")
            return out
        if "windows" not in binaries:
            print("warning: no x86_64-w64-mingw32-gcc: the native plant FMUs have no win64 "
                  "binary (apt-get install gcc-mingw-w64-x86-64)")
        for fmi, name in ((2, native.FMI2_NAME), (3, native.FMI3_NAME)):
            path = Path(dest) / name
            staged = Path(tmp) / name
            entries = {"modelDescription.xml": native.model_description(
                interface, fmi, guid, project_version())}
            entries.update({native.binary_path(fmi, p): b for p, b in binaries.items()})
            with zipfile.ZipFile(staged, "w") as z:
                for entry, data in entries.items():
                    z.writestr(entry, data)
            _reproducible_zip(staged)
            unchanged = path.exists() and path.read_bytes() == staged.read_bytes()
            if not unchanged:
                shutil.copyfile(staged, path)
            print(f"{'unchanged' if unchanged else 'built'}: {_shown(path)} (FMI {fmi}.0 CS+ME, "
                  f"{', '.join(sorted(binaries))}, guid {guid}, {path.stat().st_size} bytes)")
            out[name] = path
    return out


def build(dest: Path = ROOT / "dist") -> dict[str, Path]:
    """Build every FMU and the SSP into ``dest``; returns name -> path."""
    with tempfile.TemporaryDirectory(prefix="cartpole_shim_") as tmp:
        shims = {name: compile_shim(Path(tmp) / f"{name}.so", name) for name in FMUS}
        if None in shims.values():
            print("warning: no C compiler: the FMUs keep pythonfmu's own binary and load only "
                  "in hosts that already run Python (or with LD_PRELOAD of libpython)")
        out = {name: build_fmu(name, Path(dest), shims[name]) for name in FMUS}
    out["CartPole.ssp"] = build_ssp(out, Path(dest))
    out.update(build_native(Path(dest)))
    for name in FMUS3:
        out[f"{FMI3_DIR}/{name}"] = build_fmu(name, Path(dest), fmi=3)
    ssp3 = build_ssp3(Path(dest))
    if ssp3 is not None:
        out[f"{FMI3_DIR}/CartPole.ssp"] = ssp3
    return out



def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dest", default=str(ROOT / "dist"), help="output folder (default dist/)")
    args = parser.parse_args(argv)
    build(Path(args.dest))
    return 0


if __name__ == "__main__":
    sys.exit(main())
