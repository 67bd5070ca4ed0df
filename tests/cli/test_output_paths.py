"""The output policy (cartpole.results.outputs, docs/explanation/output-paths.md) as the
commands meet it: a device, a FIFO or a symbolic link (into the folder or out of it) as
an output is refused at once, in one line, before anything starts, and left as it was;
a run too large for the disk or the memory is refused before it starts; two studies in one
folder: the second is refused, naming the other's pid."""
import contextlib
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cartpole.cli import main
from cartpole.results import outputs

ROOT = Path(__file__).resolve().parents[2]
FAST_S = 10                   # a FIFO must be refused at once: a hang fails the test by then


@contextlib.contextmanager
def no_hang(seconds=FAST_S):
    """Fail (TimeoutError) instead of hanging: an open that waits on a FIFO is interrupted."""
    def alarm(signum, frame):
        raise TimeoutError(f"still waiting after {seconds} s: the command hangs")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def cli(capsys, *argv):
    try:
        with no_hang():
            code = main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def fingerprint(path):
    """What a path is and holds, without following a link or opening a FIFO or device."""
    st = os.lstat(path)
    if stat.S_ISLNK(st.st_mode):
        target = Path(os.readlink(path))
        target = target if target.is_absolute() else Path(path).parent / target
        return ("link", os.readlink(path), fingerprint(target))
    if stat.S_ISREG(st.st_mode):
        return ("file", Path(path).read_bytes())
    return (stat.S_IFMT(st.st_mode), st.st_rdev)


# Each kind: (make it at PATH in FOLDER, the words of the refusal). The devices are this
# test's own nodes of /dev/null and /dev/zero (the same major and minor numbers): a command
# that replaced its output, as one did, would replace the test's node, never the system's.
# A link in points at a file of the same folder, a link out at one beside the folder.
DEVICES = {"/dev/null": (1, 3), "/dev/zero": (1, 5)}


def _device(name):
    def make(path, folder):
        node = folder.parent / f"{Path(name).name}-node"
        try:
            os.mknod(node, 0o666 | stat.S_IFCHR, os.makedev(*DEVICES[name]))
        except PermissionError:
            pytest.skip(f"making a device node like {name} needs root (CAP_MKNOD); this runs "
                        f"as uid {os.geteuid()}")
        return node
    return make


def _fifo(path, folder):
    os.mkfifo(path)
    return path


def _link(inside):
    def make(path, folder):
        target = (folder if inside else folder.parent) / f"target-{path.name}"
        target.write_text("the target's own text\n")
        path.symlink_to(target)
        return path
    return make


KINDS = {"dev-null": (_device("/dev/null"), "is a character device"),
         "dev-zero": (_device("/dev/zero"), "is a character device"),
         "fifo": (_fifo, "is a FIFO"),
         "link-in": (_link(True), "is a symbolic link"),
         "link-out": (_link(False), "is a symbolic link")}


def refused_in_one_line(code, out, err, command, path, words):
    assert code == 2, (code, out, err)
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"cartpole {command}: error: "), err
    assert f"'{path}' {words}" in err, err


@pytest.mark.parametrize("kind", KINDS)
def test_simulate_out_that_is_no_regular_file_is_refused_and_left_as_it_was(
        capsys, tmp_path, kind):
    make, words = KINDS[kind]
    folder = tmp_path / "results"
    folder.mkdir()
    path = make(folder / "run.csv", folder)
    before = fingerprint(path)
    code, out, err = cli(capsys, "simulate", "--inprocess", "--stop-time", "0.05",
                         "--out", path)
    refused_in_one_line(code, out, err, "simulate", path, words)
    assert fingerprint(path) == before


def test_simulate_refuses_a_link_where_its_metadata_goes(capsys, tmp_path):
    out_csv = tmp_path / "run.csv"
    meta = tmp_path / "run.csv-metadata.json"
    meta.symlink_to("/dev/null")
    code, out, err = cli(capsys, "simulate", "--inprocess", "--stop-time", "0.05",
                         "--out", out_csv)
    refused_in_one_line(code, out, err, "simulate", meta, "is a symbolic link")
    assert not out_csv.exists()


HIL = ("hil", "--rig", "sim", "--clock", "virtual", "--stop-time", "0.05")


@pytest.mark.parametrize("kind", KINDS)
def test_hil_log_that_is_no_regular_file_is_refused_before_the_rig_opens(
        capsys, fmus, tmp_path, kind):
    make, words = KINDS[kind]
    folder = tmp_path / "hil"
    folder.mkdir()
    path = make(folder / "hil.csv", folder)
    before = fingerprint(path)
    code, out, err = cli(capsys, *HIL, "--controller-fmu", fmus[0], "--log", path)
    refused_in_one_line(code, out, err, "hil", path, words)
    assert fingerprint(path) == before
    assert {p.name for p in folder.iterdir()} <= {"hil.csv", "target-hil.csv"}   # nothing new


@pytest.mark.parametrize("derived", ["_summary.json", "_angle.png", ".csv-metadata.json"])
def test_hil_refuses_a_fifo_where_a_file_beside_its_log_goes(capsys, fmus, tmp_path, derived):
    # The summary, the PNGs and the metadata are outputs too: checked before anything starts.
    log = tmp_path / "hil.csv"
    fifo = tmp_path / ("hil" + derived)
    os.mkfifo(fifo)
    code, out, err = cli(capsys, *HIL, "--controller-fmu", fmus[0], "--log", log)
    refused_in_one_line(code, out, err, "hil", fifo, "is a FIFO")
    assert not log.exists()


SWEEP = ("sweep", "--methods", "dsmc", "--grid", "theta0_deg=5", "--stop-time", "3",
         "--workers", "1")


@pytest.mark.parametrize("kind", KINDS)
def test_a_study_folder_holding_no_regular_file_is_refused_before_a_cluster_starts(
        capsys, fmus, tmp_path, kind):
    make, words = KINDS[kind]
    folder = tmp_path / "sweep"
    folder.mkdir()
    path = folder / "results.csv"
    made = make(path, folder)
    if made != path:                      # a device: the study's file links to it
        path.symlink_to(made)
        words = "is a symbolic link"
    before = fingerprint(path)
    code, out, err = cli(capsys, *SWEEP, "--controller-fmu", fmus[0], "--plant-fmu", fmus[1],
                         "--out", folder)
    assert code == 2 and err.count("\n") == 1, err
    assert err.startswith(f"cartpole sweep: error: --out '{folder}' holds '{path}', "
                          f"{words.removeprefix('is ')}: a folder the project writes into "
                          "holds only regular files and folders"), err
    assert fingerprint(path) == before
    assert not (folder / outputs.LOCK_NAME).exists()


@pytest.mark.parametrize("kind, what", [("dev-null", "a character device"), ("fifo", "a FIFO")])
def test_a_study_out_that_is_a_device_or_fifo_is_refused(capsys, fmus, tmp_path, kind, what):
    path = KINDS[kind][0](tmp_path / "sweep", tmp_path / "any")    # a device: in tmp_path
    code, out, err = cli(capsys, *SWEEP, "--controller-fmu", fmus[0], "--plant-fmu", fmus[1],
                         "--out", path)
    assert code == 2 and err == f"cartpole sweep: error: --out '{path}' is {what}: give a " \
                                "folder\n", err


# ---- where the files are opened: the same rule, and nothing hangs ---------------------

def test_open_file_refuses_a_fifo_with_or_without_a_reader_at_once(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with no_hang(), pytest.raises(ValueError, match="is a FIFO"):
        outputs.open_file(fifo)                      # no reader: a plain open would hang
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    try:
        with no_hang(), pytest.raises(ValueError, match="is a FIFO"):
            outputs.open_file(fifo, "a")             # a reader: the open succeeds, fstat says
    finally:
        os.close(reader)


def test_open_file_never_follows_a_link_nor_truncates_a_device(tmp_path):
    target = tmp_path / "elsewhere.txt"
    target.write_text("keep me\n")
    link = tmp_path / "out.csv"
    link.symlink_to(target)
    with pytest.raises(ValueError, match="is a symbolic link"):
        outputs.open_file(link)
    with pytest.raises(ValueError, match="is a symbolic link"):
        outputs.replace(tmp_path / "new", link)
    assert target.read_text() == "keep me\n" and link.is_symlink()
    zero = _device("/dev/zero")(tmp_path / "z", tmp_path / "sub")
    with pytest.raises(ValueError, match="is a character device"):
        outputs.open_file(zero, "w")
    assert stat.S_ISCHR(os.lstat(zero).st_mode)
    with outputs.open_file(tmp_path / "new.csv") as f:   # a new name and a regular file
        f.write("a\n")
    with outputs.open_file(tmp_path / "new.csv", "a") as f:
        f.write("b\n")
    assert (tmp_path / "new.csv").read_text() == "a\nb\n"


def test_a_part_file_planted_as_a_link_is_not_written_through(tmp_path):
    # simulate writes .NAME.part first: a link planted there is refused, not followed.
    target = tmp_path / "victim.txt"
    target.write_text("keep me\n")
    (tmp_path / ".run.csv.part").symlink_to(target)
    from cartpole.cli.common import published
    from cartpole.results.csvio import write_rows
    with pytest.raises(ValueError, match="is a symbolic link"):
        with published(tmp_path / "run.csv") as part:
            write_rows(part, ["a"], [[1.0]])
    assert target.read_text() == "keep me\n" and not (tmp_path / "run.csv").exists()


# ---- the size of a run ---------------------------------------------------------------

def test_a_huge_inprocess_run_is_refused_in_one_line_before_it_starts(tmp_path):
    # The command: it ended in numpy's _ArrayMemoryError (82 GiB).
    t = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "cartpole", "simulate", "--step", "1e-6",
                        "--stop-time", "1000", "--inprocess", "--out", tmp_path / "r.csv"],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert p.returncode == 2 and p.stdout == "", p.stderr
    assert p.stderr.count("\n") == 1 and "Traceback" not in p.stderr, p.stderr
    assert p.stderr.startswith("cartpole simulate: error: the run of 1000 s at step 1e-06 s "
                               "cannot be held in memory: 1,000,000,001 rows need 126.7 GiB, "
                               "and this machine has "), p.stderr
    assert time.monotonic() - t < 30 and list(tmp_path.iterdir()) == []


class Disk:
    """shutil.disk_usage's answer with ``free`` bytes free."""

    def __init__(self, free):
        self.free = free

    def __call__(self, path):
        import collections
        return collections.namedtuple("usage", "total used free")(10 * self.free, 0,
                                                                  self.free)


@pytest.mark.parametrize("inprocess", [False, True])
def test_a_run_larger_than_the_free_disk_is_refused_on_both_paths(
        capsys, fmus, tmp_path, monkeypatch, inprocess):
    monkeypatch.setattr(outputs.shutil, "disk_usage", Disk(2 ** 20))      # 1 MiB free
    out = tmp_path / "run.csv"
    args = ["--inprocess"] if inprocess else ["--controller-fmu", fmus[0],
                                              "--plant-fmu", fmus[1]]
    code, text, err = cli(capsys, "simulate", "--stop-time", "10", "--out", out, *args)
    assert code == 2 and err.count("\n") == 1, err
    assert err == ("cartpole simulate: error: the run of 10 s at step 0.001 s cannot be "
                   "written: 10,001 rows of up to 276 bytes make up to 2.6 MiB for --out "
                   f"'{out}', and its file system ('{tmp_path}') has 1.0 MiB free; give a "
                   "shorter --stop-time or a longer --step\n")
    assert list(tmp_path.iterdir()) == []
    # What fits runs: 1 s is 1,001 rows, up to 270 KiB.
    code, text, err = cli(capsys, "simulate", "--stop-time", "1", "--out", out, *args)
    assert code == 0 and out.exists(), err


def test_an_inprocess_run_larger_than_the_memory_is_refused(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(outputs, "available_memory", lambda: 2 ** 20)
    code, text, err = cli(capsys, "simulate", "--stop-time", "10", "--inprocess",
                          "--out", tmp_path / "run.csv")
    assert code == 2 and err == (
        "cartpole simulate: error: the run of 10 s at step 0.001 s cannot be held in memory: "
        "10,001 rows need 1.3 MiB, and this machine has 1.0 MiB available; give a shorter "
        "--stop-time or a longer --step, or run it through the FMUs (without --inprocess: "
        "streamed to the file)\n"), err


# ---- one study at a time in a folder ---------------------------------------------------

def test_a_second_sweep_into_the_same_out_is_refused_at_once_naming_the_first(fmus, tmp_path):
    out = tmp_path / "sweep"
    env = {**os.environ, "DASK_TEMPORARY_DIRECTORY": str(tmp_path / "dask")}
    cmd = [sys.executable, "-m", "cartpole", "sweep", "--methods", "dsmc",
           "--grid", "theta0_deg=" + ",".join(str(v) for v in range(-40, 40)),
           "--stop-time", "10", "--workers", "1", "--out", str(out),
           "--controller-fmu", str(fmus[0]), "--plant-fmu", str(fmus[1])]
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             start_new_session=True, env=env)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and first.poll() is None:
            if (out / "results.csv").exists() and len(
                    (out / "results.csv").read_text().splitlines()) >= 2:
                break
            time.sleep(0.05)
        assert first.poll() is None, first.communicate()[0]
        rows = (out / "results.csv").read_text()
        t = time.monotonic()
        second = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=60)
        took = time.monotonic() - t
        assert second.returncode == 2, second.stderr
        assert second.stderr == (
            f"cartpole sweep: error: out '{out}' is in use by another process (pid "
            f"{first.pid}) that holds '{out / outputs.LOCK_NAME}': wait for it to end, or "
            "choose another out\n"), second.stderr
        assert took < 30                  # at once: no cluster was started
        assert (out / "results.csv").read_text().startswith(rows)    # nothing discarded
        # kill -9: the lock goes with the process; the next study takes it over.
        os.killpg(first.pid, signal.SIGKILL)
        first.communicate(timeout=30)
        with outputs.folder_lock(out, "out"):
            assert (out / outputs.LOCK_NAME).read_text() == f"{os.getpid()}\n"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(first.pid, signal.SIGKILL)


def test_the_folder_lock_is_reentrant_and_a_refused_run_leaves_no_folder(tmp_path):
    out = tmp_path / "new" / "study"
    with outputs.folder_lock(out):
        with outputs.folder_lock(out):   # the study's engine inside its command's lock
            assert (out / outputs.LOCK_NAME).exists()
    assert not out.exists()              # made for the lock only: removed again
    out.mkdir(parents=True)
    (out / "results.csv").write_text("run\n")
    with outputs.folder_lock(out):
        pass
    assert sorted(p.name for p in out.iterdir()) == [outputs.LOCK_NAME, "results.csv"]


# ---- rig-check's write-back -------------------------------------------------------------

def test_rig_check_refuses_a_rig_file_it_would_write_through_a_link_before_the_rig_opens(
        capsys, tmp_path, monkeypatch):
    import cartpole.hil.rigcheck as rigcheck
    from cartpole.hil.rigcheck import CheckConfig

    shared = tmp_path / "shared.toml"
    shared.write_text((ROOT / "examples" / "rigs" / "ip02_sim.toml").read_text())
    link = tmp_path / "mine.toml"
    link.symlink_to(shared)
    opened = []
    monkeypatch.setattr(rigcheck, "open_rig", lambda *a, **kw: opened.append(1))
    code, out, err = cli(capsys, "rig-check", "--rig", f"sim:{link}", "--write")
    refused_in_one_line(code, out, err, "rig-check", link, "is a symbolic link")
    assert "it is written back at the end (or give --no-write" in err and opened == []
    CheckConfig(rig=f"sim:{link}", write=False)          # never written: allowed
    assert shared.read_text() == (ROOT / "examples" / "rigs" / "ip02_sim.toml").read_text()
