"""The live view without a browser: the loop's hooks under a virtual clock (a tune reaches
the force of the very period it is obeyed in, a refusal changes nothing, DISARM stops the
run in the period it is received), the log's lines and the server's checks."""
import asyncio
import json
import os
import time

import aiohttp
import pytest

from cartpole.hil.live import LiveView, read_log_view
from cartpole.hil.live.feed import Disarm, LiveFeed, Tune, command_line
from cartpole.hil.live.server import MAX_CLIENTS
from cartpole.hil.loop import SafeStop
from cartpole.hil.master import HilConfig, read_log, run_hil
from live_run import Run


def config(fmus, tmp_path, name, **kw):
    return HilConfig(controller=str(fmus[0]), log=str(tmp_path / f"{name}.csv"),
                     summary=str(tmp_path / f"{name}.json"), clock="virtual", plots=False,
                     preset="catch", duration=1.0, **kw)


class Scripted(LiveView):
    """A live view whose commands arrive at given periods (the page's, without a page)."""

    def __init__(self, cfg, script):
        super().__init__(cfg)
        feed, script = self.feed, dict(script)
        obey = feed.between_steps

        def between_steps(k, t):
            if k in script:
                feed.inject(script.pop(k))
            obey(k, t)
        feed.between_steps = between_steps


def run(fmus, tmp_path, name, script=()):
    """A virtual-clock run with a live view whose server is not started: its feed's pipe
    takes the rows (a second's fit in it), nobody reads them."""
    cfg = config(fmus, tmp_path, name)
    view = Scripted(cfg, script)
    try:
        return run_hil(cfg, live=view), read_log(cfg.log), view
    finally:
        view.feed.close()
        for fd in view.feed.server_fds:
            os.close(fd)


def test_a_tune_reaches_the_force_of_the_period_it_is_obeyed_in(fmus, tmp_path):
    plain, plain_log, _ = run(fmus, tmp_path, "plain")
    s, log, view = run(fmus, tmp_path, "tuned", {300: Tune("L1", 150.0, 0.0)})
    assert s["stop_reason"] == plain["stop_reason"] == "duration reached"
    i = log["k"].index(300)
    assert log["u"][:i] == plain_log["u"][:i]
    assert log["u"][i] != plain_log["u"][i]
    old = s["controller_parameters"]["L1"]                 # what ran at the start
    assert s["live"]["tunes"] == [{"k": 300, "t": pytest.approx(0.3), "name": "L1",
                                   "old": old, "new": 150.0}]
    lines = [ln for ln in open(tmp_path / "tuned.csv") if ln.startswith("#,tune")]
    assert [ln.rstrip() for ln in lines] == [f"#,tune,300,0.300000,L1,{old!r},150.0"]
    rows, end = read_log_view(tmp_path / "tuned.csv")
    assert end["tunes"] == [{"k": 300, "t": 0.3, "name": "L1", "old": old, "new": 150.0}]
    assert end["stop_reason"] == "duration reached"
    assert [r[0] for r in rows[:3]] == [0, 20, 40]         # 50 Hz of the 1 kHz loop
    assert view.feed.tunable["L1"][0] == 150.0


def test_a_refused_tune_is_logged_with_its_message_and_changes_nothing(fmus, tmp_path):
    _, plain_log, _ = run(fmus, tmp_path, "plain")
    s, log, _ = run(fmus, tmp_path, "refused", {300: Tune("L1", -5.0, 0.0)})
    assert log["u"] == plain_log["u"]
    assert s["live"]["tunes"] == []
    (refused,) = s["live"]["refused"]
    assert (refused["name"], refused["old"], refused["requested"]) == (
        "L1", s["controller_parameters"]["L1"], -5.0)
    assert "L1=-5.0 is not allowed: it must be > 0" in refused["message"]
    assert read_log_view(tmp_path / "refused.csv")[1]["refused"][0]["message"] == \
        refused["message"]


def test_disarm_stops_the_run_in_the_period_it_is_received(fmus, tmp_path):
    s, log, _ = run(fmus, tmp_path, "disarm", {400: Disarm(0.0)})
    assert s["stop_reason"].startswith("operator: DISARM from the live view: obeyed at "
                                       "period 400 (t=0.400 s)")
    assert not s["duration_reached"]
    assert log["k"][-1] == 399 and s["live"]["disarm"]["period"] == 400
    last = open(tmp_path / "disarm.csv").read().strip().splitlines()[-1]
    assert last == f"#,stop: {s['stop_reason']}"


def test_the_loop_never_waits_for_a_server_that_reads_nothing():
    feed = LiveFeed(1000.0)
    rows_fd, commands_fd = feed.server_fds
    try:
        t = time.perf_counter()
        for k in range(0, 20 * 5000, 20):               # ~1 MB: far beyond the pipe's 64 KiB
            feed.period(k, k * 1e-3, 0.1, 0.2, 1.0, 1.0, True, 5e-6, 0)
        worst = (time.perf_counter() - t) / 5000
        assert feed.dropped > 3000 and worst < 1e-3
        first = os.read(rows_fd, 4096).split(b"\n")[0]
        assert json.loads(first) == {"r": [0, 0.0, 0.1, 0.2, 1.0, 1.0, True, 5.0, 0]}
        feed.between_steps(0, 0.0)                          # no command: returns at once
        os.write(commands_fd, command_line(Disarm(time.perf_counter())))
        with pytest.raises(SafeStop, match="operator: DISARM"):
            feed.between_steps(1, 1e-3)
    finally:
        feed.close()
        os.close(rows_fd)
        os.close(commands_fd)


# ---- the server's checks, its own process, on a feed no loop reads: nothing may reach it

class Served:
    def __init__(self, tmp_path):
        self.view = LiveView(HilConfig(log=str(tmp_path / "log.csv"), plots=False))
        self.view.start()
        self.token, self.port = self.view.token, self.view.port

    def close(self):
        counts = self.view.summary()["requests"]
        received = self.view.feed._next_command()
        self.view.close(0.0)
        return counts, received


def serve(tmp_path):
    server = Served(tmp_path)
    return server, server


async def _requests(server):
    base = f"http://127.0.0.1:{server.port}"
    out = {}
    async with aiohttp.ClientSession() as s:
        async with s.get(f"{base}/?token=wrong") as r:
            out["page_wrong_token"] = r.status
        async with s.get(f"{base}/") as r:
            out["page_no_token"] = r.status
        async with s.get(f"{base}/?token={server.token}", headers={"Host": "evil.example"}) as r:
            out["rebinding_host"] = r.status
        async with s.get(f"{base}/?token={server.token}") as r:
            out["page"] = r.status
        async with s.get(f"{base}/static/..%2f..%2fserver.py") as r:
            out["traversal"] = r.status
        for token, origin in (("wrong", None), (server.token, "http://evil.example")):
            try:
                headers = {"Origin": origin} if origin else {}
                async with s.ws_connect(f"{base}/ws?token={token}", headers=headers) as ws:
                    await ws.send_str(json.dumps({"type": "disarm"}))
                out[f"ws_{origin or 'token'}"] = "open"
            except aiohttp.WSServerHandshakeError as exc:
                out[f"ws_{origin or 'token'}"] = exc.status
        async with s.ws_connect(f"{base}/ws?token={server.token}") as ws:
            hello = json.loads((await ws.receive()).data)
            out["hello"] = hello["type"]
            await ws.send_str("x" * 5000)               # beyond MAX_MESSAGE: closed
            out["oversize"] = (await ws.receive()).type.name
        sockets = [await s.ws_connect(f"{base}/ws?token={server.token}")
                   for _ in range(MAX_CLIENTS)]
        try:
            await s.ws_connect(f"{base}/ws?token={server.token}")
            out["over_cap"] = "open"
        except aiohttp.WSServerHandshakeError as exc:
            out["over_cap"] = exc.status
        for ws in sockets:
            await ws.close()
    return out


def test_the_server_refuses_and_counts_what_lacks_the_token_host_or_origin(tmp_path):
    server, _ = serve(tmp_path)
    try:
        out = asyncio.run(_requests(server))
    finally:
        c, received = server.close()
    assert out == {"page_wrong_token": 403, "page_no_token": 403, "rebinding_host": 421,
                   "page": 200, "traversal": 404, "ws_token": 403,
                   "ws_http://evil.example": 403, "hello": "hello", "oversize": "CLOSE",
                   "over_cap": 503}
    assert received is None                                 # nothing reached the loop
    assert (c["refused_token"], c["refused_host"], c["refused_origin"],
            c["refused_over_cap"]) == (3, 1, 1, 1), c
    assert c["refused_oversize"] >= 1 and c["commands"] == 0


async def _command(server, payload):
    async with aiohttp.ClientSession() as s:
        async with s.ws_connect(f"http://127.0.0.1:{server.port}/ws?token={server.token}") as ws:
            await ws.receive()                              # hello
            await ws.send_str(payload)
            msg = await ws.receive(timeout=5)
            return json.loads(msg.data)


MALFORMED = [('{"type": "arm"}', "commands: disarm, tune"),
             ('{"type": "tune", "name": "L1", "value": "60"}', "must be a finite number"),
             ('{"type": "tune", "name": "L1", "value": 1e999}', "must be a finite number"),
             ("not json", "commands: disarm, tune")]


def test_the_page_can_never_arm_and_a_malformed_command_is_answered(tmp_path):
    server, _ = serve(tmp_path)
    try:
        replies = [asyncio.run(_command(server, payload)) for payload, _ in MALFORMED]
    finally:
        counts, received = server.close()
    for reply, (_, says) in zip(replies, MALFORMED):
        assert reply["type"] == "refused" and says in reply["message"]
    assert received is None and counts["refused_commands"] == len(MALFORMED)


async def _flood(port, token, requests, sockets):
    """Requests without the token and sockets beyond the cap, bounded in count and time."""
    import aiohttp

    base = f"http://127.0.0.1:{port}"
    status = {}
    async with aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=20)) as s:
        async def one(i):
            try:
                async with s.get(f"{base}/?token=guess{i}") as r:
                    status[r.status] = status.get(r.status, 0) + 1
            except aiohttp.ClientError:
                status["error"] = status.get("error", 0) + 1
        for start in range(0, requests, 50):
            await asyncio.gather(*(one(i) for i in range(start, min(requests, start + 50))))
        opened = []
        for _ in range(sockets):
            try:
                opened.append(await s.ws_connect(f"{base}/ws?token={token}"))
            except aiohttp.WSServerHandshakeError as exc:
                status[f"ws {exc.status}"] = status.get(f"ws {exc.status}", 0) + 1
        for ws in opened:
            await ws.send_str('{"type": "tune", "name": "L1", "value": "x"}')
        for ws in opened:
            await ws.close()
    return status


@pytest.mark.realtime
def test_a_request_flood_changes_nothing_and_the_loop_runs_every_period(fmus, tmp_path):
    run = Run(fmus, tmp_path, 4.0)
    time.sleep(0.5)
    status = asyncio.run(_flood(run.view.port, run.view.token, 1500, 20))
    s = run.join()
    assert s["stop_reason"] == "duration reached"
    assert s["live"]["tunes"] == s["live"]["refused"] == [] and "disarm" not in s["live"]
    req = s["live"]["requests"]
    assert status.get(403, 0) + status.get(503, 0) == 1500, status
    assert req["refused_token"] == status.get(403, 0)
    assert status["ws 503"] == 20 - 16 and req["refused_over_cap"] >= 4
    assert req["commands"] == 0 and req["refused_commands"] == 16


def test_rig_check_draws_its_readings_and_obeys_disarm_in_the_pulse():
    import math

    from cartpole.hil.rig import VirtualClock
    from cartpole.hil.rigcheck import CheckConfig, CheckFailed, rig_check
    from cartpole.hil.rigs.sim import SimRig
    from plant.rig import zero_code
    from test_rig_check import sim_hand

    class View:                       # a live view's feed, its server's ends read here
        feed = LiveFeed(50.0)

    rig = SimRig(VirtualClock())
    hand = sim_hand(rig)
    obey = View.feed.between_steps
    pulse_reads = []

    def between_steps(k, t):          # the operator presses DISARM 0.2 s into the pulse
        if hand.steps[-1:] == ["pulse"]:
            pulse_reads.append(k)
            if len(pulse_reads) == 200:
                View.feed.inject(Disarm(time.perf_counter()))
        obey(k, t)
    View.feed.between_steps = between_steps
    rows_fd, commands_fd = View.feed.server_fds
    try:
        with pytest.raises(CheckFailed, match="operator: DISARM from the live view"):
            rig_check(CheckConfig(rig="sim", pulse_s=1.0), hand, rig=rig, live=View)
        rows = [json.loads(line)["r"] for line in os.read(rows_fd, 1 << 16).splitlines()]
    finally:
        View.feed.close()
        os.close(rows_fd)
        os.close(commands_fd)
    assert hand.steps[-1] == "pulse" and len(pulse_reads) == 200
    assert not rig.physics.armed and rig._pending == rig._active == zero_code(rig.params)
    assert all(math.isfinite(r[2]) and math.isfinite(r[3]) for r in rows)
    pulse = [r for r in rows if r[4] > 0]           # the pulse's force, drawn at 50 Hz
    assert len(pulse) >= 5 and pulse[-1][3] > pulse[0][3]           # the cart moved right
    assert all(b[1] - a[1] >= 0.02 - 1e-9 for a, b in zip(pulse, pulse[1:]))
