"""Each FMU file is checked and extracted once per process, and reused only while it is
the same: same results, same errors, no leak, safe with threads and forks."""
import os
import shutil
import subprocess
import sys
import threading
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cartpole.cosim import master
from cartpole.cosim.case import Case
from cartpole.cosim.master import (CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, CoSimulation,
                                   FmuInstance, cosimulate)
from cartpole.errors import FmuFileError

ROOT = Path(__file__).resolve().parents[2]
CASE = Case("astdtsmc", "robust", stop_time=0.3)


def copy_of(fmu, tmp_path, name=None):
    """A private copy, so that no other test's FMU is changed."""
    return Path(shutil.copy(fmu, tmp_path / (name or Path(fmu).name)))


def controller(path):
    return FmuInstance(path, "controller", CONTROLLER_INPUTS, CONTROLLER_OUTPUTS)


def files_of(folder):
    return sorted(str(p.relative_to(folder)) for p in Path(folder).rglob("*")
                  if p.is_file() and "__pycache__" not in p.parts)


def test_later_runs_reuse_the_folder_and_give_the_same_bits(fmus, tmp_path):
    ctrl, plant = copy_of(fmus[0], tmp_path), copy_of(fmus[1], tmp_path)
    with CoSimulation(CASE, ctrl, plant) as sim:
        folders = sim.ctrl._unzipdir, sim.plant._unzipdir
        sim.run()
        first = sim.result()
    # Same content under another name: the same folder (the key is the content).
    other = copy_of(ctrl, tmp_path, "Other.fmu")
    with CoSimulation(CASE, other, plant) as sim:
        assert (sim.ctrl._unzipdir, sim.plant._unzipdir) == folders
        sim.run()
        again = sim.result()
    assert first.tobytes() == again.tobytes()
    assert set(folders) <= set(master.extracted_folders())


def test_only_what_a_run_needs_is_extracted(fmus, tmp_path):
    inst = controller(copy_of(fmus[0], tmp_path))
    try:
        with zipfile.ZipFile(inst.path) as zf:
            archive = {n for n in zf.namelist() if not n.endswith("/")}
        skipped = {n for n in archive if n.startswith(("documentation/", "binaries/win64/"))}
        assert skipped                                   # the archive has both
        assert files_of(inst._unzipdir) == sorted(archive - skipped)
    finally:
        inst.close()


def test_a_changed_file_is_checked_and_extracted_afresh(fmus, tmp_path):
    path = copy_of(fmus[0], tmp_path)
    inst = controller(path)
    inst.close()
    with zipfile.ZipFile(path, "a") as zf:               # new content, still a good FMU
        zf.writestr("documentation/extra.txt", "changed")
    again = controller(path)
    again.close()
    assert again._unzipdir != inst._unzipdir
    path.write_bytes(b"not a zip")                       # the same message as a fresh file
    with pytest.raises(FmuFileError) as cached:
        controller(path)
    assert str(cached.value) == (f"controller FMU {str(path)!r} is not an FMU: "
                                 "not a zip archive")


def test_a_failed_check_is_never_cached(fmus, tmp_path):
    """The controller passes as the controller, then still fails as the plant, with the
    message model_description gives."""
    path = copy_of(fmus[0], tmp_path)
    controller(path).close()
    for _ in range(2):
        with pytest.raises(FmuFileError, match="is not a plant FMU: it has no input 'u'"):
            FmuInstance(path, "plant", ["u"], [])


def test_a_tampered_folder_is_never_loaded(fmus, tmp_path):
    path = copy_of(fmus[0], tmp_path)
    inst = controller(path)
    inst.close()
    md = Path(inst._unzipdir) / "modelDescription.xml"
    md.write_text(md.read_text().replace("CartPole", "Changed"))
    fresh = controller(path)
    try:
        assert fresh._unzipdir != inst._unzipdir and not Path(inst._unzipdir).exists()
        with zipfile.ZipFile(path) as zf:
            assert (Path(fresh._unzipdir) / "modelDescription.xml").read_bytes() == \
                zf.read("modelDescription.xml")
    finally:
        fresh.close()


def _resources():
    fds = len(os.listdir("/proc/self/fd"))
    with open("/proc/self/maps") as f:
        maps = sum(1 for line in f if "/binaries/" in line)
    return fds, maps, len(master.extracted_folders()), len(os.listdir(master._ROOT))


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc (Linux)")
def test_many_runs_leave_folders_and_open_files_bounded(fmus, tmp_path):
    ctrl, plant = copy_of(fmus[0], tmp_path), copy_of(fmus[1], tmp_path)
    short = Case("dsmc", "nominal", stop_time=0.01)
    cosimulate(short, ctrl, plant)
    before = _resources()
    for _ in range(30):
        with CoSimulation(short, ctrl, plant) as sim:
            sim.run()
    assert _resources() == before


def test_threads_at_once_get_the_serial_bits(fmus, tmp_path):
    ctrl, plant = copy_of(fmus[0], tmp_path), copy_of(fmus[1], tmp_path)
    serial = cosimulate(CASE, ctrl, plant).tobytes()
    results, errors = [], []

    def one():
        try:
            results.append(cosimulate(CASE, ctrl, plant).tobytes())
        except Exception as exc:            # reported below, with the thread's message
            errors.append(exc)
    threads = [threading.Thread(target=one) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and results == [serial] * 4


_EXIT_SCRIPT = """
import os, sys
from cartpole.cosim import master
from cartpole.cosim.case import Case
case = Case("dsmc", "nominal", stop_time=0.01)
master.cosimulate(case, sys.argv[1], sys.argv[2])
print("parent", master._ROOT, flush=True)
pid = os.fork()
if pid == 0:          # the child extracts into its own folder, removed at its exit
    master.cosimulate(case, sys.argv[1], sys.argv[2])
    print("child", master._ROOT, flush=True)
else:
    os.waitpid(pid, 0)
    print("kept", os.path.isdir(master._ROOT), flush=True)
"""


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_folders_are_removed_at_exit_by_their_own_process(fmus):
    p = subprocess.run([sys.executable, "-c", _EXIT_SCRIPT, str(fmus[0]), str(fmus[1])],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 0, p.stderr
    seen = dict(line.split(" ", 1) for line in p.stdout.splitlines() if " " in line)
    assert seen["kept"] == "True"                 # the child did not remove it
    assert seen["child"] != seen["parent"]
    assert not os.path.exists(seen["parent"]) and not os.path.exists(seen["child"])


def test_results_match_a_process_that_extracts_once(fmus, tmp_path):
    """The cached run gives the bits of a first run in a fresh process."""
    out = tmp_path / "fresh.npy"
    script = ("import sys, numpy as np; from cartpole.cosim.case import Case; "
              "from cartpole.cosim.master import cosimulate; "
              "np.save(sys.argv[3], cosimulate(Case('astdtsmc', 'robust', stop_time=0.3), "
              "sys.argv[1], sys.argv[2]))")
    subprocess.run([sys.executable, "-c", script, str(fmus[0]), str(fmus[1]), str(out)],
                   check=True, cwd=ROOT, timeout=120)
    cosimulate(CASE, *fmus)
    assert np.load(out).tobytes() == cosimulate(CASE, *fmus).tobytes()


def test_a_killed_process_leaves_its_extracted_fmus_to_the_next_one(fmus, tmp_path):
    """kill -9 skips atexit: the next process to extract an FMU removes what it left (this
    user's folders of processes that have ended), not a live process's folder."""
    import os
    import signal
    import subprocess
    import sys

    env = {**os.environ, "TMPDIR": str(tmp_path)}
    load = ("import os, sys; from cartpole.cosim.master import CONTROLLER_INPUTS, "
            "CONTROLLER_OUTPUTS, loaded_fmu; loaded_fmu(sys.argv[1], 'controller', "
            "CONTROLLER_INPUTS, CONTROLLER_OUTPUTS)")
    killed = subprocess.run([sys.executable, "-c", load + "; os.kill(os.getpid(), 9)",
                             str(fmus[0])], env=env)
    assert killed.returncode == -signal.SIGKILL
    left = list(tmp_path.glob("cartpole-fmus-*"))
    assert len(left) == 1 and any(left[0].rglob("modelDescription.xml"))
    live = tmp_path / f"cartpole-fmus-{os.getpid()}_kept"       # a running process's
    live.mkdir()
    subprocess.run([sys.executable, "-c", load, str(fmus[0])], env=env, check=True)
    assert not left[0].exists()
    assert [p.name for p in tmp_path.glob("cartpole-fmus-*")] == [live.name]
