"""A run's whole wall time against its simulation time, with where the rest goes.

For each case, in fresh processes (the compiled loop's cache warm, as after the first run of an
install): the whole ``rigsim run`` from the shell (the user's wait), and the same run through the
library with each phase timed — imports, loading the compiled kernels, building the simulator (model,
controllers' design), the simulation with its MCAP log, the run folder's data files (signals.npz,
signals.json, ...) and the figures. Prints the whole-process time, the simulation time and their ratio,
then the breakdown. A 24-point sweep is timed whole (``rigsim sweep``) against the sum of its points'
simulation times.

The ratio that the targets speak of is taken within one run: the whole ``rigsim run`` against the
simulation time that same run recorded (``wall_time_s`` in its metrics.json, summed over its stages),
so a shared machine's slow moments move both. The floor printed first is what any run pays before
rigsim's own code: Python with numpy, MuJoCo, pydantic and typer imported, and numba's first call of a
cached one-line kernel (its target context loads every typing and lowering registry then).

Usage: python bench/end_to_end.py [--cases uncompensated,learning_trajectory,chirp,sweep,first_run] [--repeat N]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CASES = {
    "uncompensated": ["uncompensated"],
    "learning_trajectory": ["learning_trajectory"],
    "chirp": ["chirp"],
}
SWEEP = "backlash_delay"  # a shipped sweep of 24 points
# the shipped controller sets, each run as a fresh install's first command would
FIRST_RUNS = {"no controller": [], "PI feedback": ["controllers.feedback.enabled=true"],
              "PI + GRNN": ["controllers.feedback.enabled=true", "controllers.grnn.enabled=true"]}

_PHASES = r"""
import json, sys, time, tempfile
from pathlib import Path
t = {"start": time.perf_counter()}
import rigsim
from rigsim.outputs import runfolder
from rigsim.outputs.mcaplog import open_run_log
from rigsim.simulation.scenario import load_scenario
from rigsim.simulation.shipped import load_kernels
from rigsim.simulation.simulator import Simulator
from rigsim.simulation.stages import handed_over
t["imports"] = time.perf_counter()
load_kernels()
t["kernels"] = time.perf_counter()
sc = load_scenario(sys.argv[1])
out = Path(tempfile.mkdtemp())
sim_s = build = data_s = figs_s = 0.0
stages = [sc.stage_scenario(i) for i in range(len(sc.stages))] if sc.stages else [sc]
handover = {}
for i, s in enumerate(stages):
    a = time.perf_counter()
    sim = Simulator(s, handover=handover if (sc.stages and sc.stages[i].weights == "previous") else None)
    b = time.perf_counter()
    sub = out / str(i); sub.mkdir()
    r = sim.run(sinks=[open_run_log(sub / "log.mcap", sim)])
    c = time.perf_counter()
    runfolder.write(r, sub, figures=False)
    d = time.perf_counter()
    from rigsim.outputs import figures as fig
    fig.write_all(r, sub)  # the rig's and the controllers' figures
    e = time.perf_counter()
    handover.update(handed_over(r))
    build += b - a; sim_s += c - b; data_s += d - c; figs_s += e - d
    print(json.dumps({"stage": s.name, "simulated_s": r.metrics["duration_s"], "wall_s": r.metrics["wall_time_s"]}),
          file=sys.stderr)
t["end"] = time.perf_counter()
print(json.dumps({"imports": t["imports"] - t["start"], "kernels": t["kernels"] - t["imports"], "build": build,
                  "simulation (with its log)": sim_s, "data files": data_s, "figures": figs_s,
                  "simulated_s": sum(s.duration_s for s in stages)}))
"""


def _timed(cmd: list[str], cwd: Path) -> float:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
    return time.perf_counter() - t0


def _run_simulation_s(folder: Path) -> float:
    """The simulation time a run folder's metrics.json recorded (summed over a staged run's stages)."""
    m = json.loads((folder / "metrics.json").read_text())
    return sum(s["wall_time_s"] for s in m["stages"].values()) if "stages" in m else m["wall_time_s"]


_FLOOR_KERNEL = """
import numba
@numba.njit(cache=True)
def f(x):
    return x + 1.0
"""


def measure_floor(repeat: int) -> float:
    """Seconds a process needs for the libraries every run loads and numba's first cached call."""
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "floor_kernel.py").write_text(_FLOOR_KERNEL)
        code = "import numpy, mujoco, pydantic, typer, floor_kernel; floor_kernel.f(1.0)"
        _timed([sys.executable, "-c", code], Path(tmp))  # compiles and caches the kernel
        bare = min(_timed([sys.executable, "-c", "pass"], Path(tmp)) for _ in range(repeat))
        floor = min(_timed([sys.executable, "-c", code], Path(tmp)) for _ in range(repeat))
    print(f"[floor] python alone {bare:.2f} s; + numpy, mujoco, pydantic, typer and numba's first cached call "
          f"{floor:.2f} s (fastest of {repeat})")
    return floor


def measure(case: str, repeat: int) -> None:
    scenario = CASES[case][0]
    with tempfile.TemporaryDirectory() as tmp:
        whole, whole_nofig, phases = [], [], []
        for k in range(repeat):
            # (whole process, the simulation time that run recorded)
            w = _timed(["rigsim", "run", scenario, "--out", f"{tmp}/a{k}"], Path(tmp))
            whole.append((w, _run_simulation_s(Path(tmp) / f"a{k}")))
            w = _timed(["rigsim", "run", scenario, "--no-figures", "--out", f"{tmp}/b{k}"], Path(tmp))
            whole_nofig.append((w, _run_simulation_s(Path(tmp) / f"b{k}")))
            p = subprocess.run([sys.executable, "-c", _PHASES, scenario], capture_output=True, text=True)
            if p.returncode != 0:
                raise SystemExit(p.stderr[-2000:])
            phases.append(json.loads(p.stdout.strip().splitlines()[-1]))
        ph = min(phases, key=lambda d: d["simulation (with its log)"])
        print(f"[{case}] {ph['simulated_s']:g} s simulated, fastest of {repeat}")
        w, s = min(whole, key=lambda ws: ws[0] / ws[1])
        print(f"  whole process, rigsim run:            {w:7.2f} s   ({w / s:5.2f} x its simulation, {s:.2f} s)")
        w, s = min(whole_nofig, key=lambda ws: ws[0] - ws[1])
        print(f"  whole process, --no-figures:          {w:7.2f} s   "
              f"({w / s:5.2f} x its simulation, {s:.2f} s; fixed cost beyond it {w - s:.2f} s)")
        print("  phases, through the library in another process:")
        for name in ("imports", "kernels", "build", "simulation (with its log)", "data files", "figures"):
            print(f"    {name:28s} {ph[name]:7.2f} s")


def measure_sweep(repeat: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        walls = []
        for k in range(repeat):
            walls.append(_timed(["rigsim", "sweep", SWEEP, "--out", f"{tmp}/s{k}"], Path(tmp)))
        import csv

        rows = list(csv.DictReader(open(Path(tmp) / f"s{repeat - 1}" / "results.csv")))
        sim = sum(float(r["wall_time_s"]) for r in rows if r.get("wall_time_s"))
        print(f"[sweep {SWEEP}] {len(rows)} points, fastest of {repeat}")
        print(f"  whole process, rigsim sweep:          {min(walls):7.2f} s")
        print(f"  sum of the points' simulation time:   {sim:7.2f} s   (on all workers; the machine's cores share it)")


def measure_first_run(repeat: int) -> None:
    """A fresh install's first and second run of ``uncompensated`` with each shipped controller set,
    with and without the shipped kernel cache."""
    from rigsim.engine import kernel_cache

    print("[first_run] a fresh copy of the source tree, no caches; rigsim run uncompensated --no-figures "
          "(2 s simulated), first run / second run, fastest of", repeat)
    for shipped in (False, True):
        for label, sets in FIRST_RUNS.items():
            firsts, seconds = [], []
            for k in range(repeat):
                with tempfile.TemporaryDirectory() as tmp:
                    tree = kernel_cache.copy_source_tree(Path(tmp) / "tree", shipped_cache=shipped)
                    env = kernel_cache.child_env(tree, RIGSIM_CACHE_DIR=f"{tmp}/cache")
                    cmd = [sys.executable, "-m", "rigsim", "run", "uncompensated", "--no-figures",
                           *[a for s in sets for a in ("--set", s)]]
                    for runs, out in ((firsts, "a"), (seconds, "b")):
                        t0 = time.perf_counter()
                        p = subprocess.run([*cmd, "--out", f"{tmp}/{out}"], cwd=tmp, env=env, capture_output=True)
                        if p.returncode != 0:
                            raise SystemExit(p.stderr.decode()[-2000:])
                        runs.append(time.perf_counter() - t0)
            print(f"  {'shipped cache' if shipped else 'no shipped cache':16s} {label:14s} first {min(firsts):6.2f} s,"
                  f" second {min(seconds):5.2f} s, first-run cost {min(firsts) - min(seconds):5.2f} s")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", default="uncompensated,learning_trajectory,chirp,sweep,first_run")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    subprocess.run(["rigsim", "run", "uncompensated", "--set", "duration_s=0.01", "--no-figures", "--out",
                    tempfile.mkdtemp() + "/warm"], capture_output=True)  # the compiled loops cached
    measure_floor(max(args.repeat, 3))
    for case in args.cases.split(","):
        if case == "sweep":
            measure_sweep(args.repeat)
        elif case == "first_run":
            measure_first_run(args.repeat)
        else:
            measure(case, args.repeat)


if __name__ == "__main__":
    main()
