"""The controller FMU in FMI 3.0 (pythonfmu3): the FMI 2 FMU's guarantees, its numbers bit for bit.

Hosts: the project's fmpy master (closed loop with the FMI 2 plant), fmpy's own
``simulate_fmu``, fmpy's FMU3Slave call by call, FMU Manipulation Toolbox's checkers and
a plain C host without Python (tests/fmus/c_host/fmi3_host.c).
"""
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import fmpy
import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.fmi3 import FMU3Slave
from fmpy.validation import validate_fmu

import build
import controller
from cartpole import Case, CoSimulation, cosimulate
from cartpole.cosim.fmi3 import FmuInstance3
from cartpole.cosim.master import CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, FmuInstance
from plant import interface
from test_tunable import _steps
from toolbox_check import toolbox_errors

ROOT = build.ROOT
STATES = build._load(build.STATES3)
METADATA = build._load(build.METADATA)
BARE_ENV = {"PATH": "/usr/local/bin:/usr/bin:/bin"}     # no Python, nothing preloaded


@pytest.fixture(scope="module")
def fmu3(fmus):
    """The FMI 3 controller the session's build wrote beside the FMI 2 pair."""
    path = fmus[0].parent / build.FMI3_DIR / "CartPoleController.fmu"
    assert path.is_file()
    return path


def _md(path):
    with zipfile.ZipFile(path) as z:
        return ET.fromstring(z.read("modelDescription.xml"))


class Instance:
    """An FMI 3 instance through fmpy, its log collected."""

    def __init__(self, path, folder):
        zipfile.ZipFile(path).extractall(folder)
        self.md = fmpy.read_model_description(str(path))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.log = []
        self.fmu = FMU3Slave(guid=self.md.guid, unzipDirectory=str(folder),
                             modelIdentifier=self.md.coSimulation.modelIdentifier,
                             instanceName="test")
        self.fmu.instantiate(loggingOn=True, logMessage=self._on_log)

    def _on_log(self, env, status, category, message):
        self.log.append((status, message.decode()))

    def status_of(self, call, *args):
        """The status of one fmpy call: 0 or the status fmpy raised."""
        try:
            call(*args)
        except FMICallException as exc:
            return exc.status
        return 0

    def init(self, **values):
        self.fmu.enterInitializationMode(startTime=0.0, stopTime=1.0)
        for name, value in values.items():
            setter = self.fmu.setInt32 if isinstance(value, int) else self.fmu.setFloat64
            setter([self.vr[name]], [value])
        self.fmu.exitInitializationMode()


@pytest.fixture
def inst(fmu3, tmp_path):
    made = Instance(fmu3, tmp_path / "x")
    yield made
    made.fmu.freeInstance()


def test_the_fmu_validates_in_fmpy_and_the_toolbox(fmu3):
    assert validate_fmu(str(fmu3)) == []
    messages, checkers = toolbox_errors(fmu3)
    assert messages == []
    assert len(checkers) >= 2
    assert checkers[0].compliant_with_version == "3.0"      # its FMI 3.0 XSD ran


def test_the_modelDescription_says_what_the_fmi2_one_says(fmus, fmu3):
    """Same variables and value references, units, ranges, starts, descriptions, units'
    exponents, default experiment and dependencies; FMI 3's names for the types, and the
    independent `time` FMI 3.0 requires after them."""
    md2, md3 = _md(fmus[0]), _md(fmu3)
    svs = md2.find("ModelVariables").findall("ScalarVariable")
    vars3 = list(md3.find("ModelVariables"))
    assert len(vars3) == len(svs) + 1
    assert (vars3[-1].tag, vars3[-1].get("name"), vars3[-1].get("causality"),
            vars3[-1].get("unit")) == ("Float64", "time", "independent", "s")
    names3 = {"Real": "Float64", "Integer": "Int32", "Boolean": "Boolean"}
    for sv, v3 in zip(svs, vars3):
        typed = sv[0]
        assert v3.tag == names3[typed.tag], sv.get("name")
        for key in ("name", "valueReference", "causality", "variability", "description"):
            assert v3.get(key) == sv.get(key), (sv.get("name"), key)
        for key in ("unit", "min", "max", "start"):
            assert v3.get(key) == typed.get(key), (sv.get("name"), key)
    units2 = {u.get("name"): u[0].attrib for u in md2.find("UnitDefinitions")}
    units3 = {u.get("name"): u[0].attrib for u in md3.find("UnitDefinitions")}
    assert units3 == units2
    assert md3.find("DefaultExperiment").attrib == md2.find("DefaultExperiment").attrib
    # FMI 2 names variables by index (from 1) in its ModelStructure, FMI 3 by value reference
    vr_of = {str(i): sv.get("valueReference") for i, sv in enumerate(svs, start=1)}
    outputs2 = md2.find("ModelStructure/Outputs")
    outputs3 = md3.findall("ModelStructure/Output")
    assert [vr_of[o.get("index")] for o in outputs2] == [o.get("valueReference") for o in outputs3]
    assert all(o.get("dependencies") == "" for o in outputs3)      # no direct feedthrough
    init2 = {vr_of[u.get("index")]: " ".join(vr_of[d] for d in u.get("dependencies").split())
             for u in md2.find("ModelStructure/InitialUnknowns")}
    init3 = {u.get("valueReference"): u.get("dependencies")
             for u in md3.findall("ModelStructure/InitialUnknown")}
    assert init3 == init2
    cs = md3.find("CoSimulation").attrib
    assert cs["canGetAndSetFMUState"] == cs["canSerializeFMUState"] == "true"
    assert cs["hasEventMode"] == "false"


@pytest.mark.parametrize("method", controller.METHODS)
def test_closed_loop_gives_the_fmi2_numbers_bit_for_bit(fmus, fmu3, method):
    """The project's fmpy master, each controller in closed loop with the (FMI 2) plant."""
    case = Case(method=method, stop_time=1.0)
    fmi2 = cosimulate(case, fmus[0], fmus[1])
    fmi3 = cosimulate(case, fmu3, fmus[1])
    assert np.array_equal(fmi2["u"], fmi3["u"])
    for name in fmi2.dtype.names:
        assert np.array_equal(fmi2[name], fmi3[name]), name
    assert np.ptp(fmi2["u"]) > 1.0                    # a loop that does something


def test_the_master_takes_the_fmi3_fmu_by_its_path(fmus, fmu3):
    made = FmuInstance(fmu3, "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS)
    try:
        assert isinstance(made, FmuInstance3) and not made.batched
    finally:
        made.close()
    with CoSimulation(Case(method="dtsmc", stop_time=0.2), fmu3, fmus[1]) as sim:
        sim.run(100)
        saved = sim.save()
        sim.run()
        first = sim.result()
        sim.restore(saved)
        sim.run()
        assert np.array_equal(sim.result()["u"], first["u"])    # the FMU state round trip


def test_fmpys_own_master_gives_the_same_outputs_as_for_fmi2(fmus, fmu3):
    """fmpy.simulate_fmu (its FMI 2 and FMI 3 code), the controller alone on fixed inputs."""
    kw = dict(stop_time=0.05, output_interval=1e-3, step_size=1e-3,
              start_values={"theta": 0.2, "omega": -0.1, "x": 0.05, "method": 2})
    r2 = fmpy.simulate_fmu(str(fmus[0]), **kw)
    r3 = fmpy.simulate_fmu(str(fmu3), **kw)
    for name in CONTROLLER_OUTPUTS:
        assert np.array_equal(r2[name], r3[name]), name
    assert np.ptp(r3["u"]) > 0


def test_calls_out_of_order_are_refused_with_fmi3Error_and_a_message(inst):
    fmu = inst.fmu
    assert inst.status_of(fmu.doStep, 0.0, 1e-3) == 3
    assert inst.log[-1] == (3, "fmi3DoStep is not allowed in state Instantiated: it is allowed "
                               "in StepMode (FMI 3.0 co-simulation)")
    assert inst.status_of(fmu.getFloat64, [inst.vr["u"]]) == 3      # no get before init
    assert "fmi3GetFloat64 is not allowed in state Instantiated" in inst.log[-1][1]
    assert inst.status_of(fmu.exitInitializationMode) == 3
    assert inst.status_of(fmu.enterEventMode) == 3
    assert "this FMU allows it in no state" in inst.log[-1][1]
    inst.init(method=2)
    assert inst.status_of(fmu.enterInitializationMode) == 3
    assert "in state StepMode: it is allowed in Instantiated" in inst.log[-1][1]
    fmu.doStep(0.0, 1e-3)
    fmu.terminate()
    assert inst.status_of(fmu.doStep, 1e-3, 1e-3) == 3
    assert "in state Terminated" in inst.log[-1][1]
    assert inst.status_of(fmu.setFloat64, [inst.vr["theta"]], [0.1]) == 3
    logged = len(inst.log)
    fmu.reset()                                     # back to Instantiated: it runs again
    inst.init(method=4)
    fmu.doStep(0.0, 1e-3)
    assert np.isfinite(fmu.getFloat64([inst.vr["u"]])[0])
    assert all(s < 3 for s, _ in inst.log[logged:])


def test_every_call_of_the_table_is_an_fmi3_call_and_every_fmi3_call_is_in_it():
    functions = {name for _, name, _ in build.fmi3_functions()}
    by_hand = {"fmi3GetVersion", "fmi3InstantiateModelExchange", "fmi3InstantiateCoSimulation",
               "fmi3InstantiateScheduledExecution"}
    assert set(STATES.CALLS) == functions - by_hand
    for call, states in STATES.ALLOWED.items():
        assert set(states) <= set(STATES.STATES), call
    for call, moves in STATES.TRANSITIONS.items():
        for before, after in moves.items():
            assert before in STATES.ALLOWED[call] and after in STATES.STATES, (call, before)
    assert STATES.allowed_in("fmi3DoStep") == ("StepMode",)


def test_a_bad_parameter_fails_exit_initialization_with_fmi3Error(inst):
    fmu = inst.fmu
    fmu.enterInitializationMode()
    fmu.setInt32([inst.vr["gains"]], [0])
    fmu.setFloat64([inst.vr["K"]], [-1.0])
    assert inst.status_of(fmu.exitInitializationMode) == 3
    assert any(s == 3 and "parameter K=-1.0 is not allowed" in m for s, m in inst.log)
    # the instance stays in InitializationMode (a failed call moves no state): every step
    # is refused; fmi3Reset makes it usable again
    assert inst.status_of(fmu.doStep, 0.0, 1e-3) == 3
    assert "fmi3DoStep is not allowed in state InitializationMode" in inst.log[-1][1]
    fmu.reset()
    inst.init(method=1)
    fmu.doStep(0.0, 1e-3)


def test_what_a_host_may_not_set_or_get_is_refused_and_nothing_changes(inst):
    fmu, vr = inst.fmu, inst.vr
    inst.init(method=2)
    k = fmu.getFloat64([vr["K"]])[0]
    assert k == 64.0                                   # reads back the preset that runs
    # K is tunable, but gains = 1 runs the preset: refused, as in the FMI 2 FMU
    assert inst.status_of(fmu.setFloat64, [vr["K"]], [1.0]) == 3
    assert "K is tunable only with gains = 0" in inst.log[-1][1]
    assert fmu.getFloat64([vr["K"]])[0] == k
    gamma1 = fmu.getFloat64([vr["gamma1"]])[0]
    assert inst.status_of(fmu.setFloat64, [vr["gamma1"]], [0.5]) == 3
    assert "gamma1 (value reference" in inst.log[-1][1] and \
        "fixed parameter" in inst.log[-1][1]
    assert fmu.getFloat64([vr["gamma1"]])[0] == gamma1
    assert inst.status_of(fmu.setFloat64, [vr["u"]], [5.0]) == 3
    assert "is an output" in inst.log[-1][1]
    assert inst.status_of(fmu.getFloat64, [999]) == 3
    assert "value reference 999 is unknown" in inst.log[-1][1]
    assert inst.status_of(fmu.getInt32, [vr["u"]]) == 3
    assert "use fmi3GetFloat64" in inst.log[-1][1]
    # nothing above was fatal: the instance steps on
    fmu.setFloat64([vr["theta"]], [0.1])
    fmu.doStep(0.0, 1e-3)
    assert np.isfinite(fmu.getFloat64([vr["u"]])[0])


def test_no_exception_reaches_pythonfmu3_garbage_state_and_nan_input(inst):
    fmu, vr = inst.fmu, inst.vr
    inst.init(method=4)
    fmu.doStep(0.0, 1e-3)
    before = fmu.getFloat64([vr["u"]])[0]
    garbage = fmu.deserializeFMUState(b"not a state")
    assert inst.status_of(fmu.setFMUState, garbage) == 3      # an error, not fmi3Fatal
    assert "the state is not a state of this FMU" in inst.log[-1][1]
    fmu.freeFMUState(garbage)
    state = fmu.getFMUState()
    fmu.setFMUState(state)
    fmu.freeFMUState(state)
    assert fmu.getFloat64([vr["u"]])[0] == before
    assert inst.status_of(fmu.doStep, 1e-3, -1.0) == 3
    assert "is not allowed: t and h must be finite, h >= 0" in inst.log[-1][1]
    fmu.setFloat64([vr["theta"]], [float("nan")])
    assert inst.status_of(fmu.doStep, 1e-3, 1e-3) == 2            # discard: u = 0, latched
    assert fmu.getFloat64([vr["u"]])[0] == 0.0 and fmu.getBoolean([vr["fault"]])[0]
    assert all(s < 4 for s, _ in inst.log)


@pytest.fixture(scope="module")
def c_host(tmp_path_factory):
    cc = shutil.which("gcc") or shutil.which("cc")
    assert cc, "the C-host tests need gcc"
    out = tmp_path_factory.mktemp("fmi3host") / "fmi3_host"
    subprocess.run([cc, "-O1", "-Wall", "-Werror", "-o", str(out),
                    str(Path(__file__).parent / "c_host" / "fmi3_host.c"), "-ldl", "-lm"],
                   check=True)
    return out


@pytest.mark.gcc
def test_a_c_host_without_python_runs_it_like_fmpy(fmu3, c_host, tmp_path):
    folder = tmp_path / "fmu"
    zipfile.ZipFile(fmu3).extractall(folder)
    binary = folder / "binaries" / "x86_64-linux" / "CartPoleController.so"
    assert "libpython" not in subprocess.run(["ldd", str(binary)], capture_output=True,
                                             text=True).stdout
    md = fmpy.read_model_description(str(fmu3))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    n, h = 200, 1e-3
    out = tmp_path / "u.csv"
    p = subprocess.run([str(c_host), str(folder), md.guid, str(n), repr(h), "4", str(out),
                        *(str(vr[k]) for k in ("method", "theta", "omega", "x", "v", "u"))],
                       env=BARE_ENV, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "after terminate: fmi3DoStep=3" in p.stderr
    got = np.loadtxt(out, delimiter=",", skiprows=1)
    # the same inputs through fmpy in this (Python) process
    ref = Instance(fmu3, tmp_path / "ref")
    try:
        ref.init(method=4)
        for k in range(n):
            t = k * h
            ref.fmu.setFloat64([vr["theta"], vr["omega"], vr["x"], vr["v"]],
                               [0.1 * np.cos(t), -0.1 * np.sin(t), 0.05 * t, 0.05])
            ref.fmu.doStep(t, h)
            assert ref.fmu.getFloat64([vr["u"]])[0] == got[k, 1], k
    finally:
        ref.fmu.freeInstance()
    bad = subprocess.run([str(c_host), str(folder), "{not-the-token}", "1", "0.001", "4",
                          str(out), "0", "0", "1", "2", "3", "4"], env=BARE_ENV,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "is not this FMU's" in bad.stderr


EXIT_SCRIPT = """
import ctypes, sys
from cartpole.cosim.master import CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, FmuInstance
ctrl = FmuInstance(sys.argv[1], "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS)
ctrl.initialize({}, 0.0, 1.0)
for k in range(5):
    ctrl.step(k * 1e-3, 1e-3)
handler = ctypes.CDLL(sys.argv[2])
dll = ctrl.fmu.dll
assert handler.arm(ctypes.cast(dll.fmi3Terminate, ctypes.c_void_p),
                   ctypes.cast(dll.fmi3FreeInstance, ctypes.c_void_p),
                   ctypes.c_void_p(ctrl.component))
"""


@pytest.mark.gcc
def test_terminate_after_python_is_finalized_is_an_error_not_a_crash(fmu3, tmp_path):
    """The exit guard: a host's exit handler calling fmi3Terminate/fmi3FreeInstance after
    Py_Finalize gets fmi3Error and nothing, not a segfault in pythonfmu3."""
    cc = shutil.which("gcc") or shutil.which("cc")
    handler = tmp_path / "exit_handler.so"
    subprocess.run([cc, "-O1", "-Wall", "-Werror", "-shared", "-fPIC", "-o", str(handler),
                    str(Path(__file__).parent / "c_host" / "exit_handler.c")], check=True)
    p = subprocess.run([sys.executable, "-c", EXIT_SCRIPT, str(fmu3), str(handler)],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stderr.count("exit-handler: fmi2Terminate=3") == 1, p.stderr[-2000:]


def test_the_ssp_writer_takes_any_pair(fmus, fmu3, tmp_path):
    """build_ssp of the FMI 3 controller with another plant (here the FMI 2 one): the SSD
    names both, and the controller it bundles is the FMI 3 FMU."""
    ssp = build.build_ssp({"CartPoleController": fmu3, "CartPolePlant": fmus[1]}, tmp_path)
    with zipfile.ZipFile(ssp) as z:
        assert z.read("resources/CartPoleController.fmu") == fmu3.read_bytes()
        ssd = ET.fromstring(z.read("SystemStructure.ssd"))
    ns = {"ssd": build.SSD_NS}
    assert {c.get("name") for c in ssd.iterfind(".//ssd:Component", ns)} == {"controller",
                                                                             "plant"}
    assert len(list(ssd.iterfind(".//ssd:Connection", ns))) == len(interface.connections())


def test_the_fmi3_ssp_bundles_the_fmi3_pair_and_our_master_runs_it(fmus, fmu3, tmp_path):
    """dist/fmi3/CartPole.ssp: the FMI 3.0 controller and the native FMI 3.0 plant, every
    connection of plant/interface.py, parameter sets whose every name is a parameter of its
    component; the two FMUs taken out of it run in the project's master and give the FMI 2.0
    pair's numbers bit for bit (the native plant is the Python plant's twin)."""
    ssp = fmus[0].parent / build.FMI3_DIR / "CartPole.ssp"
    ns = {"ssd": build.SSD_NS}
    with zipfile.ZipFile(ssp) as z:
        ssd = ET.fromstring(z.read("SystemStructure.ssd"))
        sources = {c.get("name"): c.get("source") for c in ssd.iterfind(".//ssd:Component", ns)}
        assert sources == {"controller": "resources/CartPoleController.fmu",
                           "plant": "resources/CartPolePlantNative3.fmu"}
        assert z.read(sources["controller"]) == fmu3.read_bytes()
        assert z.read(sources["plant"]) == (fmus[0].parent / "CartPolePlantNative3.fmu"
                                            ).read_bytes()
        paths = {}
        for comp, source in sources.items():
            paths[comp] = tmp_path / Path(source).name
            paths[comp].write_bytes(z.read(source))
        ssvs = {n: ET.fromstring(z.read(n)) for n in z.namelist() if n.endswith(".ssv")}
    connections = {(c.get("startElement"), c.get("startConnector"), c.get("endElement"),
                    c.get("endConnector")) for c in ssd.iterfind(".//ssd:Connection", ns)}
    assert connections == set(interface.connections())
    params = {}
    for comp, path in paths.items():
        md = _md(path)
        assert md.get("fmiVersion") == "3.0", comp
        params[comp] = {v.get("name") for v in md.find("ModelVariables")
                        if v.get("causality") == "parameter"}
    bound = {b.get("source") for b in ssd.iterfind(".//ssd:ParameterBinding", ns)}
    assert bound and bound <= {f"resources/{Path(n).name}" for n in ssvs}
    for name, ssv in ssvs.items():
        names = {p.get("name") for p in ssv.iter() if p.tag.endswith("}Parameter")}
        comp = "controller" if Path(name).stem in controller.METHODS else "plant"
        assert names and names <= params[comp], (name, names - params[comp])
    case = Case(method="astdtsmc", stop_time=1.0)
    fmi3 = cosimulate(case, paths["controller"], paths["plant"])
    fmi2 = cosimulate(case, fmus[0], fmus[1])
    for name in fmi2.dtype.names:
        assert np.array_equal(fmi2[name], fmi3[name]), name
    assert np.ptp(fmi3["u"]) > 1.0

def test_a_tunable_gain_reaches_the_running_law_and_a_bad_one_is_refused(fmu3):
    """As in the FMI 2 FMU (tests/fmus/test_tunable.py): fmi3SetFloat64 of a tunable gain in
    StepMode runs from the next step, the law's state kept; one out of range is fmi3Error
    with the value and the rule logged, and nothing changes."""
    def make():
        c = FmuInstance(fmu3, "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS)
        c.initialize(controller.fmu_parameters(controller.preset("astdtsmc")), 0.0, 10.0)
        return c

    tuned, twin = make(), make()
    try:
        assert _steps(tuned, 20) == _steps(twin, 20)
        vr = tuned.vars["L1"].valueReference
        tuned.fmu.setFloat64([vr], [80.0])
        assert tuned.fmu.getFloat64([vr]) == [80.0]
        after, untouched = _steps(tuned, 5, 0.02), _steps(twin, 5, 0.02)
        law = controller.make_controller(controller.preset("astdtsmc"))
        for k in range(20):
            law.step(0.05 - 0.001 * k, -0.2, 0.0, 0.0)
        controller.retune(law, L1=80.0)
        assert after[0] != untouched[0]
        assert after[0] == pytest.approx(law.step(0.05, -0.2, 0.0, 0.0), rel=1e-12)
        with pytest.raises(FMICallException):
            tuned.fmu.setFloat64([vr], [-1.0])
        assert any("fmi3SetFloat64: parameter L1=-1.0 is not allowed: it must be > 0" in m
                   for m in tuned.log), list(tuned.log)
        assert tuned.fmu.getFloat64([vr]) == [80.0]
    finally:
        tuned.close()
        twin.close()

def test_a_step_that_does_not_begin_where_the_last_ended_is_refused(fmu3):
    """FMI 3.0 as FMI 2.0: fmi3DoStep's currentCommunicationPoint is where the last step
    ended (the first: where it begins), within fmi_states' tolerance; else fmi3Error with
    the expected time, and the instance steps on from where it was. A restored FMU state
    brings its time back."""
    c = FmuInstance(fmu3, "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS)
    try:
        c.initialize(controller.fmu_parameters(controller.preset("astdtsmc")), 0.0, 10.0)
        c.step(0.0, 1e-3)
        state = c.fmu.getFMUState()
        c.step(1e-3, 1e-3)
        for t in (1e-3, 0.5, 2.5e-3):            # repeated, skipped, half a step off
            with pytest.raises(FMICallException):
                c.fmu.doStep(t, 1e-3)
            assert "currentCommunicationPoint must be 0.002" in c.log[-1], list(c.log)
        c.step(2e-3 + 1e-15, 1e-3)               # a master's rounding is no jump
        c.fmu.setFMUState(state)
        c.step(1e-3, 1e-3)
        c.fmu.freeFMUState(state)
    finally:
        c.close()

def test_the_documentation_page_renders_the_state_table(fmu3):
    with zipfile.ZipFile(fmu3) as z:
        page = z.read("documentation/index.html").decode()
        deps = z.read("documentation/externalDependencies.txt").decode()
    for call in STATES.CALLS:
        assert f"<code>{call}</code>" in page
    assert "FMI 3.0 co-simulation" in page and "pythonfmu3 0.3.4" in deps
    assert METADATA.EXTERNAL_DEPENDENCIES_FMI3 == deps


def test_the_hil_master_runs_it_like_the_fmi2_fmu(fmus, fmu3, tmp_path):
    """`cartpole hil` on the simulated rig with the virtual clock: the same log, row for row."""
    logs = {}
    for name, path in (("fmi2", fmus[0]), ("fmi3", fmu3)):
        log = tmp_path / f"{name}.csv"
        p = subprocess.run([sys.executable, "-m", "cartpole", "hil", "--clock", "virtual",
                            "--stop-time", "0.5", "--no-plots", "--controller-fmu", str(path),
                            "--log", str(log), "--summary", str(tmp_path / f"{name}.json")],
                           capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert p.returncode == 0, p.stderr[-2000:]
        logs[name] = log.read_bytes()
    assert logs["fmi2"] == logs["fmi3"] and logs["fmi3"].count(b"\n") > 100


def test_libcosim_is_refused_an_fmi3_fmu_with_a_message_not_a_crash(fmus, fmu3):
    from cartpole.cosim.engines import run_libcosim
    from cartpole.errors import InvalidValueError

    with pytest.raises(InvalidValueError, match=r"libcosim runs FMI 2\.0 FMUs only: .*"
                                                r"CartPoleController\.fmu is FMI 3\.0"):
        run_libcosim(Case(stop_time=0.01), fmu3, fmus[1])


def test_an_error_is_an_error_whatever_categories_the_host_logs(inst):
    """fmi3SetDebugLogging with one category: the other messages are not shown, but an
    error still reaches the host and still makes the call's status."""
    fmu = inst.fmu
    fmu.setDebugLogging(True, ["logAll"])
    fmu.enterInitializationMode()
    fmu.setInt32([inst.vr["gains"]], [0])
    fmu.setFloat64([inst.vr["K"]], [-1.0])
    assert inst.status_of(fmu.exitInitializationMode) == 3
    assert any(s == 3 and "parameter K=-1.0" in m for s, m in inst.log)


def test_no_fmi3_ssp_without_the_native_fmi3_plant(fmu3, tmp_path, capsys):
    """build_ssp3 of a folder with the FMI 3 controller and no native FMI 3 plant: no SSP,
    and a warning naming the missing file."""
    (tmp_path / build.FMI3_DIR).mkdir()
    shutil.copyfile(fmu3, tmp_path / build.FMI3_DIR / "CartPoleController.fmu")
    assert build.build_ssp3(tmp_path) is None
    assert "CartPolePlantNative3.fmu not built" in capsys.readouterr().out
    assert not (tmp_path / build.FMI3_DIR / "CartPole.ssp").exists()


GUARD_SCRIPT = """
import json, sys
from pythonfmu3 import Fmi3Slave, Fmi3Status
from cartpole.cosim.master import CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, FmuInstance

held = FmuInstance(sys.argv[1], "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS)
# the slave class and its fmu_support as the FMU loaded them
for module in list(sys.modules.values()):
    for obj in list(vars(module).values()):
        if isinstance(obj, type) and issubclass(obj, Fmi3Slave) and \\
                obj.__name__ == "CartPoleController" and obj.__module__.endswith(".slave"):
            cls, support = obj, sys.modules[obj.__module__.rsplit(".", 1)[0] + ".fmu_support"]


def boom(name):
    def method(self, *args):
        raise RuntimeError(f"boom in {name}")
    return method


Boom = type("Boom", (cls,), {n: boom(n) for n in support.CALLBACKS})
slave = Boom(instance_name="guard", resources=None)
slave._start_pending = False        # do_step alone (its first call runs setup_experiment)
ARGS = {"do_step": (0.0, 1e-3), "set_time": (0.0,), "_set_fmu_state": ({},),
        "setup_experiment": (0.0,), "update_discrete_states": ()}
calls = {}
for n in support.CALLBACKS:
    args = ARGS.get(n, (([0], [1.0]) if n.startswith("set_") else ([0],))
                    if n.split("_")[0] in ("get", "set") and "number" not in n
                    and "continuous" not in n and "event" not in n and "nominal" not in n
                    else ())
    call = support._CALLS.get(n)
    allowed = support.states.allowed_in(call) if call else ("Instantiated",)
    slave._state = allowed[0] if allowed else "StepMode"   # where the table allows it
    before = len(slave.log_queue)
    result = getattr(slave, n)(*args)
    errors = [m.msg for m in slave.log_queue[before:] if m.status == Fmi3Status.error]
    status = getattr(result, "status", None)
    calls[n] = [repr(result) if status is None else f"status {int(status)}", errors,
                None if allowed else support.states.refusal(call, "StepMode")]
print(json.dumps({"callbacks": list(support.CALLBACKS), "calls": calls}))
"""


def test_every_method_pythonfmu3_calls_turns_an_exception_into_a_logged_error(fmu3):
    """The guard covers every method pythonfmu3's binary calls on a slave (read from the
    sources it ships in the FMU): an exception in any returns a neutral value with the
    error logged, never reaching pythonfmu3 (which would return fmi3Fatal)."""
    import json
    import re

    with zipfile.ZipFile(fmu3) as z:
        cpp = z.read("sources/src/pythonfmu/PySlaveInstance.cpp").decode()
    called = set(re.findall(r'PyObject_CallMethod\(pInstance_, "(\w+)"', cpp))
    p = subprocess.run([sys.executable, "-c", GUARD_SCRIPT, str(fmu3)], capture_output=True,
                       text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    # the log queue's getter only hands over a list
    assert set(got["callbacks"]) == called - {"_get_log_queue"}
    for call, (result, errors, refusal) in got["calls"].items():
        # a call the table allows in no state never reaches the method: the refusal
        # the FMI call, the exception's text, never its class
        if refusal:
            assert errors == [refusal], (call, errors)
        else:
            assert len(errors) == 1 and f"failed inside the FMU: boom in {call}; the instance " \
                "can no longer be trusted" in errors[0] and "RuntimeError" not in errors[0], \
                (call, errors)
        expected = {"do_step": "status 3", "_get_fmu_state": "{'invalid': True}",
                    "get_float64": "[0.0]", "get_int32": "[0]", "get_int64": "[0]",
                    "get_boolean": "[False]", "get_string": "['']",
                    "get_uint64": "[c_ulong(0)]", "get_number_of_event_indicators": "0",
                    "get_number_of_continuous_states": "0", "get_continuous_states": "[]",
                    "get_continuous_state_derivatives": "[]", "get_event_indicators": "[]",
                    "get_nominals_of_continuous_states": "[]"}.get(call, "None")
        assert result == expected, (call, result)


MEMORY_SCRIPT = """
import gc, sys
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi3 import FMU3Slave

path, n = sys.argv[1], int(sys.argv[2])
md = read_model_description(path)
fmu = FMU3Slave(guid=md.guid, unzipDirectory=extract(path),
                modelIdentifier=md.coSimulation.modelIdentifier, instanceName="memory")


def rss():
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith("RssAnon:"))


def refused(k):                       # each logs an error in Python (unknown reference)
    for i in range(k):
        try:
            fmu.getFloat64([999])
        except FMICallException:
            pass


def cycle():
    fmu.instantiate(logMessage=lambda *a: None)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    fmu.doStep(0.0, 1e-3)
    fmu.terminate()
    fmu.fmi3FreeInstance(fmu.component)


for _ in range(300):
    cycle()
fmu.instantiate(logMessage=lambda *a: None)
fmu.enterInitializationMode()
refused(2000)
gc.collect()
a = rss()
refused(n)
gc.collect()
b = rss()
fmu.fmi3FreeInstance(fmu.component)
for _ in range(100):
    cycle()
gc.collect()
c = rss()
for _ in range(3000):
    cycle()
gc.collect()
print(b - a, rss() - c)
"""


def test_logged_messages_and_instantiations_do_not_pile_up_in_memory(fmu3):
    """pythonfmu3 keeps a reference to every field of every message it reads and to the
    resources folder it puts on sys.path at each instantiation; the adapter gives them
    back. 20000 refused calls (each logs an error): less than 1 MiB; 3000 instantiations
    (each logs its effective parameters): less than 2 MiB, where pythonfmu3 alone keeps
    about 3 MB (anonymous resident memory after a warm-up; Python takes memory in 1 MiB
    arenas, hence the long runs)."""
    n = 20000
    p = subprocess.run([sys.executable, "-c", MEMORY_SCRIPT, str(fmu3), str(n)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    messages, instantiations = map(int, p.stdout.split())
    assert messages < 1 << 20, f"{messages / n:.0f} bytes per logged error"
    assert instantiations < 2 << 20, f"{instantiations / 3000:.0f} bytes per instantiation"


def test_the_masters_and_build_agree_where_the_fmi3_fmus_lie(fmu3):
    from cartpole.cosim import paths

    assert paths.FMI3_DIR == build.FMI3_DIR == fmu3.parent.name
    assert f"FMI 3.0: {paths.DIST / paths.FMI3_DIR / fmu3.name}" in paths.default_help("controller")


def test_without_the_shim_python_checks_the_same_table(fmu3, tmp_path):
    """pythonfmu3's own binary (what a host gets where the shim is not, e.g. x86_64-windows):
    the adapter refuses the calls that reach Python with the table's message; fmi3DoStep
    returns fmi3Error. (pythonfmu3 returns fmi3OK from the other calls, the error logged.)"""
    folder = tmp_path / "bare"
    zipfile.ZipFile(fmu3).extractall(folder)
    binaries = folder / "binaries" / "x86_64-linux"
    shutil.copyfile(binaries / "pythonfmu3-export.so", binaries / "CartPoleController.so")
    inst = Instance.__new__(Instance)
    inst.md = fmpy.read_model_description(str(fmu3))
    inst.vr = {v.name: v.valueReference for v in inst.md.modelVariables}
    inst.log = []
    inst.fmu = FMU3Slave(guid=inst.md.guid, unzipDirectory=str(folder),
                         modelIdentifier="CartPoleController", instanceName="bare")
    inst.fmu.instantiate(loggingOn=True, logMessage=inst._on_log)
    try:
        assert inst.status_of(inst.fmu.doStep, 0.0, 1e-3) == 3
        assert inst.log[-1] == (3, STATES.refusal("fmi3DoStep", "Instantiated"))
        inst.fmu.getFloat64([inst.vr["u"]])
        assert inst.log[-1] == (3, STATES.refusal("fmi3GetFloat64", "Instantiated"))
        inst.init(method=2)
        inst.fmu.doStep(0.0, 1e-3)
        inst.fmu.terminate()
        assert inst.status_of(inst.fmu.doStep, 1e-3, 1e-3) == 3
        assert inst.log[-1] == (3, STATES.refusal("fmi3DoStep", "Terminated"))
    finally:
        inst.fmu.freeInstance()
