"""Real-time figures of the HIL loop, measured side by side with a bare loop.

    cartpole hil-bench [--stop-time 60] [--rate 1000] [--priority normal]
    cartpole hil-bench --plots [--stop-time 60]
    cartpole hil-bench --live [--stop-time 60] [--tabs 1]

1. a bare Python loop paced like the HIL master (sleep to 150 us before the
   deadline, then spin), doing nothing: what this machine's scheduler allows;
2. ``cartpole hil --rig udp://...`` against a ``cartpole rig-emulator``
   process for the same time, catch preset.

Both at ``--priority`` (realtime: SCHED_FIFO where permitted). Prints the
lateness percentiles and missed periods of both. ``--plots``: instead, the
time ``plot_log`` takes for the log of a ``--stop-time`` s swing-up (virtual
clock; matplotlib's import counted when this process had not imported it).
``--live``: instead, what the live view costs the loop: two sim-rig real-clock catches
of ``--stop-time`` s one after the other, the page closed, then open in ``--tabs``
tabs of a headless Chromium (:func:`live_cost`).
Nothing is asserted: these are figures of this machine.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cartpole.results.outputs import write_text
from cartpole.cosim import paths
from cartpole.hil.loop import LatenessHistogram, Pacer
from cartpole.hil.master import HilConfig, plot_log, read_log, run_hil
from cartpole.hil.rig import RealClock, scheduling


def bare_loop(duration: float, rate: float) -> dict:
    """The HIL loop's pacing (:class:`cartpole.hil.loop.Pacer`) with no work: its lateness."""
    clock = RealClock()
    hist = LatenessHistogram()
    period = 1.0 / rate
    missed = 0
    pacer = Pacer(clock, period, max_late_periods=1, stats=None)    # deadlines only
    for k in range(int(duration * rate)):
        deadline = pacer.deadline(k)
        late = clock.now() - deadline
        hist.add(late * 1e6)
        missed += late > period
    return {"periods": hist.n, "missed": missed, "p50_us": hist.percentile(50),
            "p99_us": hist.percentile(99), "p999_us": hist.percentile(99.9),
            "max_us": hist.max_us}


def plot_time(duration: float, controller: str) -> dict:
    """Seconds ``plot_log`` takes for the log of a ``duration`` s virtual-clock swing-up."""
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "hil.csv"
        cfg = HilConfig(controller=controller, clock="virtual", preset="swingup",
                        duration=duration, log=str(log), plots=False)
        run_hil(cfg)
        hist = LatenessHistogram()
        for us in read_log(log, ("lateness_us",))["lateness_us"]:
            hist.add(us)
        fresh = "matplotlib" not in sys.modules
        t = time.perf_counter()
        plot_log(log, hist, Path(tmp) / "hil", cfg, "duration reached")
        return {"rows": hist.n, "plot_s": time.perf_counter() - t,
                "matplotlib_import_included": fresh}


def _figures(s: dict) -> dict:
    return {"periods_run": s["samples"], "overruns": s["overruns"],
            **{f"{k}_us": v for k, v in s["lateness_us"].items()},
            "stop_reason": s["stop_reason"], "scheduling": s["scheduling"]}


def live_cost(duration: float, rate: float, priority: str, controller: str,
              tabs: int = 1) -> dict:
    """Lateness and overruns of a sim-rig real-clock catch with the live view's page closed
    (no ``--live``), then open in ``tabs`` headless Chromium processes attached before the run
    starts; ``pages``: the sockets the server had (each tab's)."""
    from cartpole.hil.live import LiveView
    from cartpole.hil.live.browser import open_headless

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        def config(name):
            return HilConfig(controller=controller, rate=rate, duration=duration,
                             log=str(Path(tmp) / f"{name}.csv"), plots=False,
                             priority=priority, preset="catch")
        out["closed"] = _figures(run_hil(config("closed")))
        cfg = config("open")
        view = LiveView(cfg)
        url = view.start()
        browsers = [open_headless(url, Path(tmp) / f"profile{i}") for i in range(tabs)]
        try:
            until = time.monotonic() + 30.0
            while view.requests().get("sockets", 0) < tabs and time.monotonic() < until:
                time.sleep(0.1)
            s = run_hil(cfg, live=view)
        finally:
            for browser in browsers:
                browser.terminate()
                browser.wait(timeout=10)
            view.close(0.0)
        out["open"] = {**_figures(s), "pages": s["live"]["requests"]["sockets"],
                       "rows_dropped": s["live"]["rows_dropped"]}
    return out


def report(duration: float = 60.0, rate: float = 1000.0, priority: str = "realtime",
           plots: bool = False, controller_fmu: str = paths.CONTROLLER_FMU,
           json_path: str | None = None, live: bool = False, tabs: int = 1) -> int:
    """Measure and print: the bare loop beside the HIL loop over UDP, or (``plots``) the
    cost of the log's figures; also into ``json_path``. ``cartpole hil-bench`` runs it."""
    if plots:
        r = plot_time(duration, controller_fmu)
        print(f"plot_log of a {duration:g} s log ({r['rows']} rows): {r['plot_s']:.2f} s"
              + (" (matplotlib's import included)" if r["matplotlib_import_included"] else ""))
        if json_path:
            write_text(json_path, json.dumps(r, indent=2), "--json")
        return 0
    if live:
        r = live_cost(duration, rate, priority, controller_fmu, tabs)
        print(f"sim-rig real-clock catch, {duration:g} s at {rate:g} Hz: the live view's page "
              "closed and open")
        print(f"{'':26s} {'p50':>7s} {'p99':>7s} {'p99.9':>7s} {'max':>8s}  overruns")
        for name, label in (("closed", "page closed"),
                            ("open", f"page open ({r['open']['pages']} tab(s))")):
            f = r[name]
            print(f"{label:26s} {f['p50_us']:7.0f} {f['p99_us']:7.0f} {f['p999_us']:7.0f} "
                  f"{f['max_us']:8.0f}  {f['overruns']} of {f['periods_run']}; stop: "
                  f"{f['stop_reason']}")
        closed, opened = r["closed"]["p99_us"], r["open"]["p99_us"]
        print(f"p99 lateness open/closed: {opened / max(closed, 1.0):.2f} "
              f"(scheduling: {r['open']['scheduling']})")
        if json_path:
            Path(json_path).write_text(json.dumps(r, indent=2))
        return 0
    with scheduling(priority) as got:
        bare = bare_loop(duration, rate)
    bare["scheduling"] = got
    node = subprocess.Popen([sys.executable, "-m", "cartpole", "rig-emulator", "--port", "0",
                             "--place-deg", "6", "--duration", str(duration + 15),
                             "--priority", priority],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        url = "udp://127.0.0.1:" + node.stdout.readline().rsplit(":", 1)[1].strip()
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            s = run_hil(HilConfig(rig=url, controller=controller_fmu, rate=rate,
                                  duration=duration, log=str(Path(tmp) / "log.csv"),
                                  plots=False, priority=priority))
            wall = time.perf_counter() - t
    finally:
        node.terminate()
        node.wait(timeout=10)
    hil = {"periods_run": s["samples"], "overruns": s["overruns"], "stale": s["stale_samples"],
           **{f"{k}_us": v for k, v in s["lateness_us"].items()}, "stop_reason": s["stop_reason"],
           "wall_s": wall, "scheduling": s["scheduling"]}
    print(f"{'':14s} {'p50':>8s} {'p99':>8s} {'p99.9':>8s} {'max':>9s}  missed/overruns")
    print(f"{'bare loop':14s} {bare['p50_us']:8.0f} {bare['p99_us']:8.0f} {bare['p999_us']:8.0f} "
          f"{bare['max_us']:9.0f}  {bare['missed']} of {bare['periods']}")
    print(f"{'hil over udp':14s} {hil['p50_us']:8.0f} {hil['p99_us']:8.0f} {hil['p999_us']:8.0f} "
          f"{hil['max_us']:9.0f}  {hil['overruns']} of {hil['periods_run']}, stop: "
          f"{hil['stop_reason']}")
    print(f"scheduling: {got}")
    if json_path:
        write_text(json_path, json.dumps({"bare": bare, "hil": hil}, indent=2), "--json")
    return 0


__all__ = ["bare_loop", "plot_time", "live_cost", "report"]
