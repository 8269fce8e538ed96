"""Wall time of one sweep with 1 and with 2 local workers (and optionally Ray), measured in one run.

Prints both wall times and the speedup. Target on the 2-core machine: speedup >= 1.7. Also prints the
machine's own ceiling: one simulation alone against two independent ones at once (in separate
processes, no sweep machinery); on a machine whose two cores slow each other down, that ratio bounds
any sweep's speedup.
Then, for every point of a shipped sweep (default ``backlash_delay``), where its wall time goes in a
warm worker-like process: validating the scenario, building the simulator (MJCF model, equilibrium
start, the feedback design read from its record), the simulation itself (``RunResult.wall_time_s``)
and the rest (metrics, result); and the same sweep through two real workers, whose per-point wall time
(``results.csv``) is set against the in-process sum. Target: a point of ``backlash_delay``
spends less than 20 % of its wall time outside the simulation.
Usage: python bench/sweep_scaling.py [--points N] [--duration S] [--ray] [--setup-sweep NAME] [--setup-only]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from rigsim.apps.sweep import LocalExecutor, RayExecutor, SweepRunner, load_sweep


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


def point_setup(name: str, tmp: Path) -> None:
    """Each point's phases in this (warm) process, then the sweep through 2 workers for its point times."""
    import rigsim
    from rigsim.base.errors import DivergenceError

    sw = load_sweep(name)
    rigsim.run(rigsim.scenario_from_dict(dict(sw.scenarios[0], duration_s=0.01)))  # the loop loaded, as in a worker
    phases = []
    for data in sw.scenarios:
        t0 = time.perf_counter()
        sc = rigsim.scenario_from_dict(data)
        t1 = time.perf_counter()
        sim = rigsim.Simulator(sc)
        t2 = time.perf_counter()
        try:
            res = sim.run()
        except DivergenceError as exc:  # the unstable points end early; what ran counts the same way
            res = exc.result
        t3 = time.perf_counter()
        phases.append((t1 - t0, t2 - t1, res.wall_time_s, t3 - t2 - res.wall_time_s))
    ph = np.array(phases)
    whole = ph.sum(axis=1)
    outside = 1 - ph[:, 2] / whole
    print(f"\n{name}: {len(sw)} points, {sw.scenarios[0]['duration_s']:g} s simulated each (in one warm process)")
    for k, label in enumerate(("validate scenario", "build simulator", "simulation", "rest (metrics, result)")):
        print(f"  {label:24s} median {np.median(ph[:, k]) * 1e3:8.1f} ms   range {ph[:, k].min() * 1e3:7.1f}-"
              f"{ph[:, k].max() * 1e3:7.1f} ms")
    w = int(np.argmax(outside))
    print(f"  outside the simulation: median {np.median(outside) * 100:.1f} %, worst point {outside.max() * 100:.1f} %"
          f" (target < 20 %): point {w} {sw.points[w]}, build {ph[w, 1] * 1e3:.0f} ms, simulation "
          f"{ph[w, 2] * 1e3:.0f} ms")
    rows = SweepRunner(sw, tmp / f"{name}-2w").run(LocalExecutor(2))
    point_s = np.array([float(r["wall_time_s"]) for r in rows])
    print(f"  through 2 workers: per-point wall time median {np.median(point_s):.3f} s (in-process sum median "
          f"{np.median(whole):.3f} s)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=8)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--ray", action="store_true", help="also time a local Ray runtime with 2 workers")
    ap.add_argument("--setup-sweep", default="backlash_delay", help="the shipped sweep whose per-point set-up to measure")
    ap.add_argument("--setup-only", action="store_true", help="only the per-point set-up")
    args = ap.parse_args()
    if args.setup_only:
        with tempfile.TemporaryDirectory() as tmp:
            point_setup(args.setup_sweep, Path(tmp))
        return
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
        point_setup(args.setup_sweep, Path(tmp))


if __name__ == "__main__":
    main()
