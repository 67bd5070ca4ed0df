"""What each FMU says about itself: the modelDescription's metadata and ``documentation/``.

Bundled into each FMU beside ``fmu_support`` (which calls :func:`complete` when
pythonfmu writes the modelDescription), and loaded by path by ``build.py``,
which writes :func:`documentation_html` into the FMU as
``documentation/index.html``. Imports only the standard library: everything
about the variables comes from the ``plant.interface`` variables handed in.

The prose facts (:data:`PARAMETER_RULE`, :data:`REFUSALS`, :data:`WIN64_NOTE`)
are defined here once; the README carries the same text (tests/fmus/test_metadata.py).
"""
from __future__ import annotations

import html
import re
from xml.etree.ElementTree import SubElement

__all__ = ["EXTERNAL_DEPENDENCIES", "PARAMETER_RULE", "REFUSALS", "WIN64_NOTE", "complete",
           "documentation_html", "refusals_markdown", "range_text", "shared_layout"]

# The parameter rule, in the README's words (its "Parameter rule" paragraph holds each).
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
    ("parameter out of range", "`fmi2Error`",
     "`fmi2ExitInitializationMode`, then every `fmi2DoStep`",
     "`parameter NAME=VALUE is not allowed: ...` with the allowed range"),
    ("a preset's parameter set to another value (`gains = 1`, a named scenario)", "`fmi2Error`",
     "`fmi2ExitInitializationMode`, then every `fmi2DoStep`",
     "the value, the preset's value and the switch to flip"),
    ("non-finite measurement, pole horizontal",
     "`fmi2Discard`, `u = 0`, `fault = true` (latched)", "`fmi2DoStep` of the controller",
     "the time, the measurement and why; `u set to 0`"),
    ("non-finite force", "`fmi2Discard`, state kept", "`fmi2DoStep` of the plant",
     "`input u=VALUE is not allowed: the force must be a finite number`"),
    ("a time or step that is not finite, `h <= 0` (plant) or `h < 0` (controller); more than "
     "1 000 000 samples in one controller `doStep`", "`fmi2Error`, nothing computed",
     "`fmi2DoStep`", "`doStep(t=..., h=...) is not allowed: ...` with the rule"),
    ("a state that is not this FMU's (garbage bytes, another FMU's, unknown or mistyped fields, "
     "a value in its internal part that is not a finite number, e.g. a NaN pole angle)",
     "`fmi2Error`, the instance as it was", "`fmi2DeSerializeFMUstate`/`fmi2SetFMUstate`",
     "which field is wrong"),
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
    ("`fmi2DoStep` before initialization or after `fmi2Terminate`", "`fmi2Error`, nothing "
     "computed", "`fmi2DoStep`", "the instance's phase and what to call first"),
    ("any call after the host's Python has been finalized (a host exiting without freeing its "
     "instances)", "`fmi2Error` (`fmi2FreeInstance`: nothing; `fmi2Instantiate`: `NULL`), no "
     "message", "every call", "none: the host's logger may be gone with Python"),
    ("any other exception inside a slave (e.g. a math domain error from a huge finite force)",
     "`fmi2Error`, the exception logged", "the call it happened in",
     "`CALL: EXCEPTION: TEXT`"),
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
    "pythonfmu (e.g. an unknown value reference) `fmi2Fatal`; no check of the FMI phase "
    "(a set of an output or of a fixed parameter after initialization is taken, a `fmi2DoStep` "
    "before initialization refused only by the slave);",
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
             version: str | None = None) -> None:
    """Finish pythonfmu's modelDescription ``root`` in place.

    Sets the GUID and the FMU's ``version``, drops the generation time (builds
    are reproducible), adds the UnitDefinitions of every unit used, and writes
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
    """
    if guid:
        root.set("guid", guid)
    if version:
        root.set("version", version)
    root.attrib.pop("generationDateAndTime", None)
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


def range_text(var) -> tuple[str, str]:
    """``(min, max)`` of ``var`` as declared (exact doubles, integers as they are), '' if open."""
    def show(bound):
        if bound is None:
            return ""
        return str(bound) if isinstance(bound, int) else repr(float(bound))
    return show(var.min), show(var.max)


def _markdown(text: str) -> str:
    """HTML of a line of the README's Markdown: escaped, `code` as <code>."""
    return re.sub(r"`([^`]*)`", r"<code>\1</code>", html.escape(text, quote=False))


def refusals_markdown() -> str:
    """The README's table of what the FMUs refuse (:data:`REFUSALS`)."""
    lines = ["| what | status | where | message |", "|---|---|---|---|"]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |"
              for row in REFUSALS]
    return "\n".join(lines)


def documentation_html(model_name: str, description: str, version: str, guid: str,
                       variables, units: dict) -> str:
    """``documentation/index.html`` of one FMU, from its ``plant.interface`` variables.

    Parameters
    ----------
    model_name, description, version, guid : str
        As in the FMU's modelDescription.
    variables : sequence of plant.interface.Variable
        In value-reference order.
    units : dict
        ``plant.interface.UNITS``.

    Returns
    -------
    str
        A self-contained HTML page: the variables (name, causality, variability,
        type, unit, range, start, description), the units, the parameter rule,
        what is refused and the win64 note.
    """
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
    header = ("<tr><th>name</th><th>value reference</th><th>causality</th><th>variability</th>"
              "<th>type</th><th>unit</th><th>min</th><th>max</th><th>start</th>"
              "<th>description</th></tr>")
    return "\n".join([
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{esc(model_name)} {esc(version)}</title>",
        "<style>body{font-family:sans-serif;max-width:80em;margin:auto}"
        "table{border-collapse:collapse}td,th{border:1px solid #aaa;padding:2px 6px;"
        "vertical-align:top}</style></head><body>",
        f"<h1>{esc(model_name)}</h1>",
        f"<p>{esc(description)}</p>",
        f"<p>Version {esc(version)} of cartpole-smc, GUID <code>{esc(guid)}</code>, FMI 2.0 "
        "co-simulation. Generated from <code>plant/interface.py</code>, like the "
        "modelDescription.</p>",
        "<h2>Variables</h2>",
        "<p><code>min</code> and <code>max</code> are inclusive; empty: open.</p>",
        f"<table>{header}", *rows, "</table>",
        "<h2>Units</h2>",
        "<table><tr><th>unit</th><th>SI exponents</th></tr>", *unit_rows, "</table>",
        "<h2>Parameter rule</h2>",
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
