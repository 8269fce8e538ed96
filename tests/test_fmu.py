"""The rig as an FMI 2.0 co-simulation FMU (`rigsim fmu`, pythonfmu), simulated by fmpy — an FMI runtime
that is not rigsim's — against `rigsim.run` and the stepping API: the same samples, bit for bit; its
model description through fmpy's validation; and the host processes as a user runs them (the guide's
commands in fresh processes, each of which exits 0)."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy")
pytest.importorskip("pythonfmu")

from rigsim import Simulator, load_scenario, run  # noqa: E402

SETS = ["duration_s=1.0"]
STOP_S, STEP_S = 0.3, 1e-3  # a step is 2 rig ticks (2 kHz)
GUIDE = Path(__file__).resolve().parent.parent / "docs" / "guide" / "fmu.md"
UNITS = {"m": {"m": 1}, "N": {"kg": 1, "m": 1, "s": -2}, "N.m": {"kg": 1, "m": 2, "s": -2}, "rad": {"rad": 1},
         "rad/s": {"rad": 1, "s": -1}, "A": {"A": 1}, "s": {"s": 1}}


@pytest.fixture(scope="module")
def fmu(tmp_path_factory):
    from conftest import run_cli

    path = tmp_path_factory.mktemp("fmu") / "rig.fmu"
    res = run_cli("fmu", "imperfections", "--out", str(path), *[a for s in SETS for a in ("--set", s)])
    assert res.returncode == 0, res.stderr
    return path


def test_the_fmu_describes_the_rig(fmu):
    md = fmpy.read_model_description(str(fmu), validate=False)
    v = {x.name: x for x in md.modelVariables}
    assert md.fmiVersion == "2.0" and md.coSimulation is not None
    assert v["ema1_correction_m"].causality == "input" and v["ema2_correction_m"].causality == "input"
    for name in ("ema1_load_cell_N", "ema2_lvdt_position_m", "ema1_rod_position_m", "force_fight_N",
                 "force_fight_measured_N", "surface_deflection_rad"):
        assert v[name].causality == "output", name
    assert v["seed"].causality == "parameter" and v["seed"].start == "7"  # the scenario's seed


def test_the_fmu_carries_si_units_and_a_default_experiment(fmu):
    """Every Real has the SI unit its name ends with, defined by its base units; the default experiment is
    the scenario's run (0 to duration_s) stepped by one rig tick (0.5 ms)."""
    md = fmpy.read_model_description(str(fmu), validate=False)
    defined = {u.name: u for u in md.unitDefinitions}
    reals = [x for x in md.modelVariables if x.type == "Real"]
    assert len(reals) == 22  # 2 EMAs x (1 input + 7 outputs) + 6 outputs of the rig
    expected = {"_N_m": "N.m", "_rad_s": "rad/s", "_rad": "rad", "_m": "m", "_N": "N", "_A": "A", "_s": "s"}
    for x in reals:
        unit = next(u for suffix, u in expected.items() if x.name.endswith(suffix))
        assert x.unit == unit, x.name
        assert x.unit in defined, x.name
    for name, exponents in UNITS.items():
        base = defined[name].baseUnit
        got = {k: getattr(base, k) for k in ("kg", "m", "s", "A", "K", "mol", "cd", "rad") if getattr(base, k)}
        assert got == exponents, name
    assert {x.unit for x in reals} == set(UNITS)
    ex = md.defaultExperiment
    assert (float(ex.startTime), float(ex.stopTime), float(ex.stepSize)) == (0.0, 1.0, 0.0005)


def test_the_fmu_passes_fmpy_validation(fmu):
    """fmpy's validation (the schema, the ModelStructure with the outputs as InitialUnknowns, start
    values, units) finds nothing, in the API and as the command a user types (exit 0)."""
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmu)) == []
    md = fmpy.read_model_description(str(fmu), validate=False)
    outputs = [i + 1 for i, x in enumerate(md.modelVariables) if x.causality == "output"]
    assert [md.modelVariables.index(u.variable) + 1 for u in md.initialUnknowns] == outputs
    res = subprocess.run([sys.executable, "-m", "fmpy", "validate", str(fmu)], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0 and "No problems found" in res.stdout, res.stdout + res.stderr


def test_fmpy_simulates_the_fmu_to_the_samples_of_rigsim_run(fmu):
    """No input: the FMU's true outputs at every 1 ms communication point are the logged samples of
    `rigsim.run` of the same scenario, bit for bit (the log row of that instant)."""
    res = fmpy.simulate_fmu(str(fmu), start_time=0.0, stop_time=STOP_S, step_size=STEP_S, output_interval=STEP_S,
                            validate=False, output=["time_s", "force_fight_N", "ema1_force_N", "ema2_rod_position_m",
                                                    "surface_deflection_rad"])
    ref = run(load_scenario("imperfections", ["duration_s=0.3"]))
    s = ref.signals
    assert len(res) == 301 and np.allclose(res["time"], res["time_s"], atol=1e-12)
    rows = np.rint(res["time_s"][1:] * 1000.0).astype(int) - 1  # the log's rows: 1 ms, 2 ms, ...
    np.testing.assert_allclose(s["time_s"][rows], res["time_s"][1:], rtol=0, atol=1e-15)
    for out, sig in (("force_fight_N", "force_fight/true_N"), ("ema1_force_N", "ema1/force_N"),
                     ("ema2_rod_position_m", "ema2/rod/position_m"), ("surface_deflection_rad", "surface/deflection_rad")):
        np.testing.assert_array_equal(res[out][1:], s[sig][rows], err_msg=out)
    assert np.abs(res["force_fight_N"]).max() > 500  # a real force fight, not zeros


def test_fmpy_with_corrections_in_matches_the_stepping_api(fmu):
    """Corrections per EMA as the FMU's inputs (an outside controller): the FMU's measured and true
    outputs equal the stepping API's `advance(2, correction_m)` with the same corrections."""
    t = np.arange(0.0, STOP_S + STEP_S / 2, STEP_S)
    c1 = 20e-6 * np.sin(2 * np.pi * 5 * t)
    signals = np.array(list(zip(t, c1, -c1)), dtype=[("time", float), ("ema1_correction_m", float),
                                                      ("ema2_correction_m", float)])
    outs = ["time_s", "ema1_load_cell_N", "ema2_load_cell_N", "ema1_lvdt_position_m", "force_fight_N",
            "force_fight_measured_N"]
    res = fmpy.simulate_fmu(str(fmu), start_time=0.0, stop_time=STOP_S, step_size=STEP_S, output_interval=STEP_S,
                            validate=False, input=signals, output=outs)
    sim = Simulator(load_scenario("imperfections", [f"duration_s={STOP_S + 0.0005}"]))
    inp = sim.reset()
    got = {k: [] for k in outs}

    def record(inp):
        plant = sim.plant_outputs()
        got["time_s"].append(inp["time_s"])
        got["ema1_load_cell_N"].append(inp["load_cell_force_N"][0])
        got["ema2_load_cell_N"].append(inp["load_cell_force_N"][1])
        got["ema1_lvdt_position_m"].append(inp["lvdt_position_m"][0])
        got["force_fight_N"].append(plant["force_fight_N"][0])
        got["force_fight_measured_N"].append(inp["load_cell_force_N"][0] - inp["load_cell_force_N"][1])

    record(inp)
    for k in range(len(t) - 1):
        record(sim.advance(2, correction_m=[c1[k], -c1[k]]))
    for name in outs:
        np.testing.assert_array_equal(res[name], np.array(got[name]), err_msg=name)
    # and the corrections acted: the force fight differs from the uncorrected run's
    plain = fmpy.simulate_fmu(str(fmu), start_time=0.0, stop_time=STOP_S, step_size=STEP_S, output_interval=STEP_S,
                              validate=False, output=["force_fight_N"])
    assert np.abs(plain["force_fight_N"] - res["force_fight_N"]).max() > 100


def test_a_step_that_is_not_whole_rig_ticks_fails_loudly_with_the_reason(fmu):
    """0.7 ms is 1.4 rig ticks: the step fails with fmi2Fatal (fmpy raises) and the logger gets the reason
    naming the step and the tick, at status error; without debug logging fmpy raises all the same."""
    said = []
    with pytest.raises(fmpy.fmi1.FMICallException) as failed:
        fmpy.simulate_fmu(str(fmu), stop_time=0.01, step_size=0.7e-3, output_interval=0.7e-3, validate=False,
                          debug_logging=True, logger=lambda *a: said.append((a[2], a[-1].decode())))
    assert failed.value.function == "fmi2DoStep" and failed.value.status == 4  # fmi2Fatal
    reason = "communication step 0.0007 s is not a whole number of rig ticks (0.0005 s)"
    assert any(status == 3 and reason in m for status, m in said), said  # fmi2Error
    with pytest.raises(fmpy.fmi1.FMICallException):
        fmpy.simulate_fmu(str(fmu), stop_time=0.01, step_size=0.7e-3, output_interval=0.7e-3, validate=False)


def _guide_commands() -> tuple[str, str]:
    """The guide's build and simulate commands (docs/guide/fmu.md), as a user copies them."""
    block = re.search(r"```bash\n(.*?)```", GUIDE.read_text(encoding="utf-8"), re.S).group(1)
    lines = [line.split("  #")[0].strip() for line in block.splitlines()]
    build = next(line for line in lines if line.startswith("rigsim fmu "))
    simulate = next(line for line in lines if line.startswith("python -c "))
    return build, simulate


@pytest.fixture(scope="module")
def guide_fmu(tmp_path_factory):
    """The guide's rig.fmu, built by its own command in a folder of its own."""
    import shlex

    from conftest import run_cli

    build, _ = _guide_commands()
    folder = tmp_path_factory.mktemp("guide")
    res = run_cli(*shlex.split(build)[1:], cwd=folder)
    assert res.returncode == 0, res.stderr
    assert (folder / "rig.fmu").is_file()
    return folder


def _simulate_as_the_guide(folder: Path) -> subprocess.CompletedProcess:
    import shlex

    _, simulate = _guide_commands()
    return subprocess.run([sys.executable, *shlex.split(simulate)[1:]], cwd=folder, capture_output=True,
                          text=True, timeout=300)


def _assert_the_guide_run_exits_0(folder: Path, times: int) -> None:
    """The guide's simulate command, each time in a fresh process: its last row (t = 1 s, no input: the
    same every time) and exit 0. pythonfmu 0.7's runtime releases its interpreter state twice at a Linux
    process's exit (rigsim.apps.fmu.release_runtime_state_at_exit); unbalanced, 16 of 20 such processes
    abort (SIGABRT, exit 134) after printing the row."""
    rows = set()
    for i in range(times):
        res = _simulate_as_the_guide(folder)
        assert res.returncode == 0, f"run {i + 1} of {times}: exit {res.returncode}\n{res.stderr[-2000:]}"
        assert res.stdout.startswith("(1.0, "), res.stdout
        rows.add(res.stdout)
    assert len(rows) == 1


def test_the_guides_simulate_command_exits_0(guide_fmu):
    _assert_the_guide_run_exits_0(guide_fmu, times=3)


@pytest.mark.slow  # twenty host processes, a few seconds each
def test_the_guides_simulate_command_exits_0_twenty_times(guide_fmu):
    _assert_the_guide_run_exits_0(guide_fmu, times=20)


PROBE = """set breakpoint pending on
set pagination off
set confirm off
break finalizePythonInterpreter
commands
silent
bt 4
printf "PYSTATE_BLOCK %p\\n", ((void**)&'(anonymous namespace)::pyState')[1]
continue
end
run
"""


def test_the_runtime_state_is_released_once_before_the_exit(guide_fmu, tmp_path):
    """The guide's simulate command under gdb, at each call of the runtime's finalizePythonInterpreter:
    rigsim's at interpreter exit (through ctypes) finds the state's control block intact; the library's
    destructor (from _dl_fini, after the static destructor freed what it held) finds it empty, so nothing
    touches freed memory. Without the release it finds there the freed block's address: whether that
    aborts the process depends on the heap (16 of 20 processes of the guide's command, 0 of 10 with only
    an extra ctypes load), this does not."""
    import shlex
    import shutil

    gdb = shutil.which("gdb")
    if gdb is None:
        pytest.skip("gdb is not installed")
    (tmp_path / "probe.gdb").write_text(PROBE)
    _, simulate = _guide_commands()
    res = subprocess.run([gdb, "-q", "-batch", "-nx", "-x", str(tmp_path / "probe.gdb"), "--args", sys.executable,
                          *shlex.split(simulate)[1:]], cwd=guide_fmu, capture_output=True, text=True, timeout=300)
    calls, frames = [], []
    for line in res.stdout.splitlines():
        if line.startswith("#"):
            frames.append(line)
        elif line.startswith("PYSTATE_BLOCK "):
            calls.append(("_dl_fini" in " ".join(frames), line.split()[1]))
            frames = []
    assert "exited normally" in res.stdout, res.stdout[-3000:] + res.stderr[-2000:]
    assert [at_fini for at_fini, _ in calls] == [False, True], res.stdout[-3000:]
    (_, block_at_exit), (_, block_at_fini) = calls
    assert block_at_exit != "(nil)" and block_at_fini == "(nil)", calls


HOST = """
import gc, sys, weakref
import fmpy
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave

path = sys.argv[1]
for _ in range(3):  # three instances in one host, each from its own extracted copy
    res = fmpy.simulate_fmu(path, stop_time=0.05, step_size=1e-3, output_interval=1e-3, validate=False)
    assert len(res) == 51, len(res)
    gc.collect()
md = read_model_description(path, validate=False)
fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), modelIdentifier=md.coSimulation.modelIdentifier,
                instanceName="refused")
fmu.instantiate()
fmu.setupExperiment(startTime=0.0, stopTime=0.05)
fmu.enterInitializationMode()
fmu.exitInitializationMode()
gc.collect()
(slave,) = [o for o in gc.get_objects() if type(o).__name__ == md.coSimulation.modelIdentifier]
alive, cls = weakref.ref(slave), type(slave)
del slave
refs = sys.getrefcount(cls)  # the runtime's own reference among them
try:
    fmu.doStep(0.0, 0.7e-3)
except FMICallException as exc:
    assert exc.status == 4, exc.status
else:
    raise AssertionError("the 0.7 ms step did not fail")
gc.collect()
assert alive() is not None, "the failed instance is freed before the master frees it"
if sys.argv[2] == "free":  # a master that frees the failed instance (the FMI standard's fmi2Error path)
    fmu.freeInstance()
    gc.collect()
    assert alive() is None, "fmi2FreeInstance leaves the failed instance"
    # less the runtime's reference and the freed instance's (to its type), each released once
    assert sys.getrefcount(cls) == refs - 2, (sys.getrefcount(cls), refs)
print("host done")
"""


@pytest.mark.parametrize("after_failure", ["free", "keep"])
def test_a_host_with_several_instances_and_a_failed_step_exits_0(fmu, after_failure):
    """One host process: three instances, then one whose step fails (fmi2Fatal), freed or not by the
    master; the garbage collector runs after each. pythonfmu's runtime releases the failed instance, its
    class and its log queue when the call fails and once more at fmi2FreeInstance: the instance lives
    until the master frees it, is freed then, and the class is left with its references less the
    runtime's and the instance's. The process exits 0."""
    res = subprocess.run([sys.executable, "-c", HOST, str(fmu), after_failure], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0 and "host done" in res.stdout, f"exit {res.returncode}\n{res.stderr[-2000:]}"


LIBCOSIM = """
import json, sys
from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimEnums import CosimExecutionState
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
from libcosimpy.CosimObserver import CosimObserver
from libcosimpy.CosimSlave import CosimLocalSlave

log_output_level(CosimLogLevel.WARNING)
path, refs, steps = sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3])


def execution(step_s):
    ex = CosimExecution.from_step_size(step_size=int(round(step_s * 1e9)))  # nanoseconds
    index = ex.add_local_slave(CosimLocalSlave(fmu_path=path, instance_name="rig"))
    observer = CosimObserver.create_last_value()
    ex.add_observer(observer=observer)
    return ex, index, observer


ex, index, observer = execution(1e-3)
rows = []
for _ in range(steps):
    assert ex.step()
    rows.append(observer.last_real_values(slave_index=index, variable_references=list(refs.values())))
refused, _, _ = execution(0.7e-3)
print(json.dumps({"rows": rows, "refused_step": refused.step(), "state": CosimExecutionState(refused.status().state).name}))
"""


def test_libcosim_a_second_importer_steps_the_fmu_to_fmpys_samples(fmu):
    """libcosim (the Open Simulation Platform's C++ co-simulation library, through FMI Library), which
    steps the FMU from a thread of its own, in a host process of its own: every output at each 1 ms
    step equals fmpy's bit for bit; a 0.7 ms step fails (the execution's state ERROR) with the reason in
    its log; the process exits 0."""
    pytest.importorskip("libcosimpy")
    import json

    md = fmpy.read_model_description(str(fmu), validate=False)
    refs = {x.name: x.valueReference for x in md.modelVariables if x.causality == "output"}
    steps = 300
    res = subprocess.run([sys.executable, "-c", LIBCOSIM, str(fmu), json.dumps(refs), str(steps)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, f"exit {res.returncode}\n{res.stderr[-3000:]}"
    got = json.loads(res.stdout.splitlines()[-1])
    ref = fmpy.simulate_fmu(str(fmu), stop_time=steps * STEP_S, step_size=STEP_S, output_interval=STEP_S,
                            validate=False, output=list(refs))
    rows = np.array(got["rows"])
    assert rows.shape == (steps, len(refs))
    for j, name in enumerate(refs):
        np.testing.assert_array_equal(rows[:, j], ref[name][1:], err_msg=name)
    assert rows[-1, list(refs).index("time_s")] == pytest.approx(0.3, abs=1e-12)
    assert np.abs(ref["force_fight_N"]).max() > 500  # a real force fight, not zeros
    assert got["refused_step"] is False and got["state"] == "ERROR"
    assert "communication step 0.0007 s is not a whole number of rig ticks (0.0005 s)" in res.stdout  # its log
