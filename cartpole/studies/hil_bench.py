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
tabs of a headless Chromium (:func:`live_cost`). ``--page FILE``: instead, the real-time
page (:func:`realtime_runs`, :func:`realtime_page`): for each count of ``--hogs``
(CPU-bound processes started beside it), the bare loop, then a catch and a swing-up over
UDP against the emulator and a swing-up on the sim rig on the real clock.
Nothing is asserted: these are figures of this machine.
"""
from __future__ import annotations

import contextlib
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


@contextlib.contextmanager
def emulator(duration: float, priority: str, place_deg: float | None = 6.0):
    """A ``cartpole rig-emulator`` process on a free loopback port for ``duration`` s
    (and some to spare); yields its ``udp://`` URL and stops it on the way out."""
    argv = [sys.executable, "-m", "cartpole", "rig-emulator", "--port", "0",
            "--duration", str(duration + 15), "--priority", priority]
    if place_deg is not None:
        argv += ["--place-deg", str(place_deg)]
    node = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        yield "udp://127.0.0.1:" + node.stdout.readline().rsplit(":", 1)[1].strip()
    finally:
        node.terminate()
        node.wait(timeout=10)


@contextlib.contextmanager
def hogs(n: int):
    """``n`` CPU-bound processes (``while 1: pass``) for the time of the block."""
    procs = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(n)]
    try:
        time.sleep(0.5 if n else 0.0)         # running before the measurement starts
        yield
    finally:
        for proc in procs:
            proc.kill()
            proc.wait(timeout=10)


# The real-time page's runs: label, rig ("udp": the emulator), preset.
REALTIME_RUNS = (("catch over UDP", "udp", "catch"), ("swing-up over UDP", "udp", "swingup"),
                 ("swing-up, sim rig, real clock", "sim", "swingup"))


def realtime_runs(duration: float, rate: float, priority: str, controller: str,
                  hog_counts=(0, 2)) -> list[dict]:
    """For each count of hogs (:func:`hogs`): the bare loop, then each of
    :data:`REALTIME_RUNS` for ``duration`` s at ``rate``; one dict per run: ``hogs``,
    ``run``, and the run's summary (``bare``: :func:`bare_loop`'s figures)."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in hog_counts:
            with hogs(n):
                with scheduling(priority) as got:
                    bare = bare_loop(duration, rate)
                rows.append({"hogs": n, "run": "bare paced loop", "scheduling": got,
                             "bare": bare})
                for label, rig, preset in REALTIME_RUNS:
                    log = Path(tmp) / f"{n}_{preset}_{rig}.csv"
                    with contextlib.ExitStack() as stack:
                        url = rig if rig == "sim" else stack.enter_context(emulator(
                            duration, priority, 6.0 if preset == "catch" else None))
                        s = run_hil(HilConfig(rig=url, controller=controller, rate=rate,
                                              duration=duration, log=str(log), plots=False,
                                              priority=priority, preset=preset,
                                              clock="real"))
                    rows.append({"hogs": n, "run": label, "summary": s})
    return rows


def realtime_page(rows: list[dict], command: str, written_to: str, duration: float,
                  rate: float, priority: str) -> str:
    """:func:`realtime_runs`' rows as a results page."""
    from cartpole.results.outputs import page_header

    lines = [page_header(command, written_to), "# Real-time figures of the HIL loop\n",
             f"Each run {duration:g} s at {rate:g} Hz, `--priority {priority}`, default "
             "settings; \"hogs\": CPU-bound processes (`python3 -c 'while 1: pass'`) beside "
             "it. The bare paced loop does no work: what this machine's scheduler allows. "
             "A run that stops on a timing bound stopped safely (zero, then disarm); the "
             "stop says which bound and when.\n",
             "| hogs | run | stop | balanced | periods | overruns | lateness p99 [us] | "
             "max [ms] | longest silence [ms] | most time lost in `tau` [ms] | most "
             "overruns in a row | max \\|x\\| [m] |",
             "|---:|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        if "bare" in r:
            b = r["bare"]
            lines.append(f"| {r['hogs']} | {r['run']} ({r['scheduling']}) | - | - | "
                         f"{b['periods']} | {b['missed']} | {b['p99_us']:.0f} | "
                         f"{b['max_us'] / 1e3:.1f} | - | - | - | - |")
            continue
        s = r["summary"]
        t = s["timing"]
        lines.append(f"| {r['hogs']} | {r['run']} | {s['stop_reason']} | "
                     f"{'yes' if s['balanced'] else 'no'} | {s['samples']} | "
                     f"{s['overruns']} | {s['lateness_us']['p99']:.0f} | "
                     f"{s['lateness_us']['max'] / 1e3:.1f} | {t['silence_max_s'] * 1e3:.1f} | "
                     f"{t['lateness_max_s'] * 1e3:.1f} | {t['late_periods_max']} | "
                     f"{s['max_abs_x_m']:.3f} |")
    from cartpole.results.outputs import load_average, machine
    lines.append(f"\nMachine: {machine()}; load average {load_average()} when it ended "
                 "(other processes' load counts, as on a shared bench PC).")
    return "\n".join(lines) + "\n"


def live_page(r: dict, command: str, written_to: str, duration: float, rate: float) -> str:
    """:func:`live_cost`'s figures as a results page."""
    from cartpole.results.outputs import load_average, machine, page_header

    lines = [page_header(command, written_to), "# The live view's cost to the loop\n",
             f"Two sim-rig catches on the real clock, {duration:g} s each at {rate:g} Hz, one "
             "after the other: the live view's page closed (no `--live`), then open in "
             f"{r['open']['pages']} headless Chromium tab(s) attached before the run started "
             f"(scheduling: {r['open']['scheduling']}). Lateness: how late each period's read "
             "came after its deadline.\n",
             "| page | lateness p50 [us] | p99 [us] | p99.9 [us] | max [us] | overruns | "
             "stop |", "|---|---:|---:|---:|---:|---|---|"]
    for name, label in (("closed", "closed"), ("open", f"open, {r['open']['pages']} tab(s)")):
        f = r[name]
        lines.append(f"| {label} | {f['p50_us']:.0f} | {f['p99_us']:.0f} | "
                     f"{f['p999_us']:.0f} | {f['max_us']:.0f} | {f['overruns']} of "
                     f"{f['periods_run']} | {f['stop_reason']} |")
    lines.append(f"\nRows the page's feed dropped: {r['open']['rows_dropped']} (the feed "
                 "drops rows rather than wait; the log keeps every one). Machine: "
                 f"{machine()}; load average {load_average()} when it ended.")
    return "\n".join(lines) + "\n"


def report(duration: float = 60.0, rate: float = 1000.0, priority: str = "realtime",
           plots: bool = False, controller_fmu: str = paths.CONTROLLER_FMU,
           json_path: str | None = None, live: bool = False, tabs: int = 1,
           page: str | None = None, hog_counts=(0, 2), command: str = "cartpole hil-bench") -> int:
    """Measure and print: the bare loop beside the HIL loop over UDP, or (``plots``) the
    cost of the log's figures, or (``page``) the real-time page; also into ``json_path``.
    ``cartpole hil-bench`` runs it."""
    if page and not live:
        rows = realtime_runs(duration, rate, priority, controller_fmu, hog_counts)
        text = realtime_page(rows, command, page, duration, rate, priority)
        write_text(page, text, "--page")
        print(text)
        if json_path:
            write_text(json_path, json.dumps(rows, indent=2, default=str), "--json")
        return 0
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
            write_text(json_path, json.dumps(r, indent=2), "--json")
        if page:
            write_text(page, live_page(r, command, page, duration, rate), "--page")
        return 0
    with scheduling(priority) as got:
        bare = bare_loop(duration, rate)
    bare["scheduling"] = got
    with emulator(duration, priority) as url, tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        s = run_hil(HilConfig(rig=url, controller=controller_fmu, rate=rate,
                              duration=duration, log=str(Path(tmp) / "log.csv"),
                              plots=False, priority=priority))
        wall = time.perf_counter() - t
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


__all__ = ["bare_loop", "plot_time", "live_cost", "report", "emulator", "hogs",
           "REALTIME_RUNS", "realtime_runs", "realtime_page", "live_page"]
