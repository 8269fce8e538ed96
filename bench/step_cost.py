"""Closed-loop cost per physics step of the full rig against a bare mj_step of the same model.

Prints: bare mj_step cost, closed-loop cost (two EMAs, sensors, cascade, load control, logging at
the scenario's rate), their ratio and the real-time factor. Measured in one process, one run each.
Usage: python bench/step_cost.py [SCENARIO] [--duration S]
"""

from __future__ import annotations

import argparse
import time

import mujoco

import rigsim


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", nargs="?", default="uncompensated")
    ap.add_argument("--duration", type=float, default=5.0)
    args = ap.parse_args()
    sc = rigsim.load_scenario(args.scenario, [f"duration_s={args.duration}"])
    sim = rigsim.Simulator(sc)
    n = sim.n_steps

    m, d = sim.model, mujoco.MjData(sim.model)
    t0 = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(m, d)
    bare = (time.perf_counter() - t0) / n

    result = sim.run()
    closed = result.wall_time_s / n
    print(f"scenario {sc.name}, {n} physics steps of {sim.dt * 1e6:.0f} us")
    print(f"bare mj_step (Python loop):  {bare * 1e6:7.2f} us/step")
    print(f"closed loop (full rig):      {closed * 1e6:7.2f} us/step")
    print(f"ratio closed / bare:         {closed / bare:7.2f}")
    print(f"real-time factor:            {result.metrics['real_time_factor']:7.2f}")


if __name__ == "__main__":
    main()
