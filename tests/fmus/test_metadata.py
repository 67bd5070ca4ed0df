"""What the FMUs say about themselves is true: dependencies, version, documentation, validity."""
import html
import logging
import math
import re
import tomllib
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import pytest
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

import build
from cartpole.cosim.master import FmuInstance
from plant import interface

ROOT = Path(build.ROOT)
README = (ROOT / "README.md").read_text()
METADATA = build._load(build.METADATA)
LABELS = {"CartPoleController.fmu": "controller", "CartPolePlant.fmu": "plant"}


def _md(path):
    with zipfile.ZipFile(path) as z:
        return ET.fromstring(z.read("modelDescription.xml"))


def _initial_unknowns(path):
    """``{output: set of parameter names}`` of the FMU's InitialUnknowns."""
    root = _md(path)
    names = [sv.get("name") for sv in root.find("ModelVariables")]
    out = {}
    for u in root.find("ModelStructure/InitialUnknowns"):
        deps = u.get("dependencies")
        assert deps is not None, "an InitialUnknown without dependencies depends on everything"
        kinds = (u.get("dependenciesKind") or "").split()
        assert len(kinds) == len(deps.split()) and set(kinds) <= {"dependent"}
        out[names[int(u.get("index")) - 1]] = {names[int(i) - 1] for i in deps.split()}
    return out


def test_initial_unknowns_are_the_interfaces_dependencies(fmus):
    for path in fmus:
        fmu = LABELS[path.name]
        declared = {v.name: set(v.depends) for v in interface.FMUS[fmu]
                    if v.causality == "output"}
        assert _initial_unknowns(path) == declared
    assert all(not deps for deps in _initial_unknowns(fmus[0]).values())   # the controller


def _other_value(var, value):
    """A value of ``var`` other than ``value`` inside its declared range."""
    if var.type == "Integer":
        return [c for c in range(var.min, var.max + 1) if c != value][:3]
    lo = -math.inf if var.min is None else var.min
    hi = math.inf if var.max is None else var.max
    new = value * 1.5 + 0.25 if value * 1.5 + 0.25 <= hi else (value + lo) / 2
    return [new] if lo <= new <= hi and new != value else []


def _observed_dependencies(path, fmu, baselines):
    """Which parameters (and inputs) move which outputs after initialization.

    From each valid baseline, every parameter and input is set alone to other values of
    its range; a change the FMU refuses (a named preset's value) tells nothing.
    """
    outputs = interface.names(fmu, "output", "Real")
    inputs = interface.names(fmu, "input")
    knowns = [v for v in interface.FMUS[fmu] if v.causality in ("parameter", "input")]
    inst = FmuInstance(path, fmu, inputs, outputs, logging_on=True)
    moved = {name: set() for name in interface.names(fmu, "output")}
    tried = 0

    def initial(values):
        """The outputs after initialization with ``values`` set (inputs too); None: refused."""
        f = inst.fmu
        f.reset()
        inst.errors_logged = 0
        f.setupExperiment(startTime=0.0, stopTime=1.0)
        f.enterInitializationMode()
        for name, value in values.items():
            setter = f.setInteger if inst.vars[name].type == "Integer" else f.setReal
            setter([inst.vars[name].valueReference], [value])
        try:
            f.exitInitializationMode()
        except FMICallException:             # fmi2Error: a value the presets refuse
            return None
        if inst.errors_logged:
            return None
        reals = dict(zip(outputs, inst.get_outputs()))
        booleans = interface.names(fmu, "output", "Boolean")
        flags = inst.fmu.getBoolean([inst.vars[n].valueReference for n in booleans])
        return {**reals, **dict(zip(booleans, flags))}

    try:
        for base in baselines:
            ref = initial(base)
            assert ref is not None, base
            for var in knowns:
                value = base.get(var.name, var.start)
                for other in _other_value(var, value):
                    got = initial({**base, var.name: other})
                    if got is None:
                        continue
                    tried += 1
                    for name in moved:
                        if got[name] != ref[name]:
                            moved[name].add(var.name)
    finally:
        inst.close()
    return moved, tried


# Valid starting points: every choice of the plant's scenario, the controller's presets.
BASELINES = {"plant": [{"scenario": c} for c in range(4)],
             "controller": [{}, {"gains": 0}, {"gains": 0, "method": 3}]}


@pytest.mark.parametrize("fmu", ["controller", "plant"])
def test_initial_unknowns_are_what_the_slave_does(fmus, fmu):
    """The declared dependencies are exactly the knowns that move an initial output."""
    path = fmus[0] if fmu == "controller" else fmus[1]
    moved, tried = _observed_dependencies(path, fmu, BASELINES[fmu])
    assert tried >= 40
    assert moved == _initial_unknowns(path)


def test_version_is_the_projects(fmus):
    with open(ROOT / "pyproject.toml", "rb") as f:
        version = tomllib.load(f)["project"]["version"]
    for path in fmus:
        assert _md(path).get("version") == version


def _doc(path):
    with zipfile.ZipFile(path) as z:
        return z.read("documentation/index.html").decode(), \
            z.read("documentation/externalDependencies.txt").decode()


def _rows(page):
    """``{variable: [cell texts]}`` of the page's variable table."""
    rows = {}
    for name, body in re.findall(r'<tr id="([^"]+)">(.*?)</tr>', page):
        rows[html.unescape(name)] = [html.unescape(re.sub(r"<[^>]+>", "", c))
                                     for c in re.findall(r"<td>(.*?)</td>", body)]
    return rows


def test_documentation_is_the_interface(fmus):
    """index.html, in each FMU: every variable with its causality, unit, range and start."""
    for path in fmus:
        page, external = _doc(path)
        variables = interface.FMUS[LABELS[path.name]]
        rows = _rows(page)
        assert list(rows) == [v.name for v in variables]
        for vr, v in enumerate(variables):
            name, ref, causality, variability, kind, unit, lo, hi, start, description = rows[v.name]
            assert (ref, causality, variability, kind) == (str(vr), v.causality, v.variability,
                                                           v.type)
            assert unit == (v.unit or "")
            assert (lo, hi) == METADATA.range_text(v)
            assert description == v.description.replace("`", "")
            if v.start is not None:
                assert float(start) == v.start
        md = _md(path)
        assert {n: cells[1] for n, cells in rows.items()} == {
            sv.get("name"): sv.get("valueReference") for sv in md.find("ModelVariables")}
        assert md.get("version") in page and md.get("guid") in page
        assert "What is refused" in page and "Parameter rule" in page
        for row in METADATA.REFUSALS:
            assert html.unescape(re.sub(r"<[^>]+>", "", METADATA._markdown(row[0]))) in \
                html.unescape(re.sub(r"<[^>]+>", "", page))
        assert "win64" in page and "no Python search" in page
        assert METADATA._markdown(METADATA.STEP_IO_NOTE) in page
        assert "shared libpython" in external


def _flat(text):
    return " ".join(text.split())


def test_readme_says_the_fmus_documentation(fmus):
    """The README carries the parameter rule, the refusals, the win64 note and the note of the
    batched step word for word."""
    readme = _flat(README)
    gains = next(s for s in METADATA.PARAMETER_RULE if "Table 1 gains" in s)
    assert re.findall(r"`(\w+)`", gains.split("come from")[0]) == ["gains",
                                                                  *interface.PRESET_GAINS]
    for sentence in METADATA.PARAMETER_RULE:
        assert _flat(sentence) in readme, sentence
    assert METADATA.refusals_markdown() in README
    for line in METADATA.WIN64_NOTE:
        assert _flat(line) in readme, line
    assert _flat(METADATA.STEP_IO_NOTE) in readme


def test_validation_finds_no_problem(fmus):
    """fmpy validate and FMU Manipulation Toolbox's checkers (XSD and FMI semantics), offline."""
    from fmu_manipulation_toolbox.checker import get_checkers
    from fmu_manipulation_toolbox.operations import FMU

    class Errors(logging.Handler):
        def __init__(self):
            super().__init__(logging.ERROR)
            self.messages = []

        def emit(self, record):
            self.messages.append(record.getMessage())

    logger = logging.getLogger("fmu_manipulation_toolbox")
    for path in fmus:
        assert validate_fmu(str(path)) == []
        errors = Errors()
        logger.addHandler(errors)
        try:
            with FMU(str(path)) as fmu:
                checkers = [c() for c in get_checkers()]
                for checker in checkers:
                    fmu.apply_operation(checker)
        finally:
            logger.removeHandler(errors)
        assert errors.messages == [], path.name
        assert len(checkers) >= 2
        assert checkers[0].compliant_with_version == "2.0"


def test_validation_would_see_a_wrong_model_structure(fmus, tmp_path):
    """The toolbox's checker is not blind: an output missing from the ModelStructure is reported."""
    from fmu_manipulation_toolbox.checker import OperationSemanticCheck
    from fmu_manipulation_toolbox.operations import FMU

    root = _md(fmus[1])
    outputs = root.find("ModelStructure/Outputs")
    outputs.remove(outputs[0])
    broken = tmp_path / "broken.fmu"
    with zipfile.ZipFile(fmus[1]) as src, zipfile.ZipFile(broken, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "modelDescription.xml":
                data = ET.tostring(root, xml_declaration=True, encoding="UTF-8")
            dst.writestr(item, data)
    logging.getLogger("fmu_manipulation_toolbox").disabled = True
    try:
        with FMU(str(broken)) as fmu:
            check = OperationSemanticCheck()
            fmu.apply_operation(check)
    finally:
        logging.getLogger("fmu_manipulation_toolbox").disabled = False
    assert any("Output 'theta' is not listed" in e for e in check.errors)
