"""cartpole rig-check with a scripted operator: against the sim rig (plain and from a rig
file), through its real ctypes path the Comedi backend on the simulated libcomedi, and the
NI-DAQmx backend on the simulated card (sim_nidaqmx), all on a virtual clock."""
import io
import math
from dataclasses import replace
from pathlib import Path

import nidaqmx
import pytest

from plant.rig import MotorParams, RigParams, zero_code

from cartpole.cli import main
from cartpole.errors import InvalidValueError
from cartpole.hil import rigcheck
from cartpole.hil.rig import VirtualClock, open_rig
from cartpole.hil.rigcheck import CheckConfig, CheckFailed, rig_check
from cartpole.hil.rigfile import load_rig_file
from cartpole.hil.rigs import comedi
from cartpole.hil.rigs.sim import SimRig

import comedi_rigs
from comedi_card import PCI1751_PWM, SimCard
from sim_nidaqmx import SimulatedCard

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "rigs"
TRUE_K = MotorParams().force_per_volt            # 1.07 N/V: what the physics has
EDGE = 0.385                                      # past the limit switches (0.38 m)


class Hand:
    """A scripted operator: at each prompt, does what a person would on the bench through
    ``move(dtheta, dx)``, ``at(x)`` (the cart to ``x``, pole hanging), ``estop(on)``."""

    def __init__(self, move, at, estop, answers=None, distance=0.10, turn=2 * math.pi):
        self.move, self.at, self.estop = move, at, estop
        self.answers = answers or {}
        self.distance, self.turn = distance, turn
        self.said, self.steps, self.prompts = [], [], {}

    def say(self, text):
        self.said.append(text)

    def ask(self, step, text):
        self.steps.append(step)
        self.prompts[step] = text
        act = self.answers.get(step)
        if isinstance(act, BaseException):
            raise act
        if callable(act):
            act()
        elif step == "pole_turn":
            self.move(self.turn, 0.0)
        elif step == "cart_move":
            self.move(0.0, self.distance)
        elif step in ("cart_start", "pulse"):
            self.at(0.0)
        elif step in ("press_limit_left", "press_limit_right"):
            self.at(-EDGE if step.endswith("left") else EDGE)
        elif step in ("release_limit_left", "release_limit_right"):
            self.at(0.0)
        elif step in ("press_estop", "release_estop"):
            self.estop(step == "press_estop")
        return act if isinstance(act, str) else ""


def sim_hand(rig, **kw):
    def move(dtheta, dx):
        x = rig.physics.x
        rig.hand([x[0] + dtheta, 0.0, x[2] + dx, 0.0])
    return Hand(move, lambda x: rig.hand([-math.pi, 0.0, x, 0.0]),
                lambda on: rig.hand(estop=on), **kw)


def card_hand(card, **kw):
    def at(x):
        card.advance()
        card.physics.x = [-math.pi, 0.0, x, 0.0]

    def estop(on):
        card.estop = on
    return Hand(card.move, at, estop, **kw)


def test_the_sim_rig_passes_and_measures_its_force_per_volt():
    rig = SimRig(VirtualClock())
    hand = sim_hand(rig)
    got = rig_check(CheckConfig(rig="sim"), hand, rig=rig)
    assert got["pole_counts_per_turn"] == 4096
    assert got["cart_counts"] == pytest.approx(0.10 / 22.75e-6, abs=1)
    assert got["force_per_volt"] == pytest.approx(TRUE_K, rel=0.05)
    # docs/how-to/daq-cards.md's figures (Bring-up: cartpole rig-check)
    assert (round(got["force_per_volt"], 2), round(TRUE_K, 2)) == (1.09, 1.07)
    assert got["updates"] == {} and not got["written"]
    assert hand.steps == ["pole_rest", "pole_turn", "cart_start", "cart_move",
                          "press_limit_left", "release_limit_left", "press_limit_right",
                          "release_limit_right", "press_estop", "release_estop", "pulse"]
    assert not rig.physics.armed and rig._pending == rig._active == zero_code(rig.params)


@pytest.fixture
def bench(libcomedi, tmp_path, monkeypatch):
    """``make(text, **card)`` -> (rig file path, SimCard, unopened comedi rig)."""
    monkeypatch.setenv(comedi.LIBRARY_ENV, str(libcomedi))

    def make(text=comedi_rigs.PWM_DECODERS, **card):
        path = comedi_rigs.write(tmp_path, text)
        clock = VirtualClock()
        sim = SimCard(libcomedi, load_rig_file(path), clock, layout=PCI1751_PWM, **card)
        return path, sim, comedi.open_rig(f"comedi:{path}", clock=clock)
    return make


def check(path, rig, hand, **kw):
    return rig_check(CheckConfig(rig=f"comedi:{path}", **kw), hand, rig=rig)


def assert_safe(card):
    assert card.volts() == 0.0 and not card.enabled and not card.is_open()
    assert card.errors == []


def test_a_right_way_bench_passes_and_writes_its_force_per_volt_back(bench):
    # The file says 0.8 N/V; the motor gives 1.07.
    text = comedi_rigs.PWM_DECODERS.replace(comedi_rigs._COMMON[:comedi_rigs._COMMON.index(
        "[track]")], "[motor]  # measured by rig-check\nforce_per_volt = 0.8\n"
                     "back_emf_damping = 4.81\n\n")
    path, card, rig = bench(text, physics_params=RigParams())
    hand = card_hand(card)
    got = check(path, rig, hand, write=True)
    assert set(got["updates"]) == {"motor.force_per_volt"} and got["written"]
    new = load_rig_file(path)
    assert new.params.motor.force_per_volt == pytest.approx(TRUE_K, rel=0.05)
    assert "# measured by rig-check" in path.read_text()            # comments kept
    assert_safe(card)


def test_a_reversed_encoder_is_detected_and_fixed_by_the_write_back(bench):
    path, card, rig = bench(pole_sign=-1)
    hand = card_hand(card, answers={"write": "y"})
    got = check(path, rig, hand)
    assert got["pole_counts_per_turn"] == -4096
    assert got["updates"] == {"pole_encoder.direction": -1} and got["written"]
    assert "write" in hand.steps and load_rig_file(path).pole_encoder.direction == -1
    assert_safe(card)
    # The same bench with the fixed file passes with nothing to change.
    card2 = SimCard(card.lib._name, load_rig_file(path), rig.clock, layout=PCI1751_PWM,
                    pole_sign=-1)
    again = check(path, comedi.open_rig(f"comedi:{path}", clock=rig.clock), card_hand(card2))
    assert again["pole_counts_per_turn"] == 4096 and again["updates"] == {}


def test_a_wrong_counts_per_rev_is_reported_and_not_written_without_a_yes(bench):
    text = comedi_rigs.PWM_DECODERS.replace("counts_per_rev = 4096", "counts_per_rev = 4000")
    path, card, rig = bench(text, physics_params=RigParams())     # the encoder has 4096
    before = path.read_text()
    hand = card_hand(card, answers={"write": "n"})
    got = check(path, rig, hand)
    assert got["updates"]["pole_encoder.counts_per_rev"] == 4096 and not got["written"]
    assert any("wrong counts_per_rev: measured 4096, the file says 4000" in s
               for s in hand.said)
    assert path.read_text() == before
    assert_safe(card)


def test_a_stuck_switch_stops_the_check(bench):
    path, card, rig = bench()
    card.stuck["limit_right"] = False              # active low: reads hit all the time
    before = path.read_text()
    with pytest.raises(CheckFailed, match="the right limit switch reads on at the start, "
                                          "with nothing pressed: a stuck switch"):
        check(path, rig, card_hand(card), write=True)
    assert path.read_text() == before
    assert_safe(card)


def test_a_switch_that_does_not_release_stops_the_check(bench):
    path, card, rig = bench()
    hand = card_hand(card, answers={"release_estop": lambda: None})     # still pressed
    with pytest.raises(CheckFailed, match="the emergency stop reads on after releasing"):
        check(path, rig, hand)
    assert_safe(card)


def test_the_pulse_on_a_reversed_motor_stops_with_zero_output(bench):
    path, card, rig = bench(motor_sign=-1)
    before = path.read_text()
    with pytest.raises(CheckFailed, match="the cart moved left .* wired reversed .* swap the "
                                          "motor leads or set \\[actuator\\] direction"):
        check(path, rig, card_hand(card), write=True)
    assert abs(card.physics.x[2]) < 0.002          # stopped within a millimetre or two
    assert path.read_text() == before
    assert_safe(card)


def test_ctrl_c_at_a_prompt_leaves_the_output_zero_and_the_rig_closed(bench):
    path, card, rig = bench()
    hand = card_hand(card, answers={"press_estop": KeyboardInterrupt()})
    with pytest.raises(KeyboardInterrupt):
        check(path, rig, hand)
    assert_safe(card)


def test_bad_settings_are_refused_naming_them(bench):
    for kw, message in (({"volts": 3.0}, "volts=3.0 is not allowed: at most 2.5 V"),
                        ({"distance": 0.5}, "distance=0.5 is not allowed: from 0.02 to 0.3"),
                        ({"volts": float("nan")}, "volts=nan is not allowed")):
        with pytest.raises(InvalidValueError, match=message):
            path, card, rig = bench()
            check(path, rig, card_hand(card), **kw)


def test_the_cli_refuses_a_pulse_above_the_limit_and_stops_safely(capsys, monkeypatch):
    assert main(["rig-check", "--rig", "sim", "--volts", "4"]) == 2
    assert "volts=4.0 is not allowed: at most 2.5 V" in capsys.readouterr().err
    # Enter at every prompt, but no hand at the sim rig (the check's own SimHand taken
    # away): the pole never turns.
    monkeypatch.setattr(rigcheck, "SimHand", lambda rig, operator, distance: operator)
    monkeypatch.setattr("sys.stdin", io.StringIO("\n\n"))
    assert main(["rig-check", "--rig", "sim", "--no-write"]) == 3
    assert "rig-check: stopped: the pole counter moved 0 counts for one turn (the rig file " \
           "expects 4096)" in capsys.readouterr().err
    monkeypatch.setattr("sys.stdin", io.StringIO(""))              # end of input
    assert main(["rig-check", "--rig", "sim"]) == 3
    assert "no answer at step 'pole_rest' (end of input)" in capsys.readouterr().err


def everything_checked(hand):
    assert hand.steps == ["pole_rest", "pole_turn", "cart_start", "cart_move",
                          "press_limit_left", "release_limit_left", "press_limit_right",
                          "release_limit_right", "press_estop", "release_estop", "pulse"]


def test_a_sim_rig_from_a_rig_file_passes_with_its_switches_checked(tmp_path, monkeypatch):
    # rig_check opens sim:RIGFILE itself; the hand reaches the rig it opened.
    path = tmp_path / "ip02.toml"
    path.write_text((EXAMPLES / "ip02_sim.toml").read_text())
    opened = []

    def opening(url, **options):
        opened.append(open_rig(url, **options))
        return opened[-1]
    monkeypatch.setattr(rigcheck, "open_rig", opening)

    def moving(dtheta, dx):
        x = opened[0].physics.x
        opened[0].hand([x[0] + dtheta, 0.0, x[2] + dx, 0.0])
    hand = Hand(moving, lambda x: opened[0].hand([-math.pi, 0.0, x, 0.0]),
                lambda on: opened[0].hand(estop=on))
    got = rig_check(CheckConfig(rig=f"sim:{path}", write=True), hand, clock=VirtualClock())
    assert got["file"] == str(path) and got["pole_counts_per_turn"] == 4096
    assert got["cart_counts"] == pytest.approx(0.10 / 22.75e-6, abs=1)
    assert got["force_per_volt"] == pytest.approx(TRUE_K, rel=0.05)
    assert got["updates"] == {} and not got["written"]
    assert "The rig file matches the bench." in hand.said
    # The sim rig has its switches and e-stop whatever the file's [switches] say.
    everything_checked(hand)
    assert not opened[0].physics.armed and not opened[0].opened


def ni_bench(tmp_path, monkeypatch):
    """A copy of the NI example rig file and the simulated card wired as it says, in place of
    nidaqmx.Task."""
    path = tmp_path / "ni.toml"
    path.write_text((EXAMPLES / "ni_pcie6321.toml").read_text())
    card = SimulatedCard(load_rig_file(path), VirtualClock())
    monkeypatch.setattr(nidaqmx, "Task", card.Task)
    return path, card


def ni_hand(card, **kw):
    def move(dtheta, dx):
        x = card.physics.x
        card.physics.x = [x[0] + dtheta, 0.0, x[2] + dx, 0.0]

    def at(x):
        card.physics.x = [-math.pi, 0.0, x, 0.0]

    def estop(on):
        card.estop_at = -math.inf if on else math.inf
    return Hand(move, at, estop, **kw)


def test_an_ni_card_passes_paced_by_its_sample_clock(tmp_path, monkeypatch):
    path, card = ni_bench(tmp_path, monkeypatch)
    hand = ni_hand(card)
    got = rig_check(CheckConfig(rig=f"nidaqmx:{path}", write=True), hand, clock=card.clock)
    # The cart encoder counts down to the right on this bench (direction -1): the file says
    # so, and the counts come back positive.
    assert got["pole_counts_per_turn"] == 4096
    assert got["cart_counts"] == pytest.approx(0.10 / 22.75e-6, abs=1)
    assert got["force_per_volt"] == pytest.approx(TRUE_K, rel=0.05)
    assert got["updates"] == {} and not got["written"]
    everything_checked(hand)
    # The pulse ran on the card's sample clock at the check's rate (500 Hz, 0.3 s).
    assert card.period == pytest.approx(1 / 500) and card.ticks > 0.3 * 500
    assert any(v > 0.5 for v in card.ao_written)
    assert card.open_tasks == [] and card.volts == 0.0 and not card.physics.armed
    enable = card.rig.actuator.enable
    assert card.lines_out[enable.line] == enable.level(False)


def test_an_ni_card_with_a_reversed_pole_encoder_is_fixed_by_the_write_back(tmp_path,
                                                                             monkeypatch):
    path, card = ni_bench(tmp_path, monkeypatch)
    # The bench is wired the other way round from what the file says.
    card.rig = replace(card.rig, pole_encoder=replace(card.rig.pole_encoder, direction=-1))
    got = rig_check(CheckConfig(rig=f"nidaqmx:{path}", write=True), ni_hand(card),
                    clock=card.clock)
    assert got["pole_counts_per_turn"] == -4096
    assert got["updates"] == {"pole_encoder.direction": -1} and got["written"]
    assert load_rig_file(path).pole_encoder.direction == -1


def test_the_cli_runs_an_ni_card_to_its_first_reading(tmp_path, monkeypatch, capsys):
    path, card = ni_bench(tmp_path, monkeypatch)
    monkeypatch.setattr("sys.stdin", io.StringIO("\n\n"))        # Enter, but no hand
    assert main(["rig-check", "--rig", f"nidaqmx:{path}", "--no-write"]) == 3
    assert "rig-check: stopped: the pole counter moved 0 counts for one turn" \
        in capsys.readouterr().err
    assert card.open_tasks == [] and card.volts == 0.0


def test_samples_whose_time_stands_still_stop_the_pulse_safely():
    rig = SimRig(VirtualClock())
    fresh = rig.read
    rig.read = lambda: replace(fresh(), t=0.0)             # a latch that never moves on
    with pytest.raises(CheckFailed, match="the pulse did not end: the rig's samples stopped "
                                          "at t=0.000 s while its clock ran 0.60"):
        rig_check(CheckConfig(rig="sim"), sim_hand(rig), rig=rig)
    assert not rig.physics.armed and rig._pending == rig._active == zero_code(rig.params)


@pytest.mark.parametrize("rig", ["sim", "sim:examples/rigs/ip02_sim.toml"])
def test_the_cli_on_the_sim_rig_plays_the_hand_and_passes(capsys, monkeypatch, rig):
    """The sim rig has no bench to touch: ``cartpole rig-check --rig sim`` does each prompt's
    move itself (a new user's try found it could never pass)."""
    monkeypatch.chdir(Path(__file__).resolve().parents[2])
    monkeypatch.setattr("builtins.input", lambda prompt="": pytest.fail("asked " + prompt))
    assert main(["rig-check", "--rig", rig, "--no-write"]) == 0
    out, err = capsys.readouterr()
    assert out.count("[sim rig: done by the check]") == 11
    k = float(out.split("force per volt ")[1].split(" N/V")[0])
    assert k == pytest.approx(TRUE_K, rel=0.05) and "passed; not written" in err


@pytest.mark.parametrize("onset", [0.0, 0.002, 0.012])
def test_the_pulse_fit_finds_the_force_whenever_it_started(onset):
    """The cart from rest under F0 against damping c, the force acting from ``onset`` (the sim
    rig's next sample, or later after a stall between the first two samples): the fit gives
    F0 and c back."""
    import numpy as np

    from cartpole.hil.rigcheck import fit_pulse

    m_eff, f0, c = 1.05, 0.8, 9.0
    tau = m_eff / c
    t = np.concatenate(([0.0], np.arange(max(onset, 0.002), 0.3, 0.002)))   # the stall
    s = np.clip(t - onset, 0.0, None)
    x = f0 / c * (s - tau * (1.0 - np.exp(-s / tau)))
    got_f0, got_c = fit_pulse(t, x, m_eff)
    assert got_f0 == pytest.approx(f0, rel=0.01) and got_c == pytest.approx(c, rel=0.02)


def test_each_switch_has_its_own_prompt():
    """One prompt per switch, naming it and what to do, not "for a limit switch: ..."."""
    rig = SimRig(VirtualClock())
    hand = sim_hand(rig)
    rig_check(CheckConfig(rig="sim"), hand, rig=rig)
    p = hand.prompts
    assert p["press_limit_left"] == ("left limit switch: push the cart onto it and hold it; "
                                     "press Enter.")
    assert p["press_limit_right"].startswith("right limit switch: push the cart onto it")
    assert p["press_estop"] == "emergency stop: press its button and hold it; press Enter."
    assert p["release_limit_left"] == ("left limit switch: move the cart back to the centre; "
                                       "press Enter.")
    assert p["release_estop"] == "emergency stop: release its button; press Enter."
    assert not any("for a limit switch" in t for t in p.values())


def _key(tmp_path):
    path = tmp_path / "rig.key"
    path.write_text("ab" * 32 + "\n")
    path.chmod(0o600)
    return path


def test_rig_check_takes_the_key_file_of_a_udp_rig_as_hil_does(capsys, tmp_path):
    import socket

    from cartpole.cli import build_parser

    sub = build_parser()._subparsers._group_actions[0].choices
    # the same flag: one definition, the same help and default in both subcommands
    hil_key, check_key = ([a for a in sub[c]._actions if "--key-file" in a.option_strings][0]
                          for c in ("hil", "rig-check"))
    assert (hil_key.help, hil_key.default, hil_key.metavar) == \
        (check_key.help, check_key.default, check_key.metavar)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as quiet:    # no node answers
        quiet.bind(("127.0.0.1", 0))
        port = quiet.getsockname()[1]
        code = main(["rig-check", "--rig", f"udp://127.0.0.1:{port}", "--key-file",
                     str(_key(tmp_path)), "--no-write"])
    err = capsys.readouterr().err
    # the key was read and the handshake tried with it: a start-up failure
    assert code == 4 and "did not answer the session handshake" in err, err
    assert f"the rig udp://127.0.0.1:{port} did not start" in err
    missing = tmp_path / "none.key"
    assert main(["rig-check", "--rig", "udp://127.0.0.1:9", "--key-file", str(missing)]) == 2
    err = capsys.readouterr().err
    assert f"key file '{missing}' does not exist: start cartpole rig-emulator" in err, err
