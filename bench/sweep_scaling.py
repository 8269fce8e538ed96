"""Wall time of one sweep with 1 and with 2 local workers (and optionally Ray), measured in one run.

Prints both wall times and the speedup. Target on the 2-core machine: speedup >= 1.7. Also prints the
machine's own ceiling: one simulation alone against two independent ones at once (in separate
processes, no sweep machinery); on a machine whose two cores slow each other down, that ratio bounds
any sweep's speedup.
Usage: python bench/sweep_scaling.py [--points N] [--duration S] [--ray]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from rigsim.sweep import LocalExecutor, RayExecutor, SweepRunner, load_sweep


def _one(duration: float) -> float:
    import rigsim

    sim = rigsim.Simulator(rigsim.load_scenario("imperfections", [f"duration_s={duration}"]))
    return sim.run().wall_time_s


def hardware_ceiling(duration: float) -> float:
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(2) as ex:
        ex.submit(_one, 0.1).result()  # warm both workers up
        ex.submit(_one, 0.1).result()
        solo = ex.submit(_one, duration).result()
        both = [f.result() for f in [ex.submit(_one, duration), ex.submit(_one, duration)]]
    return 2 * solo / max(both)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=8)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--ray", action="store_true", help="also time a local Ray runtime with 2 workers")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scaling.toml"
        offsets = ", ".join(f"{k * 5e-6:.1e}" for k in range(args.points))
        path.write_text(f'name = "scaling"\nbase = "imperfections"\nset = {{ duration_s = {args.duration} }}\n'
                        f'[grid]\n"imperfections.ema1.lvdt_offset_m" = [{offsets}]\n')
        sw = load_sweep(path)
        # start-up out of the figures: the forkserver (imports, compiled loop) starts once per process
        warm = Path(tmp) / "warm.toml"
        warm.write_text('name = "warm"\nbase = "imperfections"\nset = { duration_s = 0.01 }\n'
                        '[grid]\n"imperfections.ema1.lvdt_offset_m" = [0.0, 1e-6]\n')
        t0 = time.perf_counter()
        SweepRunner(load_sweep(warm), Path(tmp) / "warm").run(LocalExecutor(2))
        print(f"start-up (forkserver, imports, compiled loop; once per process): {time.perf_counter() - t0:.2f} s")
        times = {}
        engines = [("local, 1 worker", lambda: LocalExecutor(1)), ("local, 2 workers", lambda: LocalExecutor(2))]
        if args.ray:
            engines.append(("ray (local runtime), 2 workers", lambda: RayExecutor(None, 2)))
        for label, make in engines:
            out = Path(tmp) / label.replace(" ", "_").replace(",", "")
            t0 = time.perf_counter()
            rows = SweepRunner(sw, out).run(make())
            times[label] = time.perf_counter() - t0
            assert all(r["status"] == "completed" for r in rows)
        print(f"{args.points} points of {args.duration:g} s simulated (imperfections scenario)")
        base = times["local, 1 worker"]
        for label, t in times.items():
            print(f"{label:32s} {t:7.2f} s wall   speedup {base / t:5.2f}")
        ceiling = hardware_ceiling(args.duration)
        print(f"machine ceiling (2 independent simulations vs 1): {ceiling:5.2f}; "
              f"the 2-worker sweep reaches {base / times['local, 2 workers'] / ceiling * 100:.0f} % of it")


if __name__ == "__main__":
    main()
