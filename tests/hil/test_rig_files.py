"""One rig file for every backend: the sim rig (sim:RIGFILE), the UDP node and its master
(--rig-file), and the controller's nominal model taken from the file's pole and cart."""
import io
import math
import threading
import tomllib
from pathlib import Path

import pytest
import tomlkit

from cartpole.hil import node as N
from cartpole.hil.master import HilConfig, _rig_options, read_log, run_hil
from cartpole.hil.presets import PRESETS
from cartpole.hil.rig import rig_file_path
from cartpole.hil.rigfile import load_rig_file
from cartpole.hil.rigs.udp import open_rig as open_udp
from plant.rig import RigParams
from test_hil_cli import cli

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "rigs"
SIM_FILE = EXAMPLES / "ip02_sim.toml"
KEY = bytes(range(32))


def rig_file(tmp_path, edit, base=SIM_FILE, name="bench.toml"):
    data = tomllib.loads(base.read_text())
    edit(data)
    path = tmp_path / name
    path.write_text(tomlkit.dumps(data))
    return path


def config(fmus, tmp_path, rig, **kw):
    return HilConfig(rig=rig, controller=str(fmus[0]), clock="virtual", plots=False,
                     log=str(tmp_path / f"{kw.pop('name', 'log')}.csv"), summary=None, **kw)


def test_the_sim_rig_from_the_ip02_file_runs_exactly_as_the_built_in_one(fmus, tmp_path):
    plain = run_hil(config(fmus, tmp_path, "sim", duration=2.0, name="plain"))
    filed = run_hil(config(fmus, tmp_path, f"sim:{SIM_FILE}", duration=2.0, name="filed"))
    assert plain["stop_reason"] == filed["stop_reason"] == "duration reached"
    assert plain["rig_file"] is None and filed["rig_file"] == str(SIM_FILE)
    assert (tmp_path / "plain.csv").read_text() == (tmp_path / "filed.csv").read_text()


def test_a_rig_files_pole_is_the_controllers_nominal_model_and_the_sim_rigs(fmus, tmp_path):
    path = rig_file(tmp_path, lambda d: d["cart_pole"].update(m_p=0.25, L=0.35))
    s = run_hil(config(fmus, tmp_path, f"sim:{path}", duration=3.0))
    ran = s["controller_parameters"]
    assert (ran["m_p"], ran["L"], ran["m_c"]) == (0.25, 0.35, 0.94)
    assert s["stop_reason"] == "duration reached" and s["balanced"], s["stop_reason"]
    # The pole's time constant, and so the timing bounds, are the file's pole's.
    assert s["timing"]["tau_s"] == pytest.approx(
        HilConfig(rig=f"sim:{path}").timing().tau_s)
    assert s["timing"]["tau_s"] != pytest.approx(HilConfig().timing().tau_s, rel=1e-3)


def test_the_sim_rig_reads_its_encoders_as_the_file_says(fmus, tmp_path):
    path = rig_file(tmp_path, lambda d: d["pole_encoder"].update(counts_per_rev=1024))
    run_hil(config(fmus, tmp_path, f"sim:{path}", duration=1.0))
    cols = read_log(tmp_path / "log.csv", ("theta", "pole_counts"))
    # theta = -pi + counts * 2 pi / 1024 (the file's resolution), 6 degrees off at first
    for theta, counts in zip(cols["theta"][:50], cols["pole_counts"][:50]):
        assert theta == pytest.approx(math.remainder(-math.pi + counts * 2 * math.pi / 1024,
                                                     2 * math.pi), abs=1e-6)
    assert cols["theta"][0] == pytest.approx(PRESETS["catch"].placed[0], abs=2 * math.pi / 1024)


def test_where_a_rigs_calibration_comes_from(tmp_path):
    assert rig_file_path("sim") is None
    assert rig_file_path("sim:a.toml") == "a.toml"
    assert rig_file_path("nidaqmx:b.toml") == "b.toml"
    assert rig_file_path("comedi:c.toml") == "c.toml"
    assert rig_file_path("udp://127.0.0.1:9000") is None
    assert rig_file_path("udp://127.0.0.1:9000", "d.toml") == "d.toml"
    cfg = HilConfig(rig="udp://127.0.0.1:9000", rig_file=str(EXAMPLES / "pci1751_comedi.toml"),
                    key_file=str(key(tmp_path)))
    assert cfg.rig_params == load_rig_file(EXAMPLES / "pci1751_comedi.toml").params
    options = _rig_options(cfg, cfg.preset_spec, None, 1e-3)
    assert options["params"] == cfg.rig_params and options["period"] == 1e-3
    assert HilConfig().rig_params == RigParams()


def key(tmp_path):
    path = tmp_path / "rig.key"
    path.write_text(KEY.hex())
    path.chmod(0o600)
    return path


@pytest.mark.parametrize("kw, message", [
    ({"rig": "sim", "rig_file": "x.toml"}, "rig_file='x.toml' is not allowed with rig='sim': "
                                           "it is for udp rigs"),
    ({"rig": "sim:"}, "rig='sim:' is not allowed: the in-process backend is 'sim'"),
    ({"rig": "sim:none.toml"}, "rig file 'none.toml' not found"),
    ({"rig": "udp://127.0.0.1:9000", "rig_file": "none.toml"},
     "rig file 'none.toml' not found"),
])
def test_a_bad_rig_file_or_a_misplaced_one_is_refused(tmp_path, kw, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        HilConfig(key_file=str(key(tmp_path)), **kw)


def test_the_cli_takes_rig_files_with_the_same_flags(capsys, tmp_path, monkeypatch):
    code, out, err = cli(capsys, "hil", "--rig", "sim", "--rig-file", str(SIM_FILE),
                         "--log", str(tmp_path / "h.csv"))
    assert code == 2 and err.startswith("cartpole hil: error: rig_file=") and \
        "it is for udp rigs" in err and err.count("\n") == 1
    bad = rig_file(tmp_path, lambda d: d["actuator"].update(bits=0))
    code, out, err = cli(capsys, "rig-emulator", "--rig-file", str(bad), "--port", "0")
    assert code == 2 and err.count("\n") == 1
    assert "bench.toml: [actuator] bits = 0 is not allowed: an integer from 1 to 24" in err
    # The emulator runs the file's rig.
    seen = []
    real = N.RigNode

    def node(*args, **kw):
        seen.append(kw["params"])
        return real(*args, **kw)

    monkeypatch.setattr(N, "RigNode", node)
    monkeypatch.chdir(tmp_path)
    path = EXAMPLES / "pci1751_comedi.toml"
    code, out, err = cli(capsys, "rig-emulator", "--rig-file", str(path), "--port", "0",
                         "--duration", "0.05", "--priority", "normal")
    assert code == 0, err
    assert seen == [load_rig_file(path).params]


def test_the_node_and_its_master_share_one_rig_file(tmp_path):
    # A pole encoder of 1000 counts a revolution: both sides must know it for 6 degrees.
    path = rig_file(tmp_path, lambda d: d["pole_encoder"].update(counts_per_rev=1000))
    params = load_rig_file(path).params
    node = N.RigNode(port=0, key=KEY, params=params, place_deg=6.0, priority="normal")
    t = threading.Thread(target=node.serve, args=(30.0, io.StringIO()), daemon=True)
    t.start()
    try:
        with open_udp(f"udp://127.0.0.1:{node.port}", key=KEY, timeout=0.2,
                      params=params) as rig:
            rig.home()
            rig.arm()
            sample = rig.read()
        assert sample is not None and sample.armed
        assert math.degrees(sample.theta) == pytest.approx(6.0, abs=0.5)
        assert rig.params == params
    finally:
        node.stop()
        t.join(5)
