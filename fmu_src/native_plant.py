"""The native plant FMU's build: its C header and its modelDescriptions, from ``plant``.

``build.py`` loads this module by path and hands in ``plant.interface`` and ``plant``
(the variables, units, ranges, start values and named scenarios of today's plant FMU):
:func:`header` writes them as the C tables of ``fmu_src/native/cartpole_plant.c``,
:func:`model_description` as the FMI 2.0 or FMI 3.0 modelDescription (co-simulation and
model exchange), so every name, unit and range is one fact in ``plant/interface.py``.

The native FMU's variables are the plant's, with the same value references, plus what
model exchange needs: the four state derivatives ``der(theta)`` ... ``der(v)`` after them
and, in FMI 3.0, the independent variable ``time``.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET

__all__ = ["MODEL_IDENTIFIER", "SOURCE", "CFLAGS", "FMI2_NAME", "FMI3_NAME", "DESCRIPTION",
           "extra_variables", "header", "model_description", "platforms"]

MODEL_IDENTIFIER = "CartPolePlantNative"
SOURCE = "fmu_src/native/cartpole_plant.c"
FMI2_NAME = "CartPolePlantNative.fmu"      # FMI 2.0, co-simulation and model exchange
FMI3_NAME = "CartPolePlantNative3.fmu"     # FMI 3.0, co-simulation and model exchange
DESCRIPTION = ("Cart pole of eq. (29) (Mobayen et al., ISA Trans. 2018) with the paper's "
               "perturbations, in C: fixed-step RK4 between communication points "
               "(co-simulation) or the right-hand side for the host's integrator (model "
               "exchange). A named scenario fixes the initial state and perturbations, "
               "scenario = 3 (custom) runs them as given; every parameter reads back the "
               "value that runs.")
# Bit for bit with the Python reference: no fused multiply-add, no reassociation.
CFLAGS = ("-std=c99", "-O2", "-ffp-contract=off", "-fno-fast-math", "-Wall", "-Wextra",
          "-Werror", "-shared")
# FMI version -> {platform: (binary folder, compiler, extra flags, suffix)}.
_PLATFORMS = {
    2: {"linux": "linux64", "windows": "win64"},
    3: {"linux": "x86_64-linux", "windows": "x86_64-windows"},
}
_TOOLS = {"linux": ("cc", ("-fPIC", "-fvisibility=hidden"), ".so", ("-lm",)),
          "windows": ("x86_64-w64-mingw32-gcc", ("-static-libgcc", "-Wl,--no-insert-timestamp",
                                                "-Wl,--disable-auto-image-base"),
                      ".dll", ())}


def platforms() -> dict:
    """``{platform: (compiler, flags, suffix, libraries)}`` of the two binaries."""
    return dict(_TOOLS)


def binary_path(fmi: int, platform: str) -> str:
    """The binary's path inside the FMU of FMI version ``fmi``."""
    return f"binaries/{_PLATFORMS[fmi][platform]}/{MODEL_IDENTIFIER}{_TOOLS[platform][2]}"


# The unit of a state's time derivative (keys of plant.interface.UNITS).
_PER_SECOND = {"rad": "rad/s", "rad/s": "rad/s2", "m": "m/s", "m/s": "m/s2"}


def extra_variables(interface) -> list[dict]:
    """The derivatives (value references after the plant's) and FMI 3.0's ``time``."""
    n = len(interface.PLANT)
    out = []
    for k, (name, unit, _) in enumerate(interface.STATE):
        out.append({"name": f"der({name})", "vr": n + k, "unit": _PER_SECOND[unit],
                    "state": name, "description": f"time derivative of {name}"})
    return out


def _c_double(x) -> str:
    x = float(x)
    if x != x:
        return "NAN"
    if x in (float("inf"), -float("inf")):
        return "INFINITY" if x > 0 else "(-INFINITY)"
    return x.hex()


def _c_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _variable_rows(interface) -> list[str]:
    """One CpVariable row per plant variable, in value-reference order."""
    causal = {"parameter": "CP_PARAMETER", "input": "CP_INPUT", "output": "CP_OUTPUT"}
    rows = []
    for v in interface.PLANT:
        if v.type not in ("Real", "Integer"):
            raise ValueError(f"plant variable {v.name}: type {v.type} has no C table row")
        lo = -float("inf") if v.min is None else v.min
        hi = float("inf") if v.max is None else v.max
        if v.codes:
            allowed = "use " + ", ".join(f"{c} ({label.lower()})" for c, label in v.codes.items())
        elif v.min is None and v.max is None:
            allowed = "it must be a finite number"
        else:
            allowed = interface.allowed(v)
        rows.append(f"    {{{_c_string(v.name)}, {'CP_REAL' if v.type == 'Real' else 'CP_INTEGER'}, "
                    f"{causal[v.causality]}, {_c_double(v.start or 0.0)}, {_c_double(lo)}, "
                    f"{_c_double(hi)}, {_c_string(allowed)}}},")
    return rows


def header(interface, plant, guid: str) -> str:
    """``cartpole_plant_model.h``: the variables, scenarios and GUID as C tables.

    Parameters
    ----------
    interface : module
        ``plant.interface``.
    plant : module
        The ``plant`` package (its ``SCENARIOS``, ``SCENARIO_PARAMETERS``,
        ``PHYSICAL_PARAMETERS`` and ``scenario_parameters``).
    guid : str
        The GUID (FMI 2.0) and instantiation token (FMI 3.0) of this build.
    """
    vars_ = interface.PLANT
    vr = {v.name: i for i, v in enumerate(vars_)}
    rows = _variable_rows(interface)
    states = [name for name, *_ in interface.STATE]
    initial = [name for name, *_ in interface.INITIAL_STATE]
    if initial != [n + "0" for n in states]:           # the C code pairs them by position
        raise ValueError(f"initial-state parameters {initial} are not the states {states} + '0'")
    codes = interface.codes(interface.PLANT, "scenario")
    custom = [c for c, name in codes.items() if name == "custom"]
    named = [c for c in sorted(codes) if c not in custom]
    if custom != [max(codes)] or named != list(range(len(named))):
        raise ValueError(f"scenario codes {codes}: the C table wants 0.. named, the last custom")
    values = []
    for c in named:
        sc = plant.scenario_parameters(plant.SCENARIOS[codes[c]])
        values.append("    {" + ", ".join(_c_double(sc[k]) for k in plant.SCENARIO_PARAMETERS)
                      + f"}},  /* {codes[c]} */")
    der = extra_variables(interface)
    enum = ",\n".join(f"    CP_VR_{v.name} = {i}" for i, v in enumerate(vars_))
    lines = [
        "/* Generated by build.py from plant/interface.py and plant/scenarios.py "
        "(fmu_src/native_plant.py): do not edit. */",
        "#include <math.h>",
        f"#define CP_GUID {_c_string(guid)}",
        f"#define CP_N_VARS {len(vars_)}",
        f"enum {{\n{enum}\n}};",
        f"#define CP_VR_DER0 {der[0]['vr']}      /* der(theta) ... der(v) */",
        f"#define CP_VR_TIME {der[-1]['vr'] + 1}      /* FMI 3.0's independent variable */",
        "static const char *const CP_DER_NAMES[4] = {"
        + ", ".join(_c_string(d["name"]) for d in der) + "};",
        "enum { CP_REAL, CP_INTEGER };",
        "enum { CP_PARAMETER, CP_INPUT, CP_OUTPUT };",
        "typedef struct { const char *name; int type; int causality; double start; double min; "
        "double max; const char *allowed; } CpVariable;",
        "static const CpVariable CP_VARIABLES[CP_N_VARS] = {",
        *rows,
        "};",
        "static const unsigned CP_STATE_VR[4] = {"
        + ", ".join(str(vr[n]) for n in states) + "};",
        "static const unsigned CP_INITIAL_VR[4] = {"
        + ", ".join(str(vr[n]) for n in initial) + "};",
        f"#define CP_N_PHYSICAL {len(plant.PHYSICAL_PARAMETERS)}",
        "static const unsigned CP_PHYSICAL_VR[CP_N_PHYSICAL] = {"
        + ", ".join(str(vr[n]) for n in plant.PHYSICAL_PARAMETERS) + "};",
        f"#define CP_N_SCENARIO_PARAMS {len(plant.SCENARIO_PARAMETERS)}",
        "static const unsigned CP_SCENARIO_VR[CP_N_SCENARIO_PARAMS] = {"
        + ", ".join(str(vr[n]) for n in plant.SCENARIO_PARAMETERS) + "};",
        f"#define CP_N_SCENARIOS {len(codes)}",
        f"#define CP_CUSTOM {custom[0]}",
        "static const char *const CP_SCENARIO_NAMES[CP_N_SCENARIOS] = {"
        + ", ".join(_c_string(codes[c]) for c in sorted(codes)) + "};",
        f"static const double CP_SCENARIO_VALUES[{len(named)}][CP_N_SCENARIO_PARAMS] = {{",
        *values,
        "};",
        f"#define CP_MAX_SUBSTEPS {interface.variable(interface.PLANT, 'substeps').max}",
        "",
    ]
    return "\n".join(lines)


def _number(x) -> str:
    return str(x) if isinstance(x, int) else repr(float(x))


# The exact dependencies of each derivative (eq. (29): der(omega) and der(v) depend on the
# force and the states they read; der(theta) = omega, der(x) = v).
_DER_DEPENDS = {"theta": ("omega",), "omega": ("u", "theta", "omega"), "x": ("v",),
                "v": ("u", "theta", "omega", "x")}


def model_description(interface, fmi: int, guid: str, version: str,
                      step: float = 1e-3, stop: float = 10.0) -> bytes:
    """The modelDescription.xml of the native plant for FMI ``fmi`` (2 or 3).

    Co-simulation and model exchange in one, the plant's variables with their
    value references, units, ranges and start values, the derivatives, the units'
    SI exponents and the model structure.
    """
    if fmi not in (2, 3):
        raise ValueError(f"fmi={fmi!r} is not allowed: 2 or 3")
    attrs = {"fmiVersion": f"{fmi}.0", "modelName": MODEL_IDENTIFIER,
             "description": DESCRIPTION, "author": "cartpole-smc", "version": version,
             "generationTool": "cartpole-smc build.py", "variableNamingConvention": "structured"}
    attrs["guid" if fmi == 2 else "instantiationToken"] = guid
    root = ET.Element("fmiModelDescription", attrs)
    _interfaces(root, fmi)
    der = extra_variables(interface)
    used = sorted({v.unit for v in interface.PLANT if v.unit} | {d["unit"] for d in der} | {"s"})
    defs = ET.SubElement(root, "UnitDefinitions")
    for name in used:
        unit = ET.SubElement(defs, "Unit", name=name)
        ET.SubElement(unit, "BaseUnit", {k: str(e) for k, e in interface.UNITS[name].items()})
    cats = ET.SubElement(root, "LogCategories")
    for name, what in (("logEvents", "what initialization ran with"),
                       ("logStatusWarning", "warnings"),
                       ("logStatusError", "errors and refused calls (always logged)")):
        ET.SubElement(cats, "Category", name=name, description=what)
    ET.SubElement(root, "DefaultExperiment", startTime="0.0", stopTime=repr(float(stop)),
                  stepSize=repr(float(step)))
    _variables(ET.SubElement(root, "ModelVariables"), interface, fmi)
    _structure(ET.SubElement(root, "ModelStructure"), interface, fmi)
    ET.indent(root)
    return ET.tostring(root, xml_declaration=True, encoding="UTF-8") + b"\n"


def _interfaces(root, fmi: int) -> None:
    """The ModelExchange and CoSimulation elements: both interfaces, FMU states."""
    common = {"modelIdentifier": MODEL_IDENTIFIER,
              ("canGetAndSetFMUstate" if fmi == 2 else "canGetAndSetFMUState"): "true",
              ("canSerializeFMUstate" if fmi == 2 else "canSerializeFMUState"): "true"}
    if fmi == 2:
        ET.SubElement(root, "ModelExchange", {**common, "completedIntegratorStepNotNeeded": "true"})
        ET.SubElement(root, "CoSimulation", {**common, "canHandleVariableCommunicationStepSize":
                                             "true"})
    else:
        ET.SubElement(root, "ModelExchange", {**common, "needsCompletedIntegratorStep": "false"})
        ET.SubElement(root, "CoSimulation", {**common, "canHandleVariableCommunicationStepSize":
                                             "true", "hasEventMode": "false"})


def _variables(mv, interface, fmi: int) -> None:
    """The plant's variables by value reference, the derivatives, FMI 3.0's time."""
    index = {v.name: i for i, v in enumerate(interface.PLANT)}
    for i, v in enumerate(interface.PLANT):
        a = {"name": v.name, "valueReference": str(i), "description": v.description,
             "causality": v.causality, "variability": v.variability}
        if v.causality == "output":
            a["initial"] = "calculated"        # from the parameters at initialization
        typ = {"Real": "Real" if fmi == 2 else "Float64",
               "Integer": "Integer" if fmi == 2 else "Int32"}[v.type]
        t = {}
        if v.unit:
            t["unit"] = v.unit
        if v.min is not None:
            t["min"] = _number(v.min)
        if v.max is not None:
            t["max"] = _number(v.max)
        if v.start is not None and v.causality != "output":
            t["start"] = _number(v.start)
        if fmi == 2:
            ET.SubElement(ET.SubElement(mv, "ScalarVariable", a), typ, t)
        else:
            ET.SubElement(mv, typ, {**a, **t})
    der = extra_variables(interface)
    for d in der:
        a = {"name": d["name"], "valueReference": str(d["vr"]), "description": d["description"],
             "causality": "local", "variability": "continuous", "initial": "calculated"}
        if fmi == 2:     # FMI 2.0 names the state by its 1-based index, FMI 3.0 by reference
            ET.SubElement(ET.SubElement(mv, "ScalarVariable", a), "Real", {
                "unit": d["unit"], "derivative": str(index[d["state"]] + 1)})
        else:
            ET.SubElement(mv, "Float64", {**a, "unit": d["unit"],
                                          "derivative": str(index[d["state"]])})
    if fmi == 3:
        ET.SubElement(mv, "Float64", name="time", valueReference=str(der[-1]["vr"] + 1),
                      causality="independent", variability="continuous", unit="s",
                      description="simulation time")


def _structure(ms, interface, fmi: int) -> None:
    """Outputs, derivatives and initial unknowns with their exact dependencies: FMI 2.0 by
    1-based index in its three lists, FMI 3.0 by value reference."""
    der = extra_variables(interface)
    ref = {v.name: i for i, v in enumerate(interface.PLANT)}
    ref.update({d["name"]: d["vr"] for d in der})
    if fmi == 2:
        ref = {name: i + 1 for name, i in ref.items()}
        key, tags = "index", ("Unknown",) * 3
        outs, ders, init = (ET.SubElement(ms, tag) for tag in
                            ("Outputs", "Derivatives", "InitialUnknowns"))
    else:
        key, tags = "valueReference", ("Output", "ContinuousStateDerivative", "InitialUnknown")
        outs = ders = init = ms

    def unknown(parent, tag, name, depends=None):
        a = {key: str(ref[name])}
        if depends is not None:
            deps = sorted(ref[n] for n in depends)
            a["dependencies"] = " ".join(map(str, deps))
            if deps:
                a["dependenciesKind"] = " ".join("dependent" for _ in deps)
        ET.SubElement(parent, tag, a)

    outputs = [v for v in interface.PLANT if v.causality == "output"]
    for v in outputs:                          # each output is its own continuous state
        unknown(outs, tags[0], v.name, (v.name,))
    for d in der:
        unknown(ders, tags[1], d["name"], _DER_DEPENDS[d["state"]])
    for v in outputs:
        unknown(init, tags[2], v.name, v.depends)
    for d in der:
        unknown(init, tags[2], d["name"])
