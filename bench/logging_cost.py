"""Cost of the MCAP log: the same run with and without it, measured in one process.

Prints the wall time of both (the fastest of --repeat interleaved runs each), the logging share of the
logged run's wall time, the file size and the
messages written. Target: logging <= 25 % of a run's wall time at the default 1 kHz log rate.
Usage: python bench/logging_cost.py [SCENARIO] [--duration S]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import rigsim
from rigsim.outputs.mcaplog import open_run_log


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", nargs="?", default="uncompensated")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    sets = [f"duration_s={args.duration}", "stages=[]"]
    sc = rigsim.load_scenario(args.scenario, sets)
    # interleaved repeats, the fastest of each: the machine's noise (a shared VM) only ever adds time
    plains, loggeds = [], []
    for _ in range(args.repeat):
        plains.append(rigsim.Simulator(sc).run().wall_time_s)
        with tempfile.TemporaryDirectory() as tmp:
            sim = rigsim.Simulator(sc)
            log = open_run_log(Path(tmp) / "log.mcap", sim)
            loggeds.append(sim.run(sinks=[log]).wall_time_s)
            size = (Path(tmp) / "log.mcap").stat().st_size
    plain, logged = min(plains), min(loggeds)
    share = (logged - plain) / logged
    print(f"scenario {sc.name}, {args.duration:g} s simulated, log rate {sc.log_rate_Hz:g} Hz, "
          f"{log.messages} messages, {size / 1e6:.2f} MB")
    print(f"run without log: {plain:7.3f} s wall")
    print(f"run with log:    {logged:7.3f} s wall")
    print(f"logging share of the logged run: {share * 100:5.1f} %  ({(logged - plain) / log.messages * 1e6:.1f} us/message)")


if __name__ == "__main__":
    main()
