"""The rig as an FMI 2.0 co-simulation FMU (``rigsim fmu --out rig.fmu``), built with ``pythonfmu``.

For controllers built in Simulink, Modelica or any FMI master: the FMU is the rig of one scenario
(resolved and embedded at build time) stepped through the stepping API (:meth:`Simulator.advance`):

- **inputs** (held over a step): ``emaN_correction_m`` — per EMA, a position-reference correction [m]
  added to the scenario's own controllers' (turn them off in the scenario to close the loop outside);
- **outputs**, after each step: what the rig computer measures at the next tick — ``emaN_load_cell_N``
  (through the bus latency), ``emaN_lvdt_position_m``, ``emaN_position_meas_m``, ``emaN_motor_speed_rad_s``,
  ``emaN_motor_current_q_A``, ``force_fight_measured_N`` (the first force-fight coordinate of the load
  cells) — and the truth a rig cannot measure: ``emaN_force_N``, ``emaN_rod_position_m``,
  ``force_fight_N``, ``surface_deflection_rad`` (equal to the run's log row at that instant), and
  ``time_s``, ``force_fight_ref_N``, ``hinge_moment_ref_N_m``;
- **parameters**: ``seed`` (the noise; default the scenario's). The run lasts the master's stop time
  (``setup_experiment``), else the scenario's ``duration_s``.

A communication step must be a whole number of rig-computer ticks (``1 / rig.rates.rig_rate_Hz``,
0.5 ms by default); another is refused (the step fails with a logged reason). The host needs Python
with rigsim installed (pythonfmu's runtime embeds the interpreter it finds); ``fmpy`` (an independent FMI
runtime) simulates it in the tests against the stepping API and :func:`rigsim.run`.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
import re
import tempfile

import numpy as np

from rigsim import __version__
from rigsim.base.errors import RigsimError, ScenarioError
from rigsim.base.files import atomic_copy
from rigsim.outputs.runfolder import to_toml
from rigsim.simulation.scenario import path_field_slots, scenario_from_dict


try:
    from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real
except ImportError:  # building needs the extra; importing rigsim does not
    Fmi2Slave = object

_MODULE_GLOBALS_KEPT: list = []


def keep_module_globals(g: dict) -> None:
    """Called at the top level of the FMU's script. pythonfmu's runtime (0.7: ``findClass`` in
    PySlaveInstance.cpp) executes the script in its module's globals and then releases that dict once
    though it only borrowed it (``PyModule_GetDict``), at every instantiation: a script without functions of
    its own (ours) would have the dict freed at once, and the host would crash at the next garbage
    collection or the second instance (under fmpy, for one). Each execution of the script takes one
    reference here, never released: it balances the one the runtime drops."""
    _MODULE_GLOBALS_KEPT.append(g)


MEASURED = ("load_cell_force_N", "lvdt_position_m", "position_meas_m", "motor_speed_rad_s", "motor_current_q_A")
MEASURED_NAMES = {"load_cell_force_N": "load_cell_N"}
TRUE = ("force_N", "rod_position_m")


class RigSlave(Fmi2Slave):
    """The FMU's model class; a built FMU's script subclasses it with its ``scenario_toml``."""

    author = "rigsim"
    description = "EMA force-fight test rig (rigsim): per-EMA position-reference corrections in, load cells out"
    scenario_toml = ""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)

        self._scenario = scenario_from_dict(tomllib.loads(self.scenario_toml), source="the FMU's scenario")
        self.n_ema = self._scenario.rig_parameters().ema_count
        self.seed = int(self._scenario.seed)
        self.register_variable(Integer("seed", causality=Fmi2Causality.parameter,
                                       variability=Fmi2Variability.fixed, description="noise seed"))
        self._sim = None
        self._stop_time = None
        for i in range(1, self.n_ema + 1):
            self._real(f"ema{i}_correction_m", Fmi2Causality.input, "position-reference correction [m]")
            for f in MEASURED:
                self._real(f"ema{i}_{MEASURED_NAMES.get(f, f)}", Fmi2Causality.output, f"measured: {f}")
            for f in TRUE:
                self._real(f"ema{i}_{f}", Fmi2Causality.output, f"true: {f}")
        for name, what in (("time_s", "simulated time [s]"), ("force_fight_N", "true force fight [N]"),
                           ("force_fight_measured_N", "force fight of the load cells the rig computer sees [N]"),
                           ("surface_deflection_rad", "true aileron deflection [rad]"),
                           ("force_fight_ref_N", "ΔF* [N]"), ("hinge_moment_ref_N_m", "T_h* [N·m]")):
            self._real(name, Fmi2Causality.output, what)

    def _real(self, name: str, causality, description: str) -> None:
        setattr(self, name, 0.0)
        self.register_variable(Real(name, causality=causality, description=description))

    def setup_experiment(self, start_time, stop_time, tolerance):
        self._stop_time = stop_time

    def exit_initialization_mode(self):
        from rigsim.simulation.simulator import Simulator  # MuJoCo, numba, scipy: loaded only where needed

        data = self._scenario.to_dict()
        data["seed"] = int(self.seed)
        if self._stop_time is not None and math.isfinite(self._stop_time) and self._stop_time > 0:
            # one rig tick beyond the stop time, so that the last step's outputs are of its end instant
            data["duration_s"] = float(self._stop_time) + 1.0 / self._scenario.rig_parameters().rates.rig_rate_Hz
        self._sim = Simulator(scenario_from_dict(data, source="the FMU's scenario"))
        self._rig_period_s = self._sim.rig_div * self._sim.dt
        self._publish(self._sim.reset())

    def _publish(self, inputs: dict) -> None:
        sim = self._sim
        for i in range(self.n_ema):
            for f in MEASURED:
                setattr(self, f"ema{i + 1}_{MEASURED_NAMES.get(f, f)}", float(inputs[f][i]))
        plant = sim.plant_outputs()
        for i in range(self.n_ema):
            for f in TRUE:
                setattr(self, f"ema{i + 1}_{f}", float(plant[f][i]))
        self.time_s = float(inputs["time_s"])
        self.force_fight_N = float(plant["force_fight_N"][0])
        S = np.asarray(sim.context.S)
        self.force_fight_measured_N = float(S[0] @ np.asarray(inputs["load_cell_force_N"], float))
        self.surface_deflection_rad = plant["deflection_rad"]
        self.force_fight_ref_N = float(inputs["force_fight_ref_N"])
        self.hinge_moment_ref_N_m = float(inputs["hinge_moment_ref_N_m"])

    def do_step(self, current_time, step_size):
        n = step_size / self._rig_period_s
        k = int(round(n))
        if k < 1 or abs(n - k) > 1e-6 * max(1.0, n):
            self.log(f"step {step_size:g} s is not a whole number of rig ticks ({self._rig_period_s:g} s)")
            return False
        if self._sim.done:
            self.log(f"the run ended at {self._sim.n_rig * self._rig_period_s:g} s (stop time or duration_s)")
            return False
        corr = [getattr(self, f"ema{i}_correction_m") for i in range(1, self.n_ema + 1)]
        try:
            self._publish(self._sim.advance(k, correction_m=corr))
        except RigsimError as exc:  # a divergence: the master sees a failed step with the reason
            self.log(str(exc))
            return False
        return True


SCRIPT = '''"""rigsim FMU of scenario {name!r} (rigsim {version}); generated by `rigsim fmu`."""
from rigsim.apps.fmu import RigSlave, keep_module_globals

keep_module_globals(globals())  # before anything else: see rigsim.apps.fmu.keep_module_globals


class {cls}(RigSlave):
    scenario_toml = {toml!r}
'''


def build(scenario, out) -> Path:
    """Build the FMU of a (resolved) scenario into ``out`` (a .fmu path); returns its path."""
    try:
        from pythonfmu import FmuBuilder  # pythonfmu: loaded only where needed
    except ImportError:
        raise ScenarioError("rigsim fmu needs pythonfmu: pip install 'rigsim[fmu]'") from None
    out = Path(out)
    if scenario.stages:
        raise ScenarioError(f"{scenario.name}: a staged scenario is several runs; an FMU is one (build one of "
                            "its stages: rigsim fmu SCENARIO --set stages=[] --set ...)")
    for dotted, node, key in path_field_slots(scenario.to_dict()):
        if node[key]:
            raise ScenarioError(f"{scenario.name}: {dotted} names a file the FMU would not carry")
    if out.suffix != ".fmu":
        raise ScenarioError(f"--out {out}: an FMU file name ends in .fmu")
    cls = "Rigsim" + "".join(w.capitalize() for w in re.split(r"[^A-Za-z0-9]+", scenario.name) if w) or "RigsimRig"
    with tempfile.TemporaryDirectory() as tmp:
        script = Path(tmp) / f"{cls}.py"
        script.write_text(SCRIPT.format(name=scenario.name, version=__version__, cls=cls,
                                        toml=to_toml(scenario.to_dict())))
        built = FmuBuilder.build_FMU(script, dest=tmp)
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_copy(built, out)  # whole or not at all
    return out
