"""Memory in a long-lived host: instantiating and freeing an FMU holds the process's memory
flat within 1 MB per 1000 cycles, also when the host never freed the states it took, and
having it refuse 5000 calls (each logs an error) adds nothing.

pythonfmu 0.7.0 alone keeps about 20 KB per instantiation (a class made anew, a sys.path
entry) and every logged message for good; see ``fmu_support.settle_instantiation`` and
``Slave._release_read_messages``. What is left is findClass's list and three short byte
strings per instantiation, about 270 bytes. Each case runs in a fresh process and measures
anonymous resident memory after a warm-up (the allocator's first pools and caches are not a
leak), over 3000 cycles: Python's allocator takes memory in 1 MiB arenas, so a shorter run
measures where the next arena happens to start more than the rate.
"""
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = """
import gc, json, math, os, sys
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave

path, mode, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
md = read_model_description(path)
fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path),
                modelIdentifier=md.coSimulation.modelIdentifier, instanceName="memory")


def rss():
    # anonymous resident memory [bytes]: not the library code pages touched on the way
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith("RssAnon:"))


def start():
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()


def cycle():                 # without fmpy's freeInstance, which also unloads the library
    start()
    fmu.doStep(0.0, 1e-3)
    fmu.terminate()
    fmu.fmi2FreeInstance(fmu.component)


def states_left():            # the host frees the instance, not its states: the FMU does
    start()
    for _ in range(10):
        fmu.getFMUstate()
    fmu.fmi2FreeInstance(fmu.component)


def refused():
    try:
        fmu.doStep(math.nan, 1e-3)
    except FMICallException as exc:
        assert exc.status == 3, exc.status
    else:
        raise AssertionError("doStep(nan) was accepted")


if mode == "errors":
    start()
step = {"instances": cycle, "states": states_left, "errors": refused}[mode]
for _ in range(100):
    step()
gc.collect()
entry = next(m for name, m in sys.modules.items()
             if name.startswith(("cartpole_controller_", "cartpole_plant_")) and "_lib" not in name)
before = rss(), list(sys.path), sys.getrefcount(vars(entry))
for _ in range(n):
    step()
gc.collect()
after = rss(), list(sys.path), sys.getrefcount(vars(entry))
print(json.dumps({"rss_growth": after[0] - before[0], "sys_path_same": after[1] == before[1],
                  "dict_refs": [before[2], after[2]]}))
"""


def _measure(fmu, mode, n):
    p = subprocess.run([sys.executable, "-c", textwrap.dedent(SCRIPT), str(fmu), mode, str(n)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("which", [0, 1], ids=["controller", "plant"])
def test_instantiate_free_cycles_hold_memory_flat_within_1mb_per_1000(fmus, which):
    got = _measure(fmus[which], "instances", 3000)
    assert got["rss_growth"] / 3 < 1 << 20, got           # the bound: 1 MB per 1000
    assert got["sys_path_same"], got
    assert got["dict_refs"][0] == got["dict_refs"][1], got  # neither leaked nor over-released


def test_states_a_host_never_freed_are_freed_with_the_instance(fmus):
    got = _measure(fmus[0], "states", 3000)
    assert got["rss_growth"] / 3 < 1 << 20, got           # without: 15 MB per 1000


@pytest.mark.parametrize("which", [0, 1], ids=["controller", "plant"])
def test_5000_refused_calls_hold_memory_flat(fmus, which):
    got = _measure(fmus[which], "errors", 5000)
    assert got["rss_growth"] < 256 << 10, got


if __name__ == "__main__":
    # docs/explanation/fmu-internals.md's figures: python tests/fmus/test_fmu_memory.py [DIR with both FMUs, default dist]
    folder = Path(sys.argv[1] if len(sys.argv) > 1 else ROOT / "dist")
    for name in ("CartPoleController", "CartPolePlant"):
        fmu = folder / f"{name}.fmu"
        per_1000 = _measure(fmu, "instances", 3000)["rss_growth"] / 3e6
        states = _measure(fmu, "states", 3000)["rss_growth"] / 3e6
        errors = _measure(fmu, "errors", 5000)["rss_growth"] / 1e6
        print(f"{name}: {per_1000:.2f} MB per 1000 cycles; with 10 states left per instance "
              f"{states:.2f}; 5000 refused calls {errors:.2f} MB")
