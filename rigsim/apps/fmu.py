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
0.5 ms by default, the model description's DefaultExperiment ``stepSize``); another fails the step: the
reason, naming the step and the tick, goes to the FMU's logger (status error) and the FMI call returns
``fmi2Fatal`` (pythonfmu's runtime has no other failing status), so the master stops (fmpy raises
``FMICallException``). A divergence fails the step the same way; a step past the run's end returns
``fmi2Discard`` with the run terminated. The model description carries SI units (``UnitDefinitions``, the
unit each name ends with), the outputs as ``InitialUnknowns`` and a DefaultExperiment (0 to
``duration_s``); it passes ``fmpy validate``. The host needs Python with rigsim installed (pythonfmu's
runtime embeds the interpreter it finds); ``fmpy`` (an independent FMI runtime) simulates it in the tests
against the stepping API and :func:`rigsim.run`.

pythonfmu 0.7's runtime (its compiled FMI layer, ``PySlaveInstance.cpp``) releases three things it does
not own; this module gives each the reference it takes, so that nothing is freed twice (hence
``pythonfmu<0.8``): the script's module globals (:func:`keep_module_globals`), its own interpreter-state
handle at process exit on Linux (:func:`release_runtime_state_at_exit`), and, after an exception out of a
callback, the instance, its class and its log queue (:meth:`RigSlave._fail`).
"""

from __future__ import annotations

import atexit
import ctypes
import math
import os
import re
import sys
import tempfile
import tomllib
from pathlib import Path
from typing import NoReturn
from xml.etree.ElementTree import Element, SubElement

import numpy as np

from rigsim import __version__
from rigsim.base.errors import RigsimError, ScenarioError
from rigsim.base.files import atomic_copy
from rigsim.outputs.runfolder import to_toml
from rigsim.simulation.scenario import path_field_slots, scenario_from_dict


try:
    from pythonfmu import DefaultExperiment, Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real
    from pythonfmu.enums import Fmi2Status
except ImportError:  # building needs the extra; importing rigsim does not
    Fmi2Slave = object


def _take_reference(obj) -> None:
    """One reference to ``obj`` that nothing releases but pythonfmu's runtime (``Py_IncRef``)."""
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))


def keep_module_globals(g: dict) -> None:
    """Called at the top level of the FMU's script. pythonfmu's runtime (0.7: ``findClass`` in
    PySlaveInstance.cpp) imports the script, executes it again in its module's globals and then releases
    that dict once though it only borrowed it (``PyModule_GetDict``), at every instantiation: without a
    reference of its own the dict would be freed while its module holds it, and the host would crash at
    the next garbage collection or the second instance. Each execution of the script gives the dict one
    reference (``Py_IncRef``), the one the runtime drops; the import's execution is followed by no release,
    so the dict keeps that one and lives until the process ends."""
    _take_reference(g)


_RUNTIMES_RELEASED: set[int] = set()


def release_runtime_state_at_exit(resources: str | None, model_identifier: str) -> None:
    """pythonfmu 0.7's runtime holds its interpreter state in a global ``std::shared_ptr<PyState>``
    (``pyState``, PySlaveInstance.cpp) and releases it twice when the process exits on Linux: the
    shared_ptr's static destructor (run by ``exit``'s handlers) frees the control block, then the
    library's ``__attribute__((destructor))`` (``onLibraryUnload`` -> ``finalizePythonInterpreter``, run
    later by ``_dl_fini``) assigns ``nullptr`` to the destroyed shared_ptr, which decrements the use count
    inside the freed block (and runs its destructor again if that word reads 1). The library is never
    unloaded before the exit (its unique symbols make it NODELETE: a master's ``dlclose`` keeps it), so
    both run in every host process. When the freed block sits in one of glibc's doubly linked bins, the
    decremented word is its ``bk`` link and a later free aborts ("corrupted double-linked list", SIGABRT);
    whether it does depends on the heap's state at exit, not on the FMU's results.

    Called at each instantiation, in the host: registers the runtime's own ``finalizePythonInterpreter``
    with :mod:`atexit`, so that it empties the global while it is intact, when the interpreter finalizes
    (before the C exit handlers); both releases at exit then find it empty. In a Python host the state is
    an idle thread handle (the host's interpreter is used), which that call joins. The library is the one
    the host loaded, next to the resources, opened with ``RTLD_NOLOAD``: nothing is loaded where no host did
    (the build instantiates the class in its own process to write the model description)."""
    if not sys.platform.startswith("linux") or not resources:
        return
    library = Path(resources).parent / "binaries" / "linux64" / f"{model_identifier}.so"
    try:
        runtime = ctypes.CDLL(str(library), mode=os.RTLD_NOLOAD)
    except OSError:  # not loaded by this process
        return
    if runtime._handle not in _RUNTIMES_RELEASED:
        _RUNTIMES_RELEASED.add(runtime._handle)
        atexit.register(runtime.finalizePythonInterpreter)


# the unit of a variable is the one its name ends with (SI); UnitDefinitions gives each its base units
SUFFIX_UNITS = (("_N_m", "N.m"), ("_rad_s", "rad/s"), ("_rad", "rad"), ("_m", "m"), ("_N", "N"), ("_A", "A"),
                ("_s", "s"))
BASE_UNITS = {"m": {"m": 1}, "N": {"kg": 1, "m": 1, "s": -2}, "N.m": {"kg": 1, "m": 2, "s": -2},
              "rad": {"rad": 1}, "rad/s": {"rad": 1, "s": -1}, "A": {"A": 1}, "s": {"s": 1}}


def unit_of(name: str) -> str:
    """The SI unit a variable's name ends with (``ema1_motor_speed_rad_s`` -> ``rad/s``)."""
    for suffix, unit in SUFFIX_UNITS:
        if name.endswith(suffix):
            return unit
    raise ValueError(f"{name}: the name ends with no unit ({', '.join(s for s, _ in SUFFIX_UNITS)})")


class FmuCallError(RigsimError):
    """An FMI call the rig refuses (a communication step that is not a whole number of rig ticks)."""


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
        release_runtime_state_at_exit(self.resources, type(self).__name__)  # the model identifier

        self._scenario = scenario_from_dict(tomllib.loads(self.scenario_toml), source="the FMU's scenario")
        self.n_ema = self._scenario.rig_parameters().ema_count
        self._tick_s = 1.0 / self._scenario.rig_parameters().rates.rig_rate_Hz
        self.default_experiment = DefaultExperiment(start_time=0.0, stop_time=float(self._scenario.duration_s),
                                                    step_size=self._tick_s)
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
        unit_of(name)  # every Real carries its unit in its name
        setattr(self, name, 0.0)
        self.register_variable(Real(name, causality=causality, description=description))

    def to_xml(self, model_options: dict | None = None) -> Element:
        """pythonfmu's model description with what FMI 2.0 asks beyond it: ``UnitDefinitions`` and each
        Real's ``unit``, and the outputs as ``ModelStructure/InitialUnknowns`` (calculated at
        initialization: the rig's state at t = 0)."""
        root = super().to_xml(model_options or {})
        units = Element("UnitDefinitions")
        for name, exponents in BASE_UNITS.items():
            SubElement(SubElement(units, "Unit", name=name), "BaseUnit", {k: str(v) for k, v in exponents.items()})
        root.insert(list(root).index(root.find("CoSimulation")) + 1, units)  # the schema's order
        for variable in root.find("ModelVariables"):
            real = variable.find("Real")
            if real is not None:
                real.set("unit", unit_of(variable.get("name")))
        structure = root.find("ModelStructure")
        initial = SubElement(structure, "InitialUnknowns")  # after Outputs (no Derivatives in co-simulation)
        for unknown in structure.find("Outputs"):
            SubElement(initial, "Unknown", index=unknown.get("index"))
        return root

    def setup_experiment(self, start_time, stop_time, tolerance):
        self._stop_time = stop_time

    def exit_initialization_mode(self):
        try:
            self._start()
        except Exception as exc:
            self._fail(exc)

    def _start(self) -> None:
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
        try:
            return self._step(step_size)
        except Exception as exc:
            self._fail(exc)

    def _step(self, step_size: float) -> bool:
        n = step_size / self._rig_period_s
        k = int(round(n))
        if k < 1 or abs(n - k) > 1e-6 * max(1.0, n):
            raise FmuCallError(f"communication step {step_size:g} s is not a whole number of rig ticks "
                               f"({self._rig_period_s:g} s): steps of k x {self._rig_period_s:g} s, k = 1, 2, ...")
        if self._sim.done:  # the run is over: the step is discarded and the FMU asks to terminate
            self.log(f"the run ended at {self._sim.n_rig * self._rig_period_s:g} s (stop time or duration_s)",
                     Fmi2Status.discard)
            return False
        corr = [getattr(self, f"ema{i}_correction_m") for i in range(1, self.n_ema + 1)]
        self._publish(self._sim.advance(k, correction_m=corr))
        return True

    def _fail(self, exc: Exception) -> NoReturn:
        """Fails the current FMI call: the reason to the FMU's logger (status error), then the exception to
        pythonfmu's runtime, whose FMI function returns ``fmi2Fatal``. That runtime (``handle_py_exception``)
        releases the instance, its class and its log queue at once and keeps the pointers, which
        ``fmi2FreeInstance`` releases again: each gets one reference of its own here, so that a master that
        frees the instance frees them once; one that does not (fmpy raises) keeps them until the process
        ends, without the rig (dropped here)."""
        self.log(str(exc) if isinstance(exc, RigsimError) else f"{type(exc).__name__}: {exc}", Fmi2Status.error)
        self._sim = None
        for obj in (self, type(self), self.log_queue):
            _take_reference(obj)
        raise exc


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
