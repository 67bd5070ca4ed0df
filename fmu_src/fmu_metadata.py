"""What each FMU says about itself: the modelDescription's metadata and ``documentation/``.

Bundled into each FMU beside ``fmu_support`` (which calls :func:`complete` when
pythonfmu writes the modelDescription), and loaded by path by ``build.py``,
which writes :func:`documentation_html` into the FMU as
``documentation/index.html``. Imports only the standard library: everything
about the variables comes from the ``plant.interface`` variables handed in.

The prose facts (:data:`PARAMETER_RULE`, :data:`REFUSALS`, :data:`WIN64_NOTE`)
are defined here once; the docs' FMU page (docs/reference/fmus.md) is generated from them at
every build of the site (docs_hooks.py).
"""
from __future__ import annotations

import html
import re
from xml.etree.ElementTree import SubElement

__all__ = ["BUNDLED", "EXTERNAL_DEPENDENCIES", "EXTERNAL_DEPENDENCIES_FMI3", "PARAMETER_RULE",
           "REFUSALS", "WIN64_NOTE", "complete", "fmi3_model_description", "documentation_html",
           "license_expression", "refusals_markdown", "range_text", "shared_layout"]

# The parameter rule (docs/reference/fmus.md's "Parameter rule" is generated from it).
PARAMETER_RULE = (
    "Every parameter takes every value its declared range allows, 0 included where the range "
    "holds it, and every start value is a real default.",
    "FMI's `min` and `max` are inclusive, so a bound \"> 0\" is declared as the smallest normal "
    "double (2.2250738585072014e-308) and \"< 1\" as 0.9999999999999999: each declared bound is "
    "accepted and the next double beyond it refused",
    "The controller's `gains` chooses where the Table 1 gains (`lambda1`, `lambda2`, `gamma1`, "
    "`gamma2`, `K`, `phi1`, `phi2`, `kappa1`, `L1`, `L2`, `Gamma`) and LQR's scales "
    "(`q_theta`, `q_omega`, `q_x`, `q_v`, `r_u`) come from: `1` (paper, the default) runs the "
    "preset of `method`",
    "`0` (custom) runs the gain parameters as given (their start values are ASTDTSMC's preset).",
    "The plant's `scenario` chooses the initial state and perturbations (`theta0` ... "
    "`df2_amp`): `0` none, `1` nominal (the default), `2` robust fix all ten; `3` (custom) runs "
    "them as given (their start values are the nominal scenario's).",
    "Nothing is replaced silently: with `gains = 1` a gain the host set to a value other than the "
    "preset's, or with a named scenario a scenario parameter set to another value, makes "
    "`fmi2ExitInitializationMode` return `fmi2Error` with a message naming the value, the "
    "preset's value and the switch to flip.",
    "After initialization every parameter reads back the value that runs (`fmi2GetReal` of `K` "
    "with `method = 2`, `gains = 1` gives 64)",
    "a fixed parameter set after initialization, which the standard forbids, is refused with "
    "`fmi2Error` (the value that runs stays, and reads back).",
)

# What the FMUs refuse: (what, status, where, what the logged message says).
REFUSALS = (
    ("a call the FMI 2.0 co-simulation state machine does not allow in the instance's state "
     "(e.g. `fmi2ExitInitializationMode` before `fmi2EnterInitializationMode`; after "
     "`fmi2Terminate` anything but `fmi2Reset`, `fmi2FreeInstance`, the getters and the FMU "
     "state functions, a second `fmi2Terminate` too)", "`fmi2Error`, the instance stays in "
     "its state", "every call with an instance",
     "`CALL is not allowed in state STATE: FMI 2.0 co-simulation allows it only in STATES; "
     "the instance stays in STATE`"),
    ("a GUID other than the modelDescription's (or none), an `fmuType` other than "
     "co-simulation", "`NULL`, no instance", "`fmi2Instantiate`",
     "`fmi2Instantiate: GUID \"...\" is not this FMU's: its modelDescription.xml says ...`"),
    ("a `currentCommunicationPoint` that is not where the last step ended (or the start "
     "time), beyond a relative 1e-9 and never beyond half the step", "`fmi2Error`, nothing "
     "computed, the instance stays in `stepComplete`", "`fmi2DoStep`",
     "`fmi2DoStep(t=..., h=...) is not allowed: currentCommunicationPoint must be T, where "
     "the last step ended`"),
    ("a start time that is not finite, a stop time that is not finite or before it, a "
     "tolerance that is not finite and > 0", "`fmi2Error`, nothing changed",
     "`fmi2SetupExperiment`", "the three values and the rule"),
    ("parameter out of range", "`fmi2Error`, the instance in state `error`",
     "`fmi2ExitInitializationMode`; every later `fmi2DoStep` is refused (state `error`) "
     "until `fmi2Reset`", "`parameter NAME=VALUE is not allowed: ...` with the allowed range"),
    ("a preset's parameter set to another value (`gains = 1`, a named scenario)",
     "`fmi2Error`, the instance in state `error`",
     "`fmi2ExitInitializationMode`; every later `fmi2DoStep` is refused (state `error`)",
     "the value, the preset's value and the switch to flip"),
    ("non-finite measurement, pole horizontal, a measurement the law cannot compute a finite "
     "force from", "`fmi2Discard`, `u = 0`, `fault = true`; the slave in `stepFailed` "
     "(latched until `fmi2Reset` or `fmi2SetFMUstate`)", "`fmi2DoStep` of the controller",
     "the time, the measurement and why; `u set to 0`"),
    ("non-finite force", "`fmi2Discard`, state kept; the slave in `stepFailed` (step on after "
     "`fmi2SetFMUstate` or `fmi2Reset`)", "`fmi2DoStep` of the plant",
     "`input u=VALUE is not allowed: the force must be a finite number`"),
    ("a step or a finite force whose integration leaves the finite numbers (e.g. `h = 1e300`, "
     "`u = 1e300`)", "`fmi2Discard`, state kept; the slave in `stepFailed`",
     "`fmi2DoStep` of the plant", "`fmi2DoStep(t=..., h=...) with u=...: the state would "
     "leave the finite numbers` with the state, the substeps and what is allowed"),
    ("a time or step that is not finite, `h <= 0` (plant) or `h < 0` (controller); more than "
     "1 000 000 samples in one controller `doStep`", "`fmi2Error`, nothing computed",
     "`fmi2DoStep`", "`doStep(t=..., h=...) is not allowed: ...` with the rule"),
    ("a state that is not this FMU's (garbage bytes, another FMU's, unknown or mistyped fields), "
     "or holds a value this FMU could not hold: an output that is not finite (`u`, `S1`, `S2`, "
     "`z`, `beta_hat`, `w`, the plant's `theta`, `omega`, `x`, `v`), an internal value that is "
     "not a finite number (the law's state, the plant's time and states), an FMI state no "
     "state is taken in, a start or next time that is not finite",
     "`fmi2Error`, the instance keeps its state", "`fmi2SetFMUstate`",
     "`fmi2SetFMUstate: the state's NAME=VALUE is not allowed: ...; the instance keeps its "
     "state`"),
    ("a state pointer this instance did not hand out, or freed already (another instance's, a "
     "copy of a freed one, any other address)", "`fmi2Error`, nothing touched",
     "every state function; freeing `NULL` is ignored, as the standard says",
     "the call and the pointer"),
    ("a buffer smaller than `fmi2SerializedFMUstateSize`, a `NULL` pointer, or more than 16 MiB "
     "to deserialize", "`fmi2Error`",
     "`fmi2SerializeFMUstate`, `fmi2DeSerializeFMUstate`, `fmi2GetFMUstate`",
     "the call and the size or pointer"),
    ("`NULL` value references or values with `n > 0`", "`fmi2Error`, nothing read or written",
     "`fmi2Get*`, `fmi2Set*`", "the call, `n` and both pointers"),
    ("an unknown value reference, or one of another type than the call's", "`fmi2Error`, "
     "nothing read or written", "`fmi2Get*`, `fmi2Set*`",
     "`CALL: value reference N is unknown: this FMU's are 0 to M` or `CALL: NAME (value "
     "reference N) is a TYPE variable: use fmi2GetTYPE`"),
    ("a set of an output, a calculated or an independent variable", "`fmi2Error`, the "
     "variable as it was", "`fmi2Set*`", "`CALL: NAME (value reference N) is an output: a host "
     "may set only inputs and parameters (FMI 2.0)`"),
    ("a set of a fixed parameter after `fmi2ExitInitializationMode`", "`fmi2Error`, the value "
     "that runs stays (it reads back, and a later `fmi2SetFMUstate` keeps it)", "`fmi2Set*`",
     "`CALL: NAME (value reference N) is a fixed parameter: a host may set it only before "
     "fmi2ExitInitializationMode`, the instance's phase, and `fmi2Reset` to choose another"),
    ("any call after the host's Python has been finalized (a host exiting without freeing its "
     "instances)", "`fmi2Error` (`fmi2FreeInstance`: nothing; `fmi2Instantiate`: `NULL`), no "
     "message", "every call", "none: the host's logger may be gone with Python"),
    ("any other failure inside a slave (none is known: the last resort)",
     "`fmi2Error`, the instance in state `error`", "the call it happened in",
     "`CALL(VALUES) failed inside the FMU: TEXT; the instance is now in state error: ...`, "
     "never the exception's class"),
)

# The linux64 binary's one export beyond FMI 2.0 (the shim's cartpole_doStepIO).
STEP_IO_NOTE = (
    "Beyond FMI 2.0, the `linux64` binary exports `cartpole_doStepIO(c, in_vr, nin, in, t, h, "
    "noSetPrior, out_vr, nout, out)`: `fmi2SetReal(c, in_vr, nin, in)`, "
    "`fmi2DoStep(c, t, h, noSetPrior)` and `fmi2GetReal(c, out_vr, nout, out)` in one call, "
    "each with its own checks, status and messages. It stops at the first status above "
    "`fmi2Warning` and returns that status plus 8 times the place of its call (0 "
    "`fmi2SetReal`, 1 `fmi2DoStep`, 2 `fmi2GetReal`), else the highest status of the three. "
    "The project's master uses it to make one foreign call per FMU and step instead of three; "
    "every other host uses the standard calls, which are unchanged.")

# What the win64 binary lacks: it is pythonfmu 0.7.0's own, without the linux64 shim.
WIN64_NOTE = (
    "The `win64` binary is pythonfmu 0.7.0's own, untested here, without the linux64 shim "
    "(`fmu_src/shim/fmi2_shim.c`) and so without its properties:",
    "no Python search: the FMU loads only in a host that already runs Python;",
    "errors as pythonfmu reports them: a refused call returns `fmi2OK` (an error logged) or "
    "`fmi2Discard` (a refused `fmi2DoStep`) instead of `fmi2Error`, and an exception inside "
    "pythonfmu (e.g. an unknown value reference) `fmi2Fatal`; the state machine checked only "
    "by the slave, for the calls that reach Python (not `fmi2SetDebugLogging`, `fmi2Reset`, "
    "the status and FMU state functions but `fmi2GetFMUstate` and `fmi2SetFMUstate`); no "
    "check of the GUID; a set of an output or of a fixed parameter after initialization is "
    "taken;",
    "no shared memory: every get and set of an input or output enters Python (the results "
    "are the same, bit for bit);",
    "no `cartpole_doStepIO`: the project's master steps it with the three standard calls "
    "(the same results, bit for bit);",
    "no check that Python is still alive: a host that exits without freeing its instances "
    "may crash in its exit handlers;",
    "no check of state pointers: a pointer it did not hand out, or one freed already, reaches "
    "pythonfmu, which frees it as a Python object (the host may crash); states the host never "
    "frees are not freed with the instance; no `NULL` or size checks of state buffers;",
    "no `NULL` checks of value-reference and value arrays;",
    "no exit handler: pythonfmu's exit-time use-after-free (`finalizePythonInterpreter`) may "
    "abort the host after its work is done;",
    "errors and warnings reach the host only with logging on (and their category enabled by "
    "`fmi2SetDebugLogging`), as every other message: with `loggingOn = false` a refusal says "
    "nothing.",
)

# What each FMU bundles and under which licence: (what, where in the FMU, SPDX identifier,
# its text under documentation/licenses/). build.py writes each text there, and
# :func:`license_expression` is the modelDescription's ``license``.
BUNDLED = (
    ("cartpole-smc: the slave, its support code, the bundled project packages and the "
     "linux64 shim", "resources/, binaries/linux64/MODEL.so", "BSD-3-Clause",
     "cartpole-smc.txt"),
    ("pythonfmu PYTHONFMU_VERSION: its Python package and its binaries",
     "resources/pythonfmu/, binaries/linux64/pythonfmu-export.so, binaries/win64/MODEL.dll",
     "MIT", "pythonfmu.txt"),
    ("cppfmu (SINTEF Ocean), compiled into pythonfmu's binaries; its source is in pythonfmu's "
     "(https://github.com/NTNU-IHB/PythonFMU, pythonfmu/pythonfmu-export)",
     "binaries/linux64/pythonfmu-export.so, binaries/win64/MODEL.dll", "MPL-2.0",
     "MPL-2.0.txt"),
    ("the FMI 2.0 C headers (Modelica Association), compiled into pythonfmu's binaries",
     "binaries/linux64/pythonfmu-export.so, binaries/win64/MODEL.dll", "BSD-2-Clause",
     "BSD-2-Clause-FMI.txt"),
)


def license_expression() -> str:
    """The modelDescription's ``license``: every licence of :data:`BUNDLED`, in SPDX terms."""
    ids = list(dict.fromkeys(row[2] for row in BUNDLED))
    return " AND ".join(ids) + " (texts in documentation/licenses/)"


# documentation/externalDependencies.txt (FMI 2.0.3: an FMU that needs more than its binary
# says so there).
EXTERNAL_DEPENDENCIES = (
    "This FMU runs Python code (pythonfmu 0.7.0). It needs a CPython 3 runtime built with a "
    "shared libpython (tested: CPython 3.11); no Python packages: the FMU bundles its own code "
    "and pythonfmu's and uses only the standard library.\n"
    "linux64: the binary uses the Python already in the host process, else "
    "CARTPOLE_FMU_LIBPYTHON (with CARTPOLE_FMU_PYTHONHOME), else "
    "resources/python_runtime.txt (the runtime the FMU was built with), else the python3 on "
    "PATH.\n"
    "win64: pythonfmu's own binary, which loads only in a host that already runs Python.\n")


def complete(root, variables, units: dict, guid: str | None = None,
             version: str | None = None, about: dict | None = None) -> None:
    """Finish pythonfmu's modelDescription ``root`` in place.

    Sets the GUID and the FMU's ``version``, the ``about`` attributes
    (``copyright``, ``license``, ``generationTool``, ``generationDateAndTime``;
    build.py derives the time from the sources, so that builds are
    reproducible), adds the UnitDefinitions of every unit used, and writes
    the ModelStructure: outputs with no direct feedthrough (they change only
    in ``doStep``) and one InitialUnknown per output whose ``dependencies``
    are the parameters of its :attr:`Variable.depends`, each ``dependent``.

    Parameters
    ----------
    root : xml.etree.ElementTree.Element
        ``fmiModelDescription`` as pythonfmu wrote it.
    variables : sequence of plant.interface.Variable
        The FMU's variables, by name.
    units : dict
        ``{unit name: {base unit: exponent}}`` (``plant.interface.UNITS``).
    guid, version : str or None
        Written when given (build.py records both in the bundled package).
    about : dict or None
        modelDescription attributes written as given; without one, the generation
        time pythonfmu wrote is dropped (it would differ at every build).
    """
    if guid:
        root.set("guid", guid)
    if version:
        root.set("version", version)
    root.attrib.pop("generationDateAndTime", None)
    for key, value in (about or {}).items():
        root.set(key, value)
    scalars = root.find("ModelVariables").findall("ScalarVariable")
    index = {sv.get("name"): str(i) for i, sv in enumerate(scalars, start=1)}
    used = sorted({node.get("unit") for sv in scalars for node in sv
                   if node.get("unit") is not None})
    defs = SubElement(root, "UnitDefinitions")
    for name in used:
        unit = SubElement(defs, "Unit", name=name)
        SubElement(unit, "BaseUnit", {k: str(e) for k, e in units[name].items()})
    # FMI 2 orders UnitDefinitions right after CoSimulation.
    root.remove(defs)
    root.insert(list(root).index(root.find("CoSimulation")) + 1, defs)
    depends = {v.name: v.depends for v in variables}
    structure = root.find("ModelStructure")
    outputs = structure.find("Outputs")
    if outputs is None:
        return
    init = SubElement(structure, "InitialUnknowns")
    names = {i: name for name, i in index.items()}
    for unknown in outputs:
        unknown.set("dependencies", "")
        deps = sorted((index[d] for d in depends[names[unknown.get("index")]]), key=int)
        attrib = {"index": unknown.get("index"), "dependencies": " ".join(deps)}
        if deps:
            attrib["dependenciesKind"] = " ".join("dependent" for _ in deps)
        SubElement(init, "Unknown", attrib)


# The FMI 3 FMU's documentation/externalDependencies.txt.
EXTERNAL_DEPENDENCIES_FMI3 = (
    "This FMU runs Python code (pythonfmu3 0.3.4). It needs a CPython 3 runtime built with a "
    "shared libpython (tested: CPython 3.11); no Python packages: the FMU bundles its own code "
    "and pythonfmu3's and uses only the standard library.\n"
    "x86_64-linux: the binary uses the Python already in the host process, else "
    "CARTPOLE_FMU_LIBPYTHON (with CARTPOLE_FMU_PYTHONHOME), else "
    "resources/python_runtime.txt (the runtime the FMU was built with), else the python3 on "
    "PATH.\n"
    "x86_64-windows: pythonfmu3's own binary, untested, which loads only in a host that "
    "already runs Python.\n")

# The FMI 3 FMU's independent variable (FMI 3.0 wants exactly one), after the others:
# (name, unit, description).
FMI3_TIME = ("time", "s", "the communication point the last fmi3DoStep reached")

# FMI 2 types -> FMI 3 element names.
FMI3_TYPES = {"Real": "Float64", "Integer": "Int32", "Boolean": "Boolean"}


def _number(value) -> str:
    """A start or bound as the modelDescriptions write it: the shortest exact form of a
    double (9.8, not 9.800000000000001), an integer as it is."""
    return str(value) if isinstance(value, int) and not isinstance(value, bool) \
        else repr(float(value))


def _fmi3_attributes(v, vr: int) -> dict:
    """An FMI 3.0 variable's attributes: those of its FMI 2 ScalarVariable and its type's."""
    a = {"name": v.name, "valueReference": str(vr), "causality": v.causality,
         "variability": v.variability}
    if v.description:
        a["description"] = v.description
    if v.type == "Real" and v.unit:
        a["unit"] = v.unit
    if v.type != "Boolean":
        if v.min is not None:
            a["min"] = _number(v.min)
        if v.max is not None:
            a["max"] = _number(v.max)
    if v.causality in ("parameter", "input") and v.start is not None:
        a["start"] = ("true" if v.start else "false") if v.type == "Boolean" \
            else _number(float(v.start) if v.type == "Real" else v.start)
    return a


def fmi3_model_description(variables, units: dict, model_name: str, description: str,
                           author: str, token: str, version: str | None = None,
                           experiment=None, log_categories=None):
    """The FMI 3.0 co-simulation modelDescription of ``variables``, as an Element.

    The same facts as the FMI 2 one (:func:`complete` finishes pythonfmu's): every
    variable with its causality, variability, unit, range, start and description,
    value references from 0 in the order of ``variables``, the UnitDefinitions of the
    units used, the DefaultExperiment, and a ModelStructure whose outputs have no
    direct feedthrough (``dependencies=""``: they change only in ``fmi3DoStep``) and
    whose InitialUnknowns depend on the parameters of :attr:`Variable.depends`.

    Parameters
    ----------
    variables : sequence of plant.interface.Variable
    units : dict
        ``{unit name: {base unit: exponent}}`` (``plant.interface.UNITS``).
    model_name, description, author : str
    token : str
        The ``instantiationToken`` (build.py's GUID).
    version : str or None
    experiment : (start, stop, step) or None
    log_categories : dict or None
        ``{name: description}``.
    """
    from xml.etree.ElementTree import Element

    attrib = {"fmiVersion": "3.0", "modelName": model_name, "instantiationToken": token,
              "description": description, "author": author,
              "generationTool": "cartpole-smc build.py (pythonfmu3 0.3.4)",
              "variableNamingConvention": "flat"}
    if version:
        attrib["version"] = version
    root = Element("fmiModelDescription", {k: v for k, v in attrib.items() if v is not None})
    SubElement(root, "CoSimulation", modelIdentifier=model_name, needsExecutionTool="true",
               canBeInstantiatedOnlyOncePerProcess="false", canGetAndSetFMUState="true",
               canSerializeFMUState="true", canHandleVariableCommunicationStepSize="true",
               hasEventMode="false", providesIntermediateUpdate="false")
    used = sorted({v.unit for v in variables if v.unit} | {FMI3_TIME[1]})
    if used:
        defs = SubElement(root, "UnitDefinitions")
        for name in used:
            unit = SubElement(defs, "Unit", name=name)
            SubElement(unit, "BaseUnit", {k: str(e) for k, e in units[name].items()})
    if log_categories:
        cats = SubElement(root, "LogCategories")
        for name, text in log_categories.items():
            SubElement(cats, "Category", name=name, description=text)
    if experiment is not None:
        start, stop, step = experiment
        SubElement(root, "DefaultExperiment", startTime=_number(start),
                   stopTime=_number(stop), stepSize=_number(step))
    mv = SubElement(root, "ModelVariables")
    vr = {v.name: i for i, v in enumerate(variables)}
    for v in variables:
        SubElement(mv, FMI3_TYPES[v.type], _fmi3_attributes(v, vr[v.name]))
    SubElement(mv, "Float64", name=FMI3_TIME[0], valueReference=str(len(variables)),
               causality="independent", variability="continuous", unit=FMI3_TIME[1],
               description=FMI3_TIME[2])
    structure = SubElement(root, "ModelStructure")
    outputs = [v for v in variables if v.causality == "output"]
    for v in outputs:
        SubElement(structure, "Output", valueReference=str(vr[v.name]), dependencies="")
    for v in outputs:
        deps = sorted(vr[d] for d in v.depends)
        a = {"valueReference": str(vr[v.name]), "dependencies": " ".join(map(str, deps))}
        if deps:
            a["dependenciesKind"] = " ".join("dependent" for _ in deps)
        SubElement(structure, "InitialUnknown", a)
    return root


def range_text(var) -> tuple[str, str]:
    """``(min, max)`` of ``var`` as declared (exact doubles, integers as they are), '' if open."""
    def show(bound):
        if bound is None:
            return ""
        return str(bound) if isinstance(bound, int) else repr(float(bound))
    return show(var.min), show(var.max)


def _markdown(text: str) -> str:
    """HTML of a line of the docs' Markdown: escaped, `code` as <code>."""
    return re.sub(r"`([^`]*)`", r"<code>\1</code>", html.escape(text, quote=False))


def refusals_markdown() -> str:
    """The docs' table of what the FMUs refuse (:data:`REFUSALS`)."""
    lines = ["| what | status | where | message |", "|---|---|---|---|"]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |"
              for row in REFUSALS]
    return "\n".join(lines)


def documentation_html(model_name: str, description: str, version: str, guid: str,
                       variables, units: dict, about: dict | None = None,
                       states=None) -> str:
    """``documentation/index.html`` of one FMU, from its ``plant.interface`` variables.

    Parameters
    ----------
    model_name, description, version, guid : str
        As in the FMU's modelDescription.
    variables : sequence of plant.interface.Variable
        In value-reference order.
    units : dict
        ``plant.interface.UNITS``.
    about : dict or None
        The modelDescription's ``copyright``, ``license``, ``generationTool`` and
        ``generationDateAndTime``, as the FMU says them.
    states : module or None
        ``fmu_src/fmi3_states.py`` for the FMI 3.0 FMU: its state machine replaces the
        FMI 2.0 refusals and binary notes.

    Returns
    -------
    str
        A self-contained HTML page: the version and how it was generated, the
        variables (name, causality, variability, type, unit, range, start,
        description), the units, the parameter rule, what is refused, the win64
        note and the licences of everything bundled (FMI 3.0: the state machine
        instead of the refusals and the win64 note).
    """
    about = about or {}
    esc = html.escape
    rows = []
    for vr, v in enumerate(variables):
        lo, hi = range_text(v)
        start = "" if v.start is None else (str(v.start) if isinstance(v.start, int)
                                             else repr(float(v.start)))
        cells = (v.name, str(vr), v.causality, v.variability, v.type, v.unit or "", lo, hi,
                 start, v.description)
        rows.append(f'<tr id="{esc(v.name)}">' + "".join(
            f"<td>{_markdown(c) if i == len(cells) - 1 else esc(c)}</td>"
            for i, c in enumerate(cells)) + "</tr>")
    used = sorted({v.unit for v in variables if v.unit})
    unit_rows = [f"<tr><td>{esc(u)}</td><td>"
                 + esc(" ".join(f"{k}^{e}" for k, e in units[u].items()) or "dimensionless")
                 + "</td></tr>" for u in used]
    refused = ["<tr>" + "".join(f"<td>{_markdown(c)}</td>" for c in row) + "</tr>"
               for row in REFUSALS]
    if states is not None:
        return _fmi3_page(model_name, description, version, guid, rows, unit_rows, states)
    header = ("<tr><th>name</th><th>value reference</th><th>causality</th><th>variability</th>"
              "<th>type</th><th>unit</th><th>min</th><th>max</th><th>start</th>"
              "<th>description</th></tr>")
    return "\n".join([
        *_head(model_name, description, version),
        f"<p>Version {esc(version)} of cartpole-smc, GUID <code>{esc(guid)}</code>, FMI 2.0 "
        "co-simulation. Generated from <code>plant/interface.py</code>, like the "
        "modelDescription"
        + (f", by {esc(about['generationTool'])}" if about.get("generationTool") else "")
        + (f" at {esc(about['generationDateAndTime'])}"
           if about.get("generationDateAndTime") else "") + ".</p>",
        "<h2>Variables</h2>",
        "<p><code>min</code> and <code>max</code> are inclusive; empty: open.</p>",
        f"<table>{header}", *rows, "</table>",
        *_units_section(unit_rows),
        "<ul>", *(f"<li>{_markdown(s)}</li>" for s in PARAMETER_RULE), "</ul>",
        "<h2>What is refused</h2>",
        "<table><tr><th>what</th><th>status</th><th>where</th><th>message</th></tr>",
        *refused, "</table>",
        "<h2>Binaries</h2>",
        "<p>The <code>linux64</code> binary is a small C shim in front of pythonfmu's binary; "
        "it finds a Python runtime when the host has none. It needs Linux x86_64 and a "
        "Python 3 runtime built with a shared <code>libpython</code> (see "
        "<code>externalDependencies.txt</code>).</p>",
        f"<p>{_markdown(STEP_IO_NOTE)}</p>",
        f"<p>{_markdown(WIN64_NOTE[0])}</p>",
        "<ul>", *(f"<li>{_markdown(s)}</li>" for s in WIN64_NOTE[1:]), "</ul>",
        *_licences_html(model_name, about),
        "</body></html>", ""])


def _licences_html(model_name: str, about: dict) -> list[str]:
    """The page's "Licences": the copyright, the FMU's ``license`` and :data:`BUNDLED`."""
    esc = html.escape
    return [
        "<h2>Licences</h2>",
        f"<p>{esc(about.get('copyright', ''))}. This FMU's <code>license</code>: "
        f"<code>{esc(license_expression())}</code>. What it bundles:</p>",
        "<table><tr><th>what</th><th>where in the FMU</th><th>licence</th><th>text</th></tr>",
        *(f"<tr><td>{esc(what.replace('PYTHONFMU_VERSION', about.get('pythonfmu', '')))}</td>"
          f"<td>{esc(where.replace('MODEL', model_name))}</td><td>{esc(spdx)}</td>"
          f'<td><a href="licenses/{esc(text)}">licenses/{esc(text)}</a></td></tr>'
          for what, where, spdx, text in BUNDLED), "</table>"]


def _head(model_name, description, version) -> list:
    """The first lines of an FMU's documentation page, up to its description."""
    esc = html.escape
    return ["<!DOCTYPE html>",
            '<html lang="en"><head><meta charset="utf-8">',
            f"<title>{esc(model_name)} {esc(version)}</title>",
            "<style>body{font-family:sans-serif;max-width:80em;margin:auto}"
            "table{border-collapse:collapse}td,th{border:1px solid #aaa;padding:2px 6px;"
            "vertical-align:top}</style></head><body>",
            f"<h1>{esc(model_name)}</h1>", f"<p>{esc(description)}</p>"]


def _units_section(unit_rows) -> list:
    """The units table and the parameter rule's heading."""
    return ["<h2>Units</h2>",
            "<table><tr><th>unit</th><th>SI exponents</th></tr>", *unit_rows, "</table>",
            "<h2>Parameter rule</h2>"]


def _fmi3_page(model_name, description, version, guid, rows, unit_rows, states) -> str:
    esc = html.escape
    header = ("<tr><th>name</th><th>value reference</th><th>causality</th><th>variability</th>"
              "<th>type (FMI 2 name)</th><th>unit</th><th>min</th><th>max</th><th>start</th>"
              "<th>description</th></tr>")
    machine = ["<tr><th>call</th><th>allowed in</th></tr>"] + [
        f"<tr><td><code>{esc(call)}</code></td><td>"
        f"{esc(', '.join(states.allowed_in(call)) or 'no state')}</td></tr>"
        for call in states.CALLS]
    return "\n".join([
        *_head(model_name, description, version),
        f"<p>Version {esc(version)} of cartpole-smc, instantiation token "
        f"<code>{esc(guid)}</code>, FMI 3.0 co-simulation (Real variables are Float64, "
        "Integer ones Int32). Generated from <code>plant/interface.py</code>, like the "
        "modelDescription.</p>",
        "<h2>Variables</h2>", "<p><code>min</code> and <code>max</code> are inclusive; "
        "empty: open.</p>", f"<table>{header}", *rows, "</table>",
        *_units_section(unit_rows),
        "<ul>", *(f"<li>{_markdown(s.replace('fmi2', 'fmi3'))}</li>" for s in PARAMETER_RULE),
        "</ul>",
        "<h2>State machine</h2>",
        "<p>The x86_64-linux binary refuses a call its state does not allow with "
        "<code>fmi3Error</code> and a message naming the call, the state and the states "
        "that allow it.</p>",
        "<table>", *machine, "</table>",
        "</body></html>", ""])


def shared_layout(variables) -> dict:
    """Where each input and output lives in the memory the shim shares with the slave.

    The one definition of that layout (build.py writes the shim's table from it):
    the Real inputs and outputs in value-reference order are the slots of an
    array of doubles, the Boolean ones those of an array of ``fmi2Boolean``
    (int). Parameters are not shared: setting one goes through Python, which
    records it for the parameter rule.

    Returns
    -------
    dict
        ``slots`` (``{name: slot}``), ``types`` (``{name: 'Real' or 'Boolean'}``),
        ``n_real``, ``n_boolean``.
    """
    slots, types, counts = {}, {}, {"Real": 0, "Boolean": 0}
    for var in variables:
        if var.causality in ("input", "output") and var.type in counts:
            slots[var.name], types[var.name] = counts[var.type], var.type
            counts[var.type] += 1
    return {"slots": slots, "types": types, "n_real": counts["Real"],
            "n_boolean": counts["Boolean"]}
