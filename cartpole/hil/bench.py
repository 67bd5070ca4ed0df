"""Real-time figures of the HIL loop, measured side by side with a bare loop.

    python -m cartpole.hil.bench [--duration 60] [--rate 1000]

1. a bare Python loop paced like the HIL master (sleep to 150 us before the
   deadline, then spin), doing nothing: what this machine's scheduler allows;
2. ``cartpole hil --rig udp://...`` against a ``cartpole rig-emulator``
   process for the same time, catch preset.

Prints the lateness percentiles and missed periods of both.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .master import HilConfig, LatenessHistogram, run_hil
from .rig import RealClock


def bare_loop(duration: float, rate: float) -> dict:
    clock = RealClock()
    hist = LatenessHistogram()
    period = 1.0 / rate
    missed = 0
    t0 = clock.now()
    for k in range(int(duration * rate)):
        deadline = t0 + k * period
        clock.sleep_until(deadline)
        late = clock.now() - deadline
        hist.add(late * 1e6)
        missed += late > period
    return {"periods": hist.n, "missed": missed, "p50_us": hist.percentile(50),
            "p99_us": hist.percentile(99), "p999_us": hist.percentile(99.9),
            "max_us": hist.max_us}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--controller-fmu", default="dist/CartPoleController.fmu")
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args(argv)
    bare = bare_loop(args.duration, args.rate)
    node = subprocess.Popen([sys.executable, "-m", "cartpole.cli", "rig-emulator", "--port", "0",
                             "--place-deg", "6", "--duration", str(args.duration + 15)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        url = "udp://127.0.0.1:" + node.stdout.readline().rsplit(":", 1)[1].strip()
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            s = run_hil(HilConfig(rig=url, controller=args.controller_fmu, rate=args.rate,
                                  duration=args.duration, log=str(Path(tmp) / "log.csv"),
                                  plots=False))
            wall = time.perf_counter() - t
    finally:
        node.terminate()
        node.wait(timeout=10)
    hil = {"periods_run": s["samples"], "overruns": s["overruns"], "stale": s["stale_samples"],
           **{f"{k}_us": v for k, v in s["lateness_us"].items()}, "stop_reason": s["stop_reason"],
           "wall_s": wall}
    print(f"{'':14s} {'p50':>8s} {'p99':>8s} {'p99.9':>8s} {'max':>9s}  missed/overruns")
    print(f"{'bare loop':14s} {bare['p50_us']:8.0f} {bare['p99_us']:8.0f} {bare['p999_us']:8.0f} "
          f"{bare['max_us']:9.0f}  {bare['missed']} of {bare['periods']}")
    print(f"{'hil over udp':14s} {hil['p50_us']:8.0f} {hil['p99_us']:8.0f} {hil['p999_us']:8.0f} "
          f"{hil['max_us']:9.0f}  {hil['overruns']} of {hil['periods_run']}, stop: "
          f"{hil['stop_reason']}")
    if args.json:
        Path(args.json).write_text(json.dumps({"bare": bare, "hil": hil}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
