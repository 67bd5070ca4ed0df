"""`cartpole hil` and `cartpole rig-emulator` as a user meets them: errors, help, outputs, figures."""
import io
import json
import math
import os
import re
import stat
import time

from pathlib import Path

import pytest

from cartpole.cli import main
from cartpole.hil.master import HilConfig, handover_time, log_figures, read_log, run_hil
from cartpole.results.balance import FORCE_METRICS, balance_quality


def cli(capsys, *argv):
    """Exit code, stdout and stderr of ``cartpole ARGV`` run in this process."""
    try:
        code = main(list(argv))
    except SystemExit as exc:            # argparse's own errors
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("argv, message", [
    (["--rig", "foo"], "rig='foo' is not allowed: no backend 'foo'"),
    (["--fault", "bogus=1"], "fault 'bogus' is not allowed: choose one of estop_at, glitch_at"),
    (["--fault", "push_at=0.5"], "fault push_at=0.5 needs push too"),
    (["--fault", "estop_at"], "argument --fault: 'estop_at' is not allowed: write NAME=SECONDS"),
    (["--fault", "estop_at=soon"], "argument --fault: 'estop_at=soon' is not allowed: the value"),
    (["--rate", "0"], "argument --rate: '0' is not allowed: give a finite number > 0"),
    (["--rate", "fast"], "argument --rate: 'fast' is not a finite number"),
    (["--stop-time", "-1"], "argument --stop-time: '-1' is not allowed: give a finite number > 0"),
    (["--duration", "3"], "--duration is now --stop-time"),
    (["--rate", "1e-3", "--stop-time", "3"], "duration=3.0 at rate=0.001 is not allowed: the run"),
    (["--rate", "1e9"], "rate=1000000000.0 is not allowed: at most 10000 Hz"),
    (["--log", ""], "--log '' is not allowed: give a file name"),
    (["--controller-fmu", str(Path(__file__).resolve().parents[2] / "README.md")],
     "--controller-fmu: controller FMU"),
    (["--u-max", "-2"], "argument --u-max: '-2' is not allowed: give a finite number >= 0"),
    (["--preset", "hop"], "argument --preset: invalid choice: 'hop'"),
    (["--coulomb-compensation", "1.5"], "argument --coulomb-compensation: '1.5' is not allowed: "
     "give a finite number >= 0 and <= 1"),
    (["--coulomb-compensation", "all"], "argument --coulomb-compensation: 'all' is not a finite"),
    (["--rig", "udp://127.0.0.1:9", "--clock", "virtual"], "clock='virtual' is allowed with"),
])
def test_bad_hil_options_are_one_line_exit_2_and_create_nothing(capsys, tmp_path, argv, message):
    log = tmp_path / "new" / "deeper" / "h.csv"
    code, out, err = cli(capsys, "hil", "--log", str(log), *argv)
    assert code == 2
    assert out == ""
    assert err.count("\n") == 1 and err.startswith(f"cartpole hil: error: {message}"), err
    assert "Traceback" not in err and "{" not in err
    assert not (tmp_path / "new").exists()      # folders only once the run starts


@pytest.mark.parametrize("argv, message", [
    (["--port", "70000"], "argument --port: '70000' is not allowed: give a whole number >= 0 and <= 65535"),
    (["--place-deg", "400"], "place_deg=400.0 is not allowed"),
    (["--duplicate-every", "0"], "argument --duplicate-every: '0' is not allowed: give a whole number >= 1"),
    (["--port", "x"], "argument --port: 'x' is not a whole number"),
])
def test_bad_emulator_options_are_one_line_exit_2(capsys, tmp_path, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    code, out, err = cli(capsys, "rig-emulator", *argv)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith(f"cartpole rig-emulator: error: {message}"), err
    assert list(tmp_path.iterdir()) == []           # no key file made for a refused command


RULE = "a key file holds 16 to 64 random bytes as hex digits (32 to 128) and is owned and readable by the user who runs the command only (mode 0600)"


def key_file(tmp_path, text, mode=0o600):
    path = tmp_path / "keys" / "rig.key"
    path.parent.mkdir(exist_ok=True)
    path.write_text(text)
    path.chmod(mode)
    return path


BAD_KEYS = [
    (None, 0o600, "does not exist: "),
    ("ab" * 32, 0o640, "is open to group or others (mode 0640): " + RULE + "; chmod 600 "),
    ("ab" * 32, 0o604, "is open to group or others (mode 0604)"),
    ("", 0o600, "is empty: " + RULE),
    ("  \n", 0o600, "is empty: " + RULE),
    ("ab" * 15, 0o600, "holds a key of 15 bytes: " + RULE),
    ("ab" * 65, 0o600, "holds a key of 65 bytes: " + RULE),
    ("my secret password", 0o600, "does not hold hex digits: " + RULE),
    ("ab" * 32 + "\n" + "ab" * 200, 0o600, "is larger than a key file can be (272 bytes)"),
]


@pytest.mark.parametrize("text, mode, message", BAD_KEYS)
def test_hil_refuses_a_bad_key_file_in_one_line(capsys, tmp_path, text, mode, message):
    path = key_file(tmp_path, text, mode) if text is not None else tmp_path / "no" / "rig.key"
    code, out, err = cli(capsys, "hil", "--rig", "udp://127.0.0.1:9", "--key-file", str(path),
                         "--log", str(tmp_path / "new" / "h.csv"))
    assert code == 2 and out == "", err
    assert err.count("\n") == 1, err
    assert err.startswith(f"cartpole hil: error: key file '{path}' {message}"), err
    assert not (tmp_path / "new").exists()
    if text is None:                     # what to do, in the same line
        assert "start cartpole rig-emulator on this machine once" in err
        assert "--key-file PATH" in err and not path.exists()


@pytest.mark.parametrize("kind", ["directory", "fifo"])
@pytest.mark.parametrize("command", ["hil", "rig-emulator"])
def test_a_key_path_that_is_no_file_is_refused_in_one_line(capsys, tmp_path, kind, command):
    path = tmp_path / "rig.key"
    path.mkdir() if kind == "directory" else os.mkfifo(path, 0o600)   # a FIFO must not hang
    args = ["--rig", "udp://127.0.0.1:9"] if command == "hil" else ["--port", "0"]
    code, out, err = cli(capsys, command, *args, "--key-file", str(path))
    assert code == 2 and err.count("\n") == 1, err
    assert err.startswith(f"cartpole {command}: error: key file '{path}' is not a regular "
                          f"file: {RULE}"), err


OTHER_UID = 65534                   # nobody


def other_users_key(tmp_path):
    """A well-formed 0600 key file owned by another user (needs root to make; skipped
    otherwise, naming why)."""
    path = key_file(tmp_path, "ab" * 32)
    try:
        os.chown(path, OTHER_UID, -1)
    except PermissionError:
        pytest.skip(f"making a file owned by uid {OTHER_UID} needs root (this runs as uid "
                    f"{os.geteuid()})")
    return path


@pytest.mark.parametrize("command", ["hil", "rig-emulator"])
def test_a_key_file_of_another_user_is_refused_in_one_line(capsys, tmp_path, command):
    # As ssh: a key another user owns is theirs, whatever its mode (here a good 0600 one).
    path = other_users_key(tmp_path)
    args = (["--rig", "udp://127.0.0.1:9", "--log", str(tmp_path / "new" / "h.csv")]
            if command == "hil" else ["--port", "0"])
    code, out, err = cli(capsys, command, *args, "--key-file", str(path))
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert err.startswith(f"cartpole {command}: error: key file '{path}' is owned by uid "
                          f"{OTHER_UID}, not by the user running this (uid {os.geteuid()}): "
                          f"{RULE}; copy it to a file of your own"), err
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("text, mode, message", BAD_KEYS[1:])
def test_the_emulator_refuses_a_bad_key_file_in_one_line(capsys, tmp_path, text, mode, message):
    path = key_file(tmp_path, text, mode)
    code, out, err = cli(capsys, "rig-emulator", "--port", "0", "--key-file", str(path))
    assert code == 2 and out == "", err
    assert err.count("\n") == 1, err
    assert err.startswith(f"cartpole rig-emulator: error: key file '{path}' {message}"), err
    assert path.read_text() == text      # never replaced


def test_the_emulator_creates_a_private_key_on_loopback_once(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    old = os.umask(0)                    # the key is private whatever the umask
    try:
        code, out, err = cli(capsys, "rig-emulator", "--port", "0", "--duration", "0.05",
                             "--priority", "normal")
    finally:
        os.umask(old)
    assert code == 0, err
    path = tmp_path / "results" / "hil" / "rig.key"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    text = path.read_text()
    assert len(bytes.fromhex(text)) == 32 and text.endswith("\n")
    assert f"rig-emulator: created the key file {path.relative_to(tmp_path)} (32 random bytes" \
        in err
    assert out.startswith("rig-emulator listening on udp://127.0.0.1:")
    assert [p.name for p in path.parent.iterdir()] == ["rig.key"]     # no temporary left
    # Again: the same key, nothing said; a key of one's own, at any path, is created too.
    code, _, err = cli(capsys, "rig-emulator", "--port", "0", "--duration", "0.05",
                       "--priority", "normal")
    assert code == 0 and "created" not in err and path.read_text() == text
    mine = tmp_path / "a" / "b" / "lab.key"
    code, _, err = cli(capsys, "rig-emulator", "--port", "0", "--duration", "0.05",
                       "--priority", "normal", "--key-file", str(mine))
    assert code == 0 and f"created the key file {mine}" in err
    assert mine.read_text() != text


@pytest.mark.parametrize("argv, message", [
    (["--host", "0.0.0.0"], "--host '0.0.0.0' is not allowed without --allow-remote: it is not "
                            "a loopback address, and anyone who can reach it"),
    (["--host", ""], "--host '' is not allowed without --allow-remote"),
    (["--host", "0.0.0.0", "--allow-remote"], "--host '0.0.0.0' with --allow-remote needs "
                                              "--key-file PATH: an existing key file"),
    (["--host", "0.0.0.0", "--allow-remote", "--key-file", "no.key"],
     "key file 'no.key' does not exist: create one, e.g. (umask 077; python3 -c"),
    (["--host", "no.such.host.invalid"], "host='no.such.host.invalid' is not allowed: it cannot "
                                         "be resolved"),
])
def test_binding_beyond_loopback_needs_allow_remote_and_an_existing_key(
        capsys, tmp_path, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    code, out, err = cli(capsys, "rig-emulator", "--port", "0", *argv)
    assert code == 2 and out == "", err
    assert err.count("\n") == 1 and err.startswith(f"cartpole rig-emulator: error: {message}"), err
    assert list(tmp_path.iterdir()) == []           # no key is created for a remote node


def test_a_remote_node_warns_naming_its_address(capsys, tmp_path):
    path = key_file(tmp_path, "cd" * 32)
    code, out, err = cli(capsys, "rig-emulator", "--host", "0.0.0.0", "--allow-remote",
                         "--key-file", str(path), "--port", "0", "--duration", "0.05",
                         "--priority", "normal")
    assert code == 0, err
    port = int(out.splitlines()[0].rsplit(":", 1)[1])
    warning = err.splitlines()[0]
    assert warning.startswith(f"rig-emulator: warning: listening on udp://0.0.0.0:{port}, "
                              "beyond loopback: anyone who can reach that address can try to "
                              "talk to the node"), err
    assert str(path) in warning and "created" not in err


def test_a_missing_controller_fmu_is_one_line(capsys, tmp_path):
    code, _, err = cli(capsys, "hil", "--controller-fmu", str(tmp_path / "no.fmu"),
                       "--log", str(tmp_path / "out" / "h.csv"))
    assert code == 2 and err.count("\n") == 1 and "no.fmu' not found" in err, err
    assert not (tmp_path / "out").exists()


def test_default_outputs_under_results_hil_and_progress_lines(fmus, capsys, tmp_path,
                                                               monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, out, err = cli(capsys, "hil", "--clock", "virtual", "--stop-time", "2.5",
                         "--controller-fmu", str(fmus[0]))
    assert code == 0, err
    folder = tmp_path / "results" / "hil"
    (log,) = folder.glob("*.csv")
    stem = log.stem
    assert re.fullmatch(rf"hil-\d{{8}}-\d{{6}}-{os.getpid()}", stem), stem
    names = {f"{stem}.csv", f"{stem}.csv-metadata.json", f"{stem}_summary.json",
             f"{stem}_angle.png", f"{stem}_position.png", f"{stem}_control.png",
             f"{stem}_lateness.png"}
    assert {p.name for p in folder.iterdir()} == names
    assert {p.name for p in tmp_path.iterdir()} == {"results"}     # nothing in the cwd
    summary = json.loads((folder / f"{stem}_summary.json").read_text())
    assert json.loads(out) == summary and summary["balanced"]
    progress = [line for line in err.splitlines() if line.startswith("hil ")]
    assert [line.split()[1] for line in progress] == ["1.0", "2.0"]
    cols = read_log(log)
    theta = math.degrees(cols["theta"][999])
    assert f"theta {theta:+7.2f} deg" in progress[0] and "overruns 0" in progress[0]
    # 2.5 s of balancing: under SETTLE_S + 1 s, so no force figures, and the line says why
    assert summary["force"] == dict.fromkeys(FORCE_METRICS)
    assert err.splitlines()[-1].startswith("hil: stop: duration reached; force not judged: "
                                           "balanced for less than 3 s (2 s to settle, 1 s to measure); "
                                           f"wrote results/hil/{stem}.csv, ")


def test_the_coulomb_compensation_flag_reaches_the_run(fmus, capsys, tmp_path):
    log = tmp_path / "h.csv"
    code, out, err = cli(capsys, "hil", "--clock", "virtual", "--stop-time", "1", "--no-plots",
                         "--coulomb-compensation", "0.5", "--controller-fmu", str(fmus[0]),
                         "--log", str(log))
    assert code == 0, err
    assert json.loads(out)["coulomb_compensation"] == 0.5


def test_a_swingup_that_never_hands_over_says_so(fmus, capsys, tmp_path):
    """A swing-up stopped before the handover: no force figures, and the closing line says the
    FMU never took over rather than that it balanced too briefly."""
    log = tmp_path / "h.csv"
    code, out, err = cli(capsys, "hil", "--clock", "virtual", "--preset", "swingup",
                         "--stop-time", "2", "--no-plots", "--controller-fmu", str(fmus[0]),
                         "--log", str(log))
    assert code == 0, err
    summary = json.loads(out)
    assert summary["balance_start_s"] is None and summary["force"] == dict.fromkeys(FORCE_METRICS)
    assert err.splitlines()[-1].startswith("hil: stop: duration reached; force not judged: the "
                                           "swing-up never handed over to the FMU; wrote "), err


def test_a_second_run_without_log_keeps_the_first_runs_files(fmus, capsys, tmp_path,
                                                             monkeypatch):
    """Two runs in the same second, no --log: two logs and two summaries, none replaced;
    --log names a file to replace, as every --out does."""
    monkeypatch.chdir(tmp_path)
    argv = ("hil", "--clock", "virtual", "--stop-time", "0.2", "--no-plots",
            "--controller-fmu", str(fmus[0]))
    for _ in range(3):
        assert cli(capsys, *argv)[0] == 0
    folder = tmp_path / "results" / "hil"
    logs = sorted(folder.glob("*.csv"), key=lambda p: p.stat().st_mtime_ns)
    assert len(logs) == 3 and len({p.name for p in logs}) == 3
    for log in logs:
        assert (folder / f"{log.stem}_summary.json").is_file()
    assert cli(capsys, *argv, "--log", str(logs[0]))[0] == 0
    assert len(list(folder.glob("*.csv"))) == 3            # replaced, as named
    assert logs[0].stat().st_mtime_ns > max(p.stat().st_mtime_ns for p in logs[1:])
    # An earlier run's figures of that name go with it when the new run draws none.
    stale = folder / f"{logs[0].stem}_angle.png"
    stale.write_bytes(b"an earlier run's figure")
    assert cli(capsys, *argv, "--log", str(logs[0]))[0] == 0
    assert not stale.exists()


def test_a_new_log_name_steps_past_every_file_a_run_left(tmp_path):
    from cartpole.hil.master import new_log_path

    now = 1_800_000_000.0
    first = new_log_path(tmp_path, now)
    assert new_log_path(tmp_path, now, pid=os.getpid() + 1) != first    # another process
    assert first.parent == tmp_path and first.suffix == ".csv"
    (tmp_path / (first.stem + "_summary.json")).write_text("{}")     # only its summary left
    second = new_log_path(tmp_path, now)
    assert second.name == first.stem + "-2.csv"
    second.write_text("")
    assert new_log_path(tmp_path, now).name == first.stem + "-3.csv"


def test_the_closing_line_and_the_summary_carry_the_balanced_force(fmus, capsys, tmp_path):
    """A 5 s catch on the sim rig, virtual clock: the summary's force figures are the rig
    study's scoring of its log, and the closing line quotes them."""
    log = tmp_path / "catch.csv"
    code, out, err = cli(capsys, "hil", "--clock", "virtual", "--stop-time", "5", "--no-plots",
                         "--log", str(log), "--controller-fmu", str(fmus[0]))
    assert code == 0, err
    force = json.loads(out)["force"]
    assert force == json.loads((tmp_path / "catch_summary.json").read_text())["force"]
    quality = balance_quality(read_log(log), HilConfig().rig_params.max_force)
    assert force == {k: quality[k] for k in FORCE_METRICS}
    assert all(math.isfinite(v) and v >= 0 for v in force.values())
    line = err.splitlines()[-1]
    assert line.startswith("hil: stop: duration reached; force above 2 Hz ")
    assert (f"force above 2 Hz {force['u_rms_above_2hz_n']:.2f} N RMS at "
            f"{force['u_dominant_hz']:.1f} Hz, {force['u_peak_to_peak_n']:.1f} N peak-to-peak; "
            f"theta std {force['theta_std_deg']:.2f} deg; wrote {log}") in line


def _lines(ax):
    """Horizontal (y values) and vertical (x values) marks drawn on an axes."""
    horizontal, vertical = set(), set()
    for coll in ax.collections:          # hlines
        for seg in coll.get_segments():
            if seg[0][1] == seg[-1][1]:
                horizontal.add(round(float(seg[0][1]), 6))
    for line in ax.lines:                # axvline
        x = line.get_xdata()
        if len(x) == 2 and x[0] == x[1] and line.get_transform().contains_branch_seperately(
                ax.transData)[0]:
            vertical.add(round(float(x[0]), 6))
    return horizontal, vertical


@pytest.mark.parametrize("preset", ["catch", "swingup"])
def test_figures_have_titles_units_legends_off_the_data_and_the_marks(fmus, tmp_path, preset):
    import matplotlib.pyplot as plt

    cfg = HilConfig(controller=str(fmus[0]), clock="virtual", preset=preset,
                    duration=30.0 if preset == "swingup" else 2.0, log=str(tmp_path / "h.csv"),
                    plots=False)
    run_hil(cfg)
    from cartpole.hil.master import LatenessHistogram
    hist = LatenessHistogram()
    cols = read_log(tmp_path / "h.csv")
    for us in cols["lateness_us"]:
        hist.add(us)
    t_hand = handover_time(cols)
    assert t_hand is not None and (preset == "catch") == (t_hand == cols["t_sample"][0])
    figures = dict(log_figures(tmp_path / "h.csv", hist, cfg, "duration reached"))
    assert set(figures) == {"angle", "position", "control", "lateness"}
    expect = {"angle": cfg.angle_limit_deg, "position": cfg.soft_limit_x}
    for name, fig in figures.items():
        fig.canvas.draw()
        for ax in fig.axes:
            assert ax.get_title(), name
            assert "[" in ax.get_xlabel() and "[" in ax.get_ylabel(), name
            legend = ax.get_legend()
            if legend is None:
                continue
            # below the axes: off the data
            assert legend.get_window_extent().y1 <= ax.get_window_extent().y0, name
        if name in expect:
            (ax,) = fig.axes
            horizontal, vertical = _lines(ax)
            assert {expect[name], -expect[name]} <= horizontal, (name, horizontal)
            assert round(t_hand, 6) in vertical, (name, vertical)
    bulk, tail = figures["lateness"].axes
    assert tail.get_xscale() == "log" or not hist.max_us     # virtual clock: no tail
    for fig in figures.values():
        plt.close(fig)


def test_lateness_figure_shows_bulk_and_tail(tmp_path):
    """A measured-like distribution: a peak at a few us and a tail to 5 ms."""
    import random

    import matplotlib.pyplot as plt
    from cartpole.hil.master import LatenessHistogram

    rng = random.Random(1)
    hist = LatenessHistogram()
    for _ in range(20000):
        hist.add(abs(rng.gauss(40, 8)) if rng.random() < 0.99 else rng.uniform(100, 5000))
    log = tmp_path / "h.csv"
    log.write_text("k,t,t_sample,lateness_us,read_us,compute_us,write_us,mode,theta,omega,x,v,"
                   "u,u_applied,pole_counts,cart_counts,flags\n"
                   "0,0,0,0,0,0,0,balance,0.1,0,0,0,0,0,0,0,8\n")
    (name, fig), = [f for f in log_figures(log, hist, HilConfig()) if f[0] == "lateness"]
    bulk, tail = fig.axes
    lo, hi = bulk.get_xlim()
    # the bulk panel holds the main peak (about 40 us) well inside it, and 99 % of the periods
    assert lo <= 20 and hist.percentile(99) <= hi <= 10 * hist.percentile(99)
    values, edges, _ = bulk.patches[0].get_data()
    top = values.argmax()
    assert edges[top] <= 40 <= edges[top + 1] + 4
    assert tail.get_xscale() == "log" and tail.get_yscale() == "log"
    assert tail.get_xlim()[1] >= hist.max_us
    plt.close(fig)


def test_an_unwritable_log_is_one_line(fmus, capsys):
    code, out, err = cli(capsys, "hil", "--clock", "virtual", "--controller-fmu", str(fmus[0]),
                         "--log", "/proc/no/such/h.csv")
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert err.startswith("cartpole hil: error: --log '/proc/no/such/h.csv' cannot be "
                          "written: folder '/proc' is not writable"), err
    # The Python API refuses it too, before the run starts (the output policy's check).
    with pytest.raises(ValueError, match=r"log '/proc/no/such/h.csv' cannot be written: "
                                         r"folder '/proc' is not writable"):
        run_hil(HilConfig(clock="virtual", controller=str(fmus[0]), log="/proc/no/such/h.csv",
                          duration=0.01, plots=False))


def test_the_emulator_says_why_it_stopped_and_how_many_datagrams_it_got(capsys, tmp_path):
    import socket
    import threading

    from cartpole.hil.node import RigNode

    key = key_file(tmp_path, "ab" * 32)
    code, out, err = cli(capsys, "rig-emulator", "--port", "0", "--duration", "0.05",
                         "--priority", "normal", "--key-file", str(key))
    assert code == 0, err
    assert "rig-emulator: stopped (its duration of 0.05 s ended) after 0 datagrams " \
           "received" in err, err
    node = RigNode(port=0, priority="normal", key=bytes.fromhex("ab" * 32))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        log = io.StringIO()
        serving = threading.Thread(target=node.serve, kwargs={"log": log})
        serving.start()
        for _ in range(3):
            s.sendto(b"junk", ("127.0.0.1", node.port))
        deadline = time.monotonic() + 10
        while node.datagrams < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        node.stop()
        serving.join(10)
    assert "rig-emulator: stopped (asked to stop) after 3 datagrams received" in log.getvalue()



@pytest.mark.parametrize("signame", ["SIGTERM", "SIGINT"])
def test_the_emulator_stopped_by_a_signal_says_so_on_stderr(tmp_path, signame):
    """``kill`` (SIGTERM) or Ctrl-C (SIGINT): the emulator says which stopped it and how many
    datagrams it had, and exits 0 (a service's normal end)."""
    import signal
    import subprocess
    import sys

    key = key_file(tmp_path, "ab" * 32)
    node = subprocess.Popen([sys.executable, "-m", "cartpole", "rig-emulator", "--port", "0",
                             "--priority", "normal", "--key-file", str(key)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert node.stdout.readline().startswith("rig-emulator listening on udp://127.0.0.1:")
        node.send_signal(getattr(signal, signame))
        _, err = node.communicate(timeout=30)
    finally:
        node.kill()
    assert node.returncode == 0, err
    assert f"rig-emulator: stopped (by {signame}) after 0 datagrams received" in err, err
    assert ("rig-emulator: 0 sessions served; datagrams rejected in the last: none; in all, "
            "and before any: none") in err, err
    assert "Traceback" not in err, err

def test_the_swing_up_angle_plot_breaks_at_the_wrap_instead_of_a_vertical_line(tmp_path):
    """A pole that turns over (a swing-up's spins): theta wraps at +-180 deg in the log; the
    figure's line breaks there and every stroke it draws is shorter than half a turn."""
    import csv

    import numpy as np
    from matplotlib import pyplot as plt

    from cartpole.hil.loop import LOG_FIELDS
    from cartpole.hil.master import LatenessHistogram

    t = np.arange(0, 6.0, 1e-3)
    theta = (np.pi + 3.0 * t + np.pi) % (2 * np.pi) - np.pi       # 3 rad/s, wrapped
    log = tmp_path / "h.csv"
    with open(log, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(LOG_FIELDS)
        for k, (tk, th) in enumerate(zip(t, theta)):
            row = dict.fromkeys(LOG_FIELDS, 0.0)
            row.update(k=k, t=tk, t_sample=tk, mode="swingup", theta=th)
            w.writerow([row[c] for c in LOG_FIELDS])
    wraps = int(np.sum(np.abs(np.diff(np.degrees(theta))) > 180))
    assert wraps >= 2
    figures = dict(log_figures(log, LatenessHistogram(), HilConfig()))
    (ax,) = figures["angle"].axes
    line = ax.get_lines()[0]
    y = np.asarray(line.get_ydata(), dtype=float)
    assert np.sum(np.isnan(y)) == wraps                       # one break per wrap
    strokes = np.abs(np.diff(y))
    assert np.nanmax(strokes) < 180.0                          # no vertical line across
    assert np.nanmax(y) > 170 and np.nanmin(y) < -170          # still within +-180 deg
    for fig in figures.values():
        plt.close(fig)
