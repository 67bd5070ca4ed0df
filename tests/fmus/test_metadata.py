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
from toolbox_check import toolbox_errors
from fmpy.validation import validate_fmu

import build
from cartpole.cosim.master import FmuInstance
from plant import interface

ROOT = Path(build.ROOT)
FMU_PAGE = ROOT / "docs" / "reference" / "fmus.md"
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


def test_the_docs_say_the_fmus_documentation(fmus):
    """The docs' FMU page carries the parameter rule, the refusals, the win64 note, the note of
    the batched step and the licences word for word (generated from fmu_metadata at build)."""
    import docs_hooks

    page = docs_hooks.expand(FMU_PAGE.read_text())
    readme = _flat(page)
    gains = next(s for s in METADATA.PARAMETER_RULE if "Table 1 gains" in s)
    assert re.findall(r"`(\w+)`", gains.split("come from")[0]) == ["gains",
                                                                  *interface.PRESET_GAINS]
    for sentence in METADATA.PARAMETER_RULE:
        assert _flat(sentence) in readme, sentence
    assert METADATA.refusals_markdown() in page
    for line in METADATA.WIN64_NOTE:
        assert _flat(line) in _flat(page), line
    assert _flat(METADATA.STEP_IO_NOTE) in readme
    for what, where, spdx, text in METADATA.BUNDLED:
        assert f"| {spdx} | `documentation/licenses/{text}` |" in page


def test_validation_finds_no_problem(fmus):
    """fmpy validate and FMU Manipulation Toolbox's checkers (XSD and FMI semantics), offline."""
    for path in fmus:
        assert validate_fmu(str(path)) == []
        messages, checkers = toolbox_errors(path)
        assert messages == [], path.name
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


def test_licence_is_one_fact_in_the_project_and_both_fmus(fmus):
    """LICENSE is BSD-3-Clause, pyproject says so, and each FMU says who holds the copyright,
    under which licences it ships, and carries the text of each licence of what it bundles."""
    from importlib.metadata import distribution

    licence = (ROOT / "LICENSE").read_text()
    assert licence.startswith("BSD 3-Clause License")
    holder = "Copyright (c) 2026, The cartpole-smc developers"
    assert holder in licence.splitlines()
    with open(ROOT / "pyproject.toml", "rb") as f:
        assert tomllib.load(f)["project"]["license"] == "BSD-3-Clause"
    pythonfmu = distribution("pythonfmu")
    mit = next(f for f in pythonfmu.files if f.name == "LICENSE")
    for path in fmus:
        md = _md(path)
        assert md.get("copyright") == holder
        assert md.get("license").split(" (")[0].split(" AND ") == [
            "BSD-3-Clause", "MIT", "MPL-2.0", "BSD-2-Clause"]
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
            texts = {n.split("/")[-1]: z.read(n).decode() for n in names
                     if n.startswith("documentation/licenses/")}
            page = z.read("documentation/index.html").decode()
        assert texts["cartpole-smc.txt"] == licence
        assert texts["pythonfmu.txt"] == pythonfmu.locate_file(mit).read_text()
        assert texts["pythonfmu.txt"].startswith("MIT License")
        assert "Mozilla Public License Version 2.0" in texts["MPL-2.0.txt"]
        assert "Modelica Association" in texts["BSD-2-Clause-FMI.txt"]
        assert sorted(texts) == sorted(row[3] for row in METADATA.BUNDLED)
        # every place a licence row names is in this FMU, and pythonfmu's code is among them
        model = md.get("modelName")
        for what, where, spdx, text in METADATA.BUNDLED:
            for place in where.replace("MODEL", model).split(", "):
                assert any(n == place or n.startswith(place) for n in names), (place, what)
            assert f'href="licenses/{text}"' in page and spdx in page
        assert any(n.startswith("resources/pythonfmu/") for n in names)
        assert holder in page


def test_version_is_one_fact(fmus):
    """pyproject's version is `cartpole --version`, the package's, each FMU's version,
    generationTool and documentation page; the generation time is the sources' real one."""
    import datetime
    import subprocess
    import sys

    import cartpole

    with open(ROOT / "pyproject.toml", "rb") as f:
        version = tomllib.load(f)["project"]["version"]
    out = subprocess.run([sys.executable, "-m", "cartpole", "--version"], capture_output=True,
                         text=True, check=True).stdout
    assert out.strip() == f"cartpole {version}"
    assert cartpole.__version__ == version
    for path in fmus:
        md = _md(path)
        assert md.get("version") == version
        assert md.get("generationTool").startswith(f"cartpole-smc {version} build.py (pythonfmu ")
        when = datetime.datetime.fromisoformat(md.get("generationDateAndTime"))
        assert when.tzinfo is not None
        assert datetime.datetime(2026, 1, 1, tzinfo=datetime.timezone.utc) < when <= \
            datetime.datetime.now(datetime.timezone.utc)
        slave, packages = build.FMUS[md.get("modelName")]
        assert md.get("generationDateAndTime") == build.generation_time(
            build._sources(slave, packages))
        page, _ = _doc(path)
        assert f"Version {version} of cartpole-smc" in page
        assert md.get("generationTool") in page and md.get("generationDateAndTime") in page


def test_generation_time_follows_source_date_epoch(monkeypatch, tmp_path):
    source = tmp_path / "a.py"
    source.write_text("")
    import os
    os.utime(source, (0, 86400))
    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)
    assert build.generation_time([source]) == "1970-01-02T00:00:00Z"
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    assert build.generation_time([source]) == "2023-11-14T22:13:20Z"
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "yesterday")
    with pytest.raises(SystemExit, match="SOURCE_DATE_EPOCH='yesterday' is not allowed"):
        build.generation_time([source])


def test_a_checkout_never_installed_reads_the_version_from_pyproject(monkeypatch):
    from importlib.metadata import PackageNotFoundError

    import cartpole

    def not_installed(name):
        raise PackageNotFoundError(name)

    monkeypatch.setattr(cartpole, "_version", not_installed)
    with open(ROOT / "pyproject.toml", "rb") as f:
        assert cartpole._project_version() == tomllib.load(f)["project"]["version"]


def test_every_declared_start_value_is_the_interfaces(fmus):
    """The modelDescriptions declare the start values of plant/interface.py (pythonfmu reads
    them through the getters while it writes the file: a getter the state machine refused
    there once made every parameter's declared start 0)."""
    for path, variables in ((fmus[0], interface.CONTROLLER), (fmus[1], interface.PLANT)):
        declared = {sv.get("name"): next(iter(sv)).get("start")
                    for sv in _md(path).find("ModelVariables")}
        checked = 0
        for v in variables:
            if v.start is None or v.causality not in ("parameter", "input"):
                continue
            got = declared[v.name]
            assert got is not None, (path, v.name)
            assert float(got) == float(v.start), (path.name, v.name, got, v.start)
            checked += 1
        assert checked >= 5, path
