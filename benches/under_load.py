"""Run a benchmark with another process busy beside it: the "under load" rows.

Usage: python benches/under_load.py [--busy 1] -- python benches/bench_vi.py --perturbed

Starts ``--busy`` processes that each spin on one core (a pure-Python loop: no memory
traffic, so what the benchmark loses is a core, not bandwidth) and, with ``--stream``,
processes that stream a 1 GiB array instead (what it loses is bandwidth as well). Then it
runs the command, stops the load, and prints the load average before and after, so a
table taken this way says what the load was. The command's own output is passed through.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import subprocess
import sys
import time


def _spin(stop: mp.synchronize.Event) -> None:
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


def _stream(stop: mp.synchronize.Event) -> None:
    import numpy as np

    a = np.ones(1 << 27)  # 1 GiB of float64
    while not stop.is_set():
        a.sum()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--busy", type=int, default=1, help="spinning processes (one core each)")
    ap.add_argument("--stream", type=int, default=0, help="processes streaming 1 GiB arrays")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="-- the benchmark to run")
    a = ap.parse_args()
    cmd = a.command[1:] if a.command[:1] == ["--"] else a.command
    if not cmd:
        ap.error("command: give the benchmark to run after --")
    if a.busy < 0 or a.stream < 0:
        ap.error("--busy and --stream: must be at least 0")
    stop = mp.Event()
    procs = [mp.Process(target=_spin, args=(stop,), daemon=True) for _ in range(a.busy)]
    procs += [mp.Process(target=_stream, args=(stop,), daemon=True) for _ in range(a.stream)]
    load0 = os.getloadavg()
    for p in procs:
        p.start()
    time.sleep(2.0)  # let the load start before the benchmark does
    print(
        f"# under load: {a.busy} spinning and {a.stream} streaming processes; "
        f"load average before {load0[0]:.2f}",
        flush=True,
    )
    try:
        rc = subprocess.call(cmd)
    finally:
        load1 = os.getloadavg()
        stop.set()
        for p in procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
    print(f"# load average at the end {load1[0]:.2f} (1 min)", flush=True)
    return rc


if __name__ == "__main__":
    sys.exit(main())
