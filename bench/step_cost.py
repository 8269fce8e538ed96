"""Closed-loop cost per physics step of the rig against a bare mj_step of the same model.

Two configurations, each measured in this process next to a bare mj_step loop of its own model:
- ``plant``: the uncompensated scenario (two EMAs, sensors, cascades, load control, signal buffer);
- ``full``: the learning trajectory's learning stage (plant + PI feedback + GRNN learning online)
  with the MCAP log at the default 1 kHz, as a run through the CLI does;
- ``plant_no_friction`` / ``full_no_friction``: the same without the drivetrain's dry friction (MuJoCo's
  friction loss with its noslip solver): what that physics costs;
- ``pi_compiled`` / ``pi_python``: the plant with the force-fight PI, built in (compiled into the loop)
  and as a user's plain Python class (``examples/python_pi.py``; the loop hands over to Python every
  rig tick): what the hand-over costs;
- ``plant_monitored``: the plant with the rig computer's monitors running (none fires): what they cost.
Prints the cost per step, the ratios to bare mj_step (a Python loop of mj_step, and mj_step's own C
loop ``nstep``) and the real-time factor. The compiled kernels are loaded (or compiled) by a short
warm-up run first: that is a once-per-process cost, not a per-step one.
Usage: python bench/step_cost.py [--duration S] [--repeat N] [--profile]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import tempfile
import time
from pathlib import Path

import sys

import mujoco

import rigsim
from rigsim.outputs.mcaplog import open_run_log

CONFIGS = {
    "plant": ("uncompensated", []),
    "full": ("learning_trajectory", ["stages=[]"]),
    # the physics set's cost: the same without the drivetrain's dry friction (friction loss + noslip)
    "plant_no_friction": ("uncompensated", ["rig.ema.drivetrain.friction=false"]),
    # every switchable effect on: the ECU delay, dead time, saturation and cogging on top of the defaults
    "plant_all_physics": ("uncompensated", ["rig.cascade.computation_delay_samples=1", "rig.ema.motor.dead_time_s=1e-6",
                                            "rig.ema.motor.torque_constant_drop_at_max=0.1",
                                            "rig.ema.motor.inductance_drop_at_max=0.2",
                                            "rig.ema.motor.cogging_torque_N_m=0.03"]),
    # the paper's motor model: q axis alone (no d axis, no voltage circle) and no dry friction
    "plant_paper_motor": ("uncompensated", ["rig.ema.motor.d_axis=false", "rig.ema.drivetrain.friction=false"]),
    "full_no_friction": ("learning_trajectory", ["stages=[]", "rig.ema.drivetrain.friction=false"]),
    # the same PI, built in (compiled into the loop) and as a user's plain Python class (examples/python_pi.py)
    "pi_compiled": ("uncompensated", ["controllers.feedback.enabled=true"]),
    "pi_python": ("uncompensated", ['controllers.custom=[{object="examples.python_pi:factory"}]']),
    # the rig computer's monitors on (none fires): what watching the rig costs a step
    "plant_monitored": ("uncompensated", ["monitors.enabled=true"]),
}


def bare_step_s(model, n: int) -> tuple[float, float]:
    """(Python loop, C loop) cost of one mj_step [s]."""
    d = mujoco.MjData(model)
    t0 = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(model, d)
    t1 = time.perf_counter()
    mujoco.mj_step(model, mujoco.MjData(model), nstep=n)
    return (t1 - t0) / n, (time.perf_counter() - t1) / n


def closed_loop_s(name: str, sc, profile: bool = False) -> tuple[float, object, object]:
    """(cost of one closed-loop physics step [s], the simulator, its result) of one run."""
    sim = rigsim.Simulator(sc)
    with tempfile.TemporaryDirectory() as tmp:
        sinks = [open_run_log(Path(tmp) / "log.mcap", sim)] if name.startswith("full") else []
        if profile:
            import cProfile
            import pstats

            prof = cProfile.Profile()
            result = prof.runcall(sim.run, sinks=sinks)
            pstats.Stats(prof).sort_stats("tottime").print_stats(12)
        else:
            result = sim.run(sinks=sinks)
    return result.wall_time_s / sim.n_steps, sim, result


def measure(name: str, duration: float, repeat: int = 3, profile: bool = False) -> None:
    """Bare and closed loop alternately ``repeat`` times, the fastest of each: on a shared machine
    another process slows one run or the other, never makes it faster."""
    scenario, sets = CONFIGS[name]
    sc = rigsim.load_scenario(scenario, sets + [f"duration_s={duration}"])
    bare = bare_c = closed = float("inf")
    for _ in range(repeat):
        c, sim, result = closed_loop_s(name, sc, profile)
        b, bc = bare_step_s(sim.model, sim.n_steps)
        bare, bare_c, closed = min(bare, b), min(bare_c, bc), min(closed, c)
    n = sim.n_steps
    print(f"[{name}] scenario {sc.name}, {n} physics steps of {sim.dt * 1e6:.0f} us, fastest of {repeat}"
          + (" (with the MCAP log)" if name.startswith("full") else ""))
    print(f"  bare mj_step (Python loop):  {bare * 1e6:7.2f} us/step")
    print(f"  bare mj_step (nstep, C):     {bare_c * 1e6:7.2f} us/step")
    print(f"  closed loop:                 {closed * 1e6:7.2f} us/step")
    print(f"  ratio closed / bare:         {closed / bare:7.2f}   (to the C loop: {closed / bare_c:.2f})")
    print(f"  real-time factor:            {sim.dt / closed:7.2f}")


def main() -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # examples/
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--repeat", type=int, default=3, help="alternate bare and closed loop this many times")
    ap.add_argument("--profile", action="store_true", help="cProfile the full configuration (slows it down)")
    ap.add_argument("--record", type=Path, help="also write the output, stamped with the command, date, machine "
                                                "and versions, to this file (docs/bench/step_cost.txt)")
    args = ap.parse_args()
    rigsim.run(rigsim.load_scenario("learning_trajectory", ["stages=[]", "duration_s=0.01"]))  # load the kernels
    out = io.StringIO()
    with contextlib.redirect_stdout(Tee(sys.stdout, out)):
        for name in CONFIGS:
            measure(name, args.duration, args.repeat)
        if args.profile:
            measure("full", args.duration, 1, profile=True)
    if args.record:
        args.record.write_text(stamp(" ".join(["python", "bench/step_cost.py", *sys.argv[1:]])) + out.getvalue())


class Tee:
    """Writes to every stream it is given."""

    def __init__(self, *streams):
        self.streams = streams

    def write(self, text):
        for s in self.streams:
            s.write(text)

    def flush(self):
        for s in self.streams:
            s.flush()


def stamp(command: str) -> str:
    """The header of a recorded bench output: the command, the UTC date, the machine, the versions."""
    import datetime
    import importlib.metadata
    import os
    import platform
    import subprocess

    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor()) if Path("/proc/cpuinfo").exists() else "?"
    rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parent).stdout.strip() or "?"
    versions = " ".join(f"{n} {importlib.metadata.version(n)}" for n in ("numba", "mujoco"))
    return (f"# command: {command}\n"
            f"# date: {datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%dT%H:%M:%SZ')}\n"
            f"# machine: {cpu}, {os.cpu_count()} cores (nproc), {platform.machine()} {platform.system()}\n"
            f"# python: Python {platform.python_version()} {versions}\n"
            f"# rigsim: {rigsim.__version__} at {rev}\n")


if __name__ == "__main__":
    main()
