"""Headless batch sweeps: a sweep file names a base scenario and the parameters to vary.

Sweep file (TOML, validated; unknown keys are errors naming the field)::

    name = "backlash_delay"
    base = "uncompensated"            # shipped scenario name, or a path relative to the sweep file
    set = { duration_s = 4.0 }        # overrides of the base for every point (dotted keys)
    metrics = ["force_fight_rms_N", "force_fight_max_abs_N"]
    seeds = "base"                    # "base": every point uses the base's seed (common random
                                      # numbers: differences between points are the parameters');
                                      # "derived": point i gets SeedSequence(seed).spawn(n)[i]
    seed = 0                          # master seed of "derived" seeds and of the random samples

    [grid]                            # Cartesian product of the value lists
    "imperfections.ema1.surface_clearance_m" = [0.0, 50e-6, 100e-6]
    "rig.rates.bus_latency_s" = [0.5e-3, 1e-3, 2e-3]

    [random]                          # seeded random samples
    samples = 50
    method = "latin_hypercube"        # or "independent"
    [random.parameters]
    "imperfections.ema1.lvdt_offset_m" = { normal = [0.0, 10e-6] }
    "imperfections.ema2.lvdt_gain_error" = { uniform = [-5e-4, 5e-4] }

    [[points]]                        # explicit points
    "rig.rates.bus_latency_s" = 4e-3

Points are the explicit ones, then the grid's, then the random ones (a sweep has at least one).
Each point is the base scenario with the sweep's ``set`` and the point's values; it is resolved and
validated before anything runs, so a bad value is reported at once with its point and field.

One runner, two executors: :class:`LocalExecutor` (worker processes, one per core by default) and
:class:`RayExecutor` (a Ray cluster, or a local Ray runtime). Both run :func:`run_point` on the
resolved scenario of a point; the runner records results, retries a point whose worker died once,
writes each point's result when it finishes (so an interrupted sweep resumes where it stopped) and
assembles the table.
"""

from rigsim.apps.sweep.executors import LocalExecutor, RayExecutor, probe_cluster_address
from rigsim.apps.sweep.point import run_point
from rigsim.apps.sweep.runner import SweepRunner
from rigsim.apps.sweep.spec import DEFAULT_METRICS, Distribution, RandomSection, Sweep, SweepFile, latin_hypercube, load_sweep, shipped_sweeps

__all__ = ["LocalExecutor", "RayExecutor", "probe_cluster_address", "run_point", "SweepRunner", "DEFAULT_METRICS",
           "Distribution", "RandomSection", "Sweep", "SweepFile", "latin_hypercube", "load_sweep", "shipped_sweeps"]
