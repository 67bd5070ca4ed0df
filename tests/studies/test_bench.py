"""The benchmark command runs every row and writes the JSON the issue names (no timing asserted)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.libcosim            # one of the engines bench compares


def test_bench_writes_every_row_and_ratio(fmus, tmp_path):
    out = tmp_path / "bench.json"
    page = tmp_path / "docs" / "bench.md"
    p = subprocess.run([sys.executable, "-m", "cartpole", "bench", "--stop-time", "0.2",
                        "--repeat", "1", "--rss-stop-time", "1", "--json", str(out),
                        "--page", str(page),
                        "--controller-fmu", str(fmus[0]), "--plant-fmu", str(fmus[1])],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stderr
    fig = json.loads(out.read_text())
    assert set(fig["us_per_step"]) >= {"inprocess", "fmpy", "fmpy_first", "fmpy_standard",
                                       "ssp", "libcosim", "controller_fmu", "plant_fmu"}
    assert set(fig["ratios"]) >= {"b_over_a", "b_standard_over_a", "c_over_b", "d_over_b"}
    assert all(v > 0 for v in fig["us_per_step"].values())
    us, r = fig["us_per_step"], fig["ratios"]
    # The results page names the command and the machine, and holds the JSON's figures.
    text = page.read_text()
    assert text.startswith("<!-- written by: cartpole bench --stop-time 0.2 --repeat 1 "
                           "--rss-stop-time 1, on ")
    assert f"| {us['fmpy']:.2f} |" in text and f"b/a = {r['b_over_a']:.2f} " in text
    # Two FMUs behind FMI cost more per step than the same loop in-process, and the stepping
    # alone less than the whole run (which extracts and instantiates both FMUs), on each path.
    assert r["b_over_a"] > 1 and us["fmpy_stepping"] < us["fmpy"]
    assert r["b_standard_over_a"] > 1 and us["fmpy_standard_stepping"] < us["fmpy_standard"]
    assert r["b_standard_over_a"] == pytest.approx(us["fmpy_standard"] / us["inprocess"])
    # b is the path cartpole simulate runs: the shim's batched call on these FMUs.
    assert fig["fmpy_path"] == "batched"
    # What the command prints is what the JSON holds.
    assert (f"b/a = {r['b_over_a']:.2f} (stepping only {r['b_stepping_over_a']:.2f}; b is what "
            "cartpole simulate and reproduce run: here the batched path, one cartpole_doStepIO "
            f"per FMU and step), c/b = {r['c_over_b']:.2f}, d/b = {r['d_over_b']:.2f}"
            ) in p.stdout
    assert (f"standard calls (fmi2SetReal, fmi2DoStep, fmi2GetReal per FMU and step): "
            f"b/a = {r['b_standard_over_a']:.2f} (stepping only "
            f"{r['b_standard_stepping_over_a']:.2f})") in p.stdout
    for name, value in us.items():
        assert f"{value:8.2f} us/step" in p.stdout, name
    # Which run b is, and the first run in a fresh process beside it: the JSON's figures.
    rc, cpu = fig["cpu_ratios"], fig["cpu_us_per_step"]
    assert rc["b_over_a"] == pytest.approx(cpu["fmpy"] / cpu["inprocess"]) and rc["b_over_a"] > 1
    assert cpu["fmpy_stepping"] < cpu["fmpy"]
    assert (f"on this process's CPU time (what other processes' load inflates least): b/a = "
            f"{rc['b_over_a']:.2f} (stepping only {rc['b_stepping_over_a']:.2f}), standard calls "
            f"b/a = {rc['b_standard_over_a']:.2f} (stepping only "
            f"{rc['b_standard_stepping_over_a']:.2f})") in p.stdout
    setup = fig["setup_ms"]
    assert fig["b_over_a_uses"] == "fmpy"
    assert r["b_first_over_a"] == pytest.approx(us["fmpy_first"] / us["inprocess"])
    # Set-up is whole less stepping run by run: positive, and a first run's includes
    # checking and extracting both files, which a later run's does not.
    assert 0 < setup["later"] < setup["first"]
    assert (f"b is a later run in the process (each FMU file checked and extracted once per "
            f"process): {setup['later']:.1f} ms beside the stepping; the first run in a fresh "
            f"process (checking, extracting, loading the slaves) {setup['first']:.1f} ms, "
            f"b/a = {r['b_first_over_a']:.2f}") in p.stdout
    assert us["fmpy_first"] > us["fmpy"]
    assert 10 < fig["peak_rss_mb_600s"] < 1000 and fig["wall_s_10s_astdtsmc"] > 0
    assert "(d) libcosim" in p.stdout and "peak RSS" in p.stdout
    # Where a step goes, on each path: each figure printed is the JSON's, and they add up.
    share = fig["step_share_us"]
    assert set(share) == {"batched", "standard"}
    for way, parts in share.items():
        for name in ("controller", "plant"):
            s = parts[name]
            calls = ("cartpole_doStepIO {s[step_io]:.2f} us" if way == "batched" else
                     "fmi2SetReal {s[set]:.2f} + fmi2DoStep {s[do_step]:.2f} + "
                     "fmi2GetReal {s[get]:.2f} us").format(s=s)
            inner = s["step_io"] if way == "batched" else s["do_step"]
            assert 0 < s["python"] < inner                 # Python runs inside the call
            assert s["fmi"] + s["python"] == pytest.approx(
                s["step_io"] if way == "batched" else s["set"] + s["do_step"] + s["get"])
            assert (f"{name:10s} {calls}: {s['python']:.2f} us in Python (do_step), "
                    f"{s['fmi']:.2f} us in the FMI layer") in p.stdout, (way, name)
        loop = parts["closed_loop"]
        assert loop["python"] == pytest.approx(parts["controller"]["python"]
                                               + parts["plant"]["python"])
        assert f"where a step through the FMUs goes, {way} (" in p.stdout
        assert (f"both: {loop['python']:.2f} us in Python ({loop['python_fraction']:.0%}), "
                f"{loop['fmi']:.2f} us in the FMI layer ({loop['fmi_fraction']:.0%}"
                ) in p.stdout, way


def test_bench_puts_the_native_plant_beside_the_python_plant(tmp_path):
    """`bench --plants-only`: every figure for both plants from one run, the page and the JSON
    agreeing, the closed loops equal bit for bit (no timing asserted but that a step of the
    plant alone in C costs less than in Python, by any load)."""
    dist = ROOT / "dist"
    fmus = [dist / n for n in ("CartPoleController.fmu", "CartPolePlant.fmu",
                               "CartPolePlantNative.fmu")]
    if not all(f.is_file() for f in fmus):
        pytest.fail("build the FMUs first: python build.py")
    out, page = tmp_path / "bench.json", tmp_path / "docs" / "bench.md"
    p = subprocess.run([sys.executable, "-m", "cartpole", "bench", "--plants-only",
                        "--stop-time", "2.5", "--repeat", "1", "--study-runs", "2",
                        "--json", str(out), "--page", str(page),
                        "--controller-fmu", str(fmus[0]), "--plant-fmu", str(fmus[1]),
                        "--native-plant-fmu", str(fmus[2])],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stderr
    fig = json.loads(out.read_text())["plants"]
    assert fig["bit_for_bit"] is True
    keys = {"us_per_step", "cpu_us_per_step", "stepping_us_per_step", "plant_alone_us_per_step",
            "wall_s_10s_astdtsmc", "study_runs_per_s"}
    for label in ("python", "native"):
        assert set(fig["plants"][label]) == keys
        assert all(v > 0 for v in fig["plants"][label].values())
    assert fig["plants"]["native"]["plant_alone_us_per_step"] < \
        fig["plants"]["python"]["plant_alone_us_per_step"]
    text = page.read_text()
    py, nat = fig["plants"]["python"], fig["plants"]["native"]
    assert (f"| co-simulation step through both FMUs, whole run | {py['us_per_step']:.2f} us | "
            f"{nat['us_per_step']:.2f} us | {fig['speedup']['us_per_step']:.2f}x |") in text
    assert f"{fig['speedup']['study_runs_per_s']:.2f}x" in p.stdout


def test_bench_plants_only_refuses_a_missing_native_plant(tmp_path):
    p = subprocess.run([sys.executable, "-m", "cartpole", "bench", "--plants-only",
                        "--native-plant-fmu", str(tmp_path / "nope.fmu")],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode != 0
    assert "--native-plant-fmu" in p.stderr and "nope.fmu" in p.stderr
