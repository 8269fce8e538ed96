"""Cost of writing a run's MCAP log alone: a run folder's signals and series written again through
:class:`rigsim.outputs.mcaplog.McapLog` in the simulator's blocks (``FLUSH_EVERY_S`` of simulated time:
the series samples, then the rows), the 3D scene included, with no simulation around it.

Prints the fastest of --repeat writes in CPU time of this process (on a shared machine the wall time
moves with the others' load; the CPU time much less), per message and per simulated second. Usage: python bench/log_write_cost.py RUN_FOLDER [--repeat N]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from rigsim.outputs.mcaplog import McapLog
from rigsim.simulation.simulator import FLUSH_EVERY_S


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    with np.load(args.run / "signals.npz") as z:
        names = list(z.files)
        rows = np.column_stack([z[n] for n in names])
    series = {}
    if (args.run / "series.npz").exists():
        with np.load(args.run / "series.npz") as z:
            times = {n: n.rsplit("_", 1)[0] + "_time_s" for n in z.files}  # grnn/weights_m: grnn/weights_time_s
            series = {n: (z[times[n]], z[n]) for n in z.files if times[n] in z.files}
    xml = (args.run / "model.xml").read_text()
    t = rows[:, names.index("time_s")]
    step = max(1, int(round(FLUSH_EVERY_S / (t[1] - t[0]))))
    best, messages = float("inf"), 0
    for _ in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.process_time()
            log = McapLog(Path(tmp) / "log.mcap", names, {"rigsim": {"k": "v"}}, {"model.xml": xml},
                          series=tuple(series))
            for a in range(0, len(t), step):
                t_end = t[min(a + step, len(t)) - 1]
                for name, (st, sv) in series.items():
                    k = (st > (t[a - 1] if a else -np.inf)) & (st <= t_end)
                    log.write_series(name, st[k], sv[k])
                log.write_block(t[a:a + step], rows[a:a + step])
            log.close("completed", {"x": 1})
            best = min(best, time.process_time() - t0)
            messages = log.messages
    sim_s = t[-1] - t[0]
    print(json.dumps({"run": str(args.run), "simulated_s": round(float(sim_s), 3), "messages": messages,
                      "write_cpu_s": round(best, 4), "us_per_message": round(best / messages * 1e6, 3),
                      "ms_per_simulated_s": round(best / sim_s * 1e3, 3)}))


if __name__ == "__main__":
    main()
