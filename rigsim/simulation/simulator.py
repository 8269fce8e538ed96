"""The simulation loop: MuJoCo mechanics stepped with the Python EMAs, sensors and rig computer.

Rates (all periods integer multiples of the physics step, refused otherwise):
- physics step (``rates.physics_step_s``): mj_step, PMSM electrical dynamics (exact step), load-cell
  analogue filters;
- ECU rate (``rates.ecu_rate_Hz``): PI speed and PI current loops of each EMA;
- rig computer rate (``rates.rig_rate_Hz``): P position loops, load control of the hydraulic
  actuators, load-cell sampling through the bus latency;
- log rate (scenario ``log_rate_Hz``).

The hot loop is compiled (:mod:`rigsim.engine.core`, :mod:`rigsim.engine.loopgen`, numba): ids and array views
resolved once, noise pre-drawn in blocks, signals buffered in preallocated log records; Python runs
between spans of ``core.CHUNK_RIG_TICKS`` rig ticks (sinks, progress, Ctrl-C). With a plain Python
controller (:class:`rigsim.simulation.controller.PythonController`) the loop hands over to Python every rig
tick. :meth:`Simulator.reset` / :meth:`Simulator.advance` / :meth:`Simulator.finish` are the stepping
API for external drivers (an FMU, a gymnasium environment): the same loop, n rig ticks at a time.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable
import shutil

import mujoco
import numpy as np

from rigsim.base.errors import DivergenceError, RigsimError, ScenarioError, UserCodeError
from rigsim.blocks.cascade import CASCADE_PARAMETERS, CASCADE_STATE
from rigsim.blocks.drivetrain import DRIVETRAIN_PARAMETERS
from rigsim.blocks.faults import EMA_FAULT_STATE, FAULT_EVENTS
from rigsim.blocks.load_control import LOAD_PARAMETERS, LOAD_STATE
from rigsim.blocks.monitors import (EMA_MONITOR_STATE, MONITOR_PARAMETERS, MONITOR_REQUESTS, MONITOR_STATE,
                                   REQUEST_ACTIONS)
from rigsim.blocks.motor import PMSM_PARAMETERS, PMSM_STATE
from rigsim.blocks.rig_computer import EMA_INPUTS, RIG_INPUTS, force_fight_coordinates, reduced_coordinates
from rigsim.blocks.sensors import ECU_NOISE, RIG_NOISE, SENSOR_PARAMETERS, SENSOR_STATE
from rigsim.engine import core, kernel_cache, loopgen
from rigsim.engine.signals import EMA_LOG, HEALTH_EMA_LOG, HEALTH_RIG_LOG, RIG_LOG, TRUTH_SIGNALS, loop_signal_names
from rigsim.model import equilibrium, kinematics, names, truth
from rigsim.model.mjcf import NOSLIP_ITERATIONS, RigIds, build_spec
from rigsim.model.tuning import design_gains
from rigsim.simulation import derivation
from rigsim.simulation.controller import RigContext
from rigsim.simulation.log_store import (LOG_IN_MEMORY_MAX_BYTES, LOG_IN_MEMORY_MAX_FRACTION, _available_memory_bytes,
                                        _mapped_zeros, log_directory)
from rigsim.simulation.fault_metrics import events, fault_metrics
from rigsim.simulation.metrics import compute_metrics
from rigsim.simulation.registry import memory_estimates, scenario_controllers, scenario_kernels, scenario_monitors
from rigsim.simulation.result import RunResult, signal_catalogue
from rigsim.simulation.scenario import Scenario

NOISE_BLOCK_RIG_TICKS = 1000


def _ratio(period_s: float, step_s: float, what: str, scenario: Scenario | None = None, of: str = "the physics step") -> int:
    n = period_s / step_s
    k = int(round(n))
    if k < 1 or abs(n - k) > 1e-6 * max(1.0, n):
        message = f"period {period_s:.6g} s is not an integer multiple of {of} {step_s:.6g} s"
        raise scenario.field_error(what, message) if scenario is not None else ScenarioError(f"{what}: {message}")
    return k


TRUTH_NAMES = tuple(s.name for s in TRUTH_SIGNALS)
FLUSH_EVERY_S = 0.25  # simulated time between blocks sent to the sinks (and MCAP flushes)


@dataclass
class _Loop:
    """The compiled loop's arguments for one run (built by :meth:`Simulator._build_loop`)."""

    mj: tuple
    views: tuple
    rig: tuple
    emas: tuple
    loads: tuple
    log: tuple
    io: tuple
    controllers: tuple
    controller_logs: tuple
    rig_sigma: np.ndarray
    ecu_sigma: np.ndarray
    rngs: tuple
    noise: tuple = ()
    span: object = None
    python_span: object = None  # the Python twin of span, for a set with a plain Python controller
    bad_qacc: object = None  # MuJoCo's warning counter of a reset after a bad acceleration

    @property
    def state(self):
        return self.rig.state[0]

    def counter(self, field: str) -> int:
        """A field of the loop state, read fast (a plain field view, not a recarray record: Python reads
        these every span)."""
        return int(self._plain_state[field][0])

    def __post_init__(self):
        self._plain_state = np.asarray(self.rig.state)


@contextmanager
def _stop_on_signals():
    """Ctrl-C (and SIGTERM, as a batch system or `kill` sends it) sets the flag it yields, which the run
    checks between spans, so that it never lands inside a block being written to the sinks; a second one
    interrupts at once. Signal handlers can be set in the main thread only: elsewhere the flag stays off."""
    stop = [False]

    def on_interrupt(signum, frame):
        if stop[0]:
            raise KeyboardInterrupt
        stop[0] = True

    main = threading.current_thread() is threading.main_thread()
    old_handlers = ({s: signal.signal(s, on_interrupt) for s in (signal.SIGINT, signal.SIGTERM)} if main else {})
    try:
        yield stop
    finally:
        for s, handler in old_handlers.items():
            signal.signal(s, handler)


def _alarms_unset(state: np.ndarray) -> np.ndarray:
    """A monitor state with every ``*_alarm_s`` at −1 (none yet)."""
    for name in state.dtype.names:
        if name.endswith("_alarm_s"):
            state[name] = -1.0
    return state


class Simulator:
    """One run of a scenario. Build once (:meth:`__init__`), then :meth:`run` — or drive it from
    outside: :meth:`reset`, then :meth:`advance` n rig ticks at a time, then :meth:`finish`."""

    def __init__(self, scenario: Scenario, physics_step_s: float | None = None,
                 handover: dict | None = None, controllers: list | None = None,
                 log_storage: str = "auto"):
        """``handover``: what a previous stage's controllers handed over, by controller name
        (:meth:`~rigsim.simulation.controller.Controller.handover`). ``controllers``: extra controllers (:mod:`rigsim.simulation.controller`) after the scenario's own.
        ``log_storage``: where the log rows and the result's signals live: ``"memory"``, ``"disk"`` (files
        mapped from :func:`log_directory`), or ``"auto"``: disk when they would take more than
        ``LOG_IN_MEMORY_MAX_BYTES`` or ``LOG_IN_MEMORY_MAX_FRACTION`` of the available memory."""
        if log_storage not in ("auto", "memory", "disk"):
            raise ValueError(f"log_storage: 'auto', 'memory' or 'disk', not {log_storage!r}")
        self.log_storage = log_storage
        kernel_cache.ensure_ready()
        self.scenario = scenario
        self.rig = rig = scenario.rig_parameters()
        self.dt = dt = physics_step_s if physics_step_s is not None else rig.rates.physics_step_s
        self.ecu_div = _ratio(1.0 / rig.rates.ecu_rate_Hz, dt, "rig.rates.ecu_rate_Hz", scenario)
        self.rig_div = _ratio(1.0 / rig.rates.rig_rate_Hz, dt, "rig.rates.rig_rate_Hz", scenario)
        if self.rig_div % self.ecu_div:
            raise scenario.field_error("rig.rates.rig_rate_Hz", "the rig period must be a multiple of the ECU period "
                                                                "(rig.rates.ecu_rate_Hz)")
        self.log_div = _ratio(1.0 / scenario.log_rate_Hz, dt, "log_rate_Hz", scenario)
        self.latency_ticks = (_ratio(rig.rates.bus_latency_s, 1.0 / rig.rates.rig_rate_Hz, "rig.rates.bus_latency_s",
                                     scenario, of="the rig-computer period")
                              if rig.rates.bus_latency_s > 0 else 0)
        self.n_steps = int(round(scenario.duration_s / dt))
        self.n_rig = -(-self.n_steps // self.rig_div)
        if self.n_steps < self.rig_div:
            raise scenario.field_error("duration_s", f"{scenario.duration_s:g} s is shorter than one rig-computer tick "
                                                     f"({self.rig_div * dt:g} s, rig.rates.rig_rate_Hz)")
        self.ema_names = names.emas(rig.ema_count)
        self.n_ema = len(self.ema_names)
        self._check_memory()
        self.imperfections = {e: scenario.imperfections.of(e) for e in self.ema_names}
        self.builds = {e: derivation.ema_build(rig, self.imperfections[e], i) for i, e in enumerate(self.ema_names)}
        self.spec = build_spec(rig, self.builds, physics_step_s=dt)
        self.model = self.spec.compile()
        self.data = mujoco.MjData(self.model)
        self.ids = RigIds.resolve(self.model)
        S, D = force_fight_coordinates(self.n_ema, scenario.controllers.split_ema1)
        # the reduced sets' coordinates, made before the run (the loop switches S, D in place)
        self._S_sets, self._D_sets = reduced_coordinates(self.n_ema, scenario.controllers.split_ema1)
        n_c = S.shape[0]
        self.context = RigContext(rig=rig, scenario=scenario, n_ema=self.n_ema, rig_period_s=self.rig_div * dt,
                                  latency_ticks=self.latency_ticks, n_rig_ticks=self.n_rig, S=S, D=D,
                                  T=np.eye(n_c),
                                  handover=dict(handover or {}))
        # the user monitors' requests to the rig computer (a row per monitor and EMA; times -1: none yet)
        self._requests = MONITOR_REQUESTS.zeros(len(scenario.monitors.custom), self.n_ema)
        self._request_actions = REQUEST_ACTIONS.zeros(len(scenario.monitors.custom), self.n_ema)
        self._request_actions.passivate_s, self._request_actions.stop_s = -1.0, -1.0
        self.monitors = scenario_monitors(self.context, self._requests)
        own = scenario_controllers(self.context)
        self.controllers = self.monitors + own + list(controllers or [])
        # the scenario's user code, by the field that names it (its errors are said as the scenario's)
        custom = own[len(own) - len(scenario.controllers.custom):] if scenario.controllers.custom else []
        self._user_code = ([(m, f"monitors.custom[{k}] ({scenario.monitors.custom[k].object})")
                            for k, m in enumerate(self.monitors)]
                           + [(c, f"controllers.custom[{k}] ({scenario.controllers.custom[k].object})")
                              for k, c in enumerate(custom)])
        self._extra_controllers, self._handover = bool(controllers), dict(handover or {})
        names_ = [c.name for c in self.controllers]
        if len(set(names_)) != len(names_):
            raise ScenarioError(f"controllers: two controllers share a name ({names_}): their signals would clash")
        # the rig's health signals are logged when the scenario injects faults or runs monitors
        self.health = bool(scenario.faults) or scenario.monitors.enabled
        if any(f.kind == "jam" for f in scenario.faults):  # the seized screw is a friction hold: exact with no-slip
            self.model.opt.noslip_iterations = max(self.model.opt.noslip_iterations, NOSLIP_ITERATIONS)
        self.signal_names = (loop_signal_names(self.n_ema, self.health)
                             + tuple(n for c in self.controllers for n in c.signal_names()))
        self.log_signals = self.signal_names + TRUTH_NAMES  # the columns the sinks receive
        self._loop: _Loop | None = None

    def mismatch_map(self):
        """The first controller's learnt map of the position mismatch
        (:class:`~rigsim.simulation.controller.MismatchMap`, for the viewer); None: none learns one."""
        return next((m for m in (c.mismatch_map() for c in self.controllers) if m is not None), None)

    def memory_estimate_bytes(self) -> dict[str, float]:
        """What a run holds in memory, by part [bytes]: the references over every rig tick (with the
        trajectories' temporaries), the log records and the result's copy of them with the ground truth,
        the registered controllers' own (:meth:`~rigsim.simulation.controller.Controller.memory_estimate_bytes`).
        Estimated before the run allocates its log."""
        sc = self.scenario
        n_log = self.n_steps // self.log_div
        row = RIG_LOG.zeros(1).dtype.itemsize + self.n_ema * EMA_LOG.zeros(1).dtype.itemsize + 8 * 16
        out = {"references": 4.0 * self.n_rig * (8 * (self.n_ema + 3)), "log and result": 2.0 * n_log * row}
        out.update(memory_estimates(sc, self.n_ema))
        return out

    def _check_memory(self) -> None:
        """Refuse what cannot fit (memory first: the references cannot move to disk), and choose where the
        log lives (:attr:`log_dir`: None in memory)."""
        need = self.memory_estimate_bytes()
        avail = _available_memory_bytes()
        log_bytes = need["log and result"]
        to_disk = self.log_storage == "disk" or (self.log_storage == "auto" and (
            log_bytes > LOG_IN_MEMORY_MAX_BYTES or (avail is not None and log_bytes > LOG_IN_MEMORY_MAX_FRACTION * avail)))
        in_memory = {k: v for k, v in need.items() if not (to_disk and k == "log and result")}
        total = sum(in_memory.values())
        if avail is not None and total > 0.8 * avail:
            parts = ", ".join(f"{k} {v / 2**30:.3g} GiB" for k, v in in_memory.items())
            raise self.scenario.field_error(
                "duration_s", f"{self.scenario.duration_s:g} s needs about {total / 2**30:.3g} GiB of memory ({parts}; {self.n_steps:.3g} physics steps, log at "
                f"{self.scenario.log_rate_Hz:g} Hz), this machine has {avail / 2**30:.3g} GiB available: shorten "
                "duration_s, lower log_rate_Hz, or split the run into stages")
        self.log_dir = None
        if to_disk:
            self.log_dir = log_directory()
            try:
                free = shutil.disk_usage(self.log_dir).free
            except OSError as exc:
                raise ScenarioError(f"the log folder {self.log_dir} ($RIGSIM_LOG_DIR or $TMPDIR) cannot be used: "
                                    f"{exc.strerror or exc}") from None
            if log_bytes > 0.9 * free:
                raise self.scenario.field_error(
                    "duration_s", f"{self.scenario.duration_s:g} s needs about {log_bytes / 2**30:.3g} GiB for its log "
                    f"(mapped from {self.log_dir}; $RIGSIM_LOG_DIR or $TMPDIR choose it) and the disk there has "
                    f"{free / 2**30:.3g} GiB free: shorten duration_s, lower log_rate_Hz, or choose another folder")

    def signal_catalogue(self) -> list[dict]:
        """Every signal this run logs: name, unit, description, rate, the block that writes it."""
        return signal_catalogue(self.ema_names, self.controllers, self.scenario.log_rate_Hz, health=self.health)

    # ------------------------------------------------------------------ building the loop
    def _references(self, t_grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sc, rig = self.scenario, self.rig
        pos_ref = sc.position.evaluate(t_grid)
        half_diff = 0.5 * sc.position_difference.evaluate(t_grid)
        pos_refs = np.zeros((self.n_ema, len(t_grid)))
        for i, name in enumerate(self.ema_names):
            # the open-loop difference input goes +1/2 to EMA 1 and -1/2 to EMA 2 (the others: none)
            ref = pos_ref + half_diff if i == 0 else (pos_ref - half_diff if i == 1 else pos_ref.copy())
            # the same deflection at its own lever arm (the rig computer knows the installation)
            ref = kinematics.stroke_at_arm(ref, rig.surface.lever_arm_m, rig.lever_arms_m[i], rig.surface.link_length_m)
            k = int(np.argmax(np.abs(ref))) if len(ref) else 0
            if len(ref) and abs(ref[k]) > rig.ema.stroke_limit_m:
                raise sc.field_error("position", f"{name}'s reference reaches {ref[k] * 1e3:.1f} mm at t = {t_grid[k]:.3f} s, "
                                     f"beyond the stroke limit +-{rig.ema.stroke_limit_m * 1e3:.1f} mm (rig.ema.stroke_limit_m)")
            pos_refs[i] = ref
        refs = core.RIG_REFERENCES.zeros(len(t_grid))
        refs.hinge_moment_N_m = sc.hinge_moment.evaluate(t_grid) * np.ones(len(t_grid))
        refs.force_fight_N = sc.controllers.force_fight_reference.evaluate(t_grid) * np.ones(len(t_grid))
        return pos_refs, refs

    def _ema_records(self) -> tuple:
        """Each block's records of every EMA (one row per EMA), built by keyword from the rig and the imperfections."""
        rig, m, dt, sc = self.rig, self.model, self.dt, self.scenario
        gains = design_gains(rig)
        sens_rows, drive_rows, mot_rows, damped_rows, casc_rows, id_rows = [], [], [], [], [], []
        faulted_rows, faulted_damped_rows = [], []
        motor_faults = {f"ema{f.ema}": f for f in sc.faults if f.kind == "motor"}
        for e in self.ema_names:
            imp, ids = self.imperfections[e], self.ids.emas[e]
            low, high = m.tendon_lengthspring[ids.link_tendon]
            sens_rows.append(derivation.sensor_row(rig, imp, dt, quantization=sc.sensors.quantization))
            drive_rows.append(derivation.drivetrain_row(
                rig, imp, gearbox_stiffness_N_per_m=m.tendon_stiffness[ids.gearbox_tendon],
                link_stiffness_N_per_m=m.tendon_stiffness[ids.link_tendon],
                link_damping_N_s_per_m=m.tendon_damping[ids.link_tendon], link_low_m=low, link_high_m=high))
            mot_rows.append(derivation.motor_row(rig, imp, dt))
            damped_rows.append(derivation.motor_row(rig, imp, dt, damping=True))
            fault = motor_faults.get(e)  # the motor this EMA runs on from its motor fault's onset
            faulted_rows.append(derivation.motor_row(rig, imp, dt, fault=fault))
            faulted_damped_rows.append(derivation.motor_row(rig, imp, dt, damping=True, fault=fault))
            casc_rows.append(derivation.cascade_row(rig, imp, gains, ecu_period_s=self.ecu_div * dt))
            id_rows.append(dict(rod_qpos=ids.rod_qpos, rod_dof=ids.rod_dof, housing_qpos=ids.housing_qpos,
                                motor_qpos=ids.motor_qpos, motor_dof=ids.motor_dof, motor_ctrl=ids.motor_ctrl,
                                link_tendon=ids.link_tendon, gearbox_tendon=ids.gearbox_tendon))
        n = self.n_ema
        return core.Emas(
            ids=core.EMA_IDS.pack_rows(id_rows), sensors=SENSOR_PARAMETERS.pack_rows(sens_rows),
            sensor_state=SENSOR_STATE.zeros(n),
            latency=np.zeros((n, self.latency_ticks + 1)),  # load cells through the bus latency (rig ticks)
            drivetrain=DRIVETRAIN_PARAMETERS.pack_rows(drive_rows), pmsm=PMSM_PARAMETERS.pack_rows(mot_rows),
            pmsm_damped=PMSM_PARAMETERS.pack_rows(damped_rows),
            pmsm_faulted=PMSM_PARAMETERS.pack_rows(faulted_rows),
            pmsm_faulted_damped=PMSM_PARAMETERS.pack_rows(faulted_damped_rows),
            pmsm_state=PMSM_STATE.zeros(n), cascade=CASCADE_PARAMETERS.pack_rows(casc_rows),
            cascade_state=CASCADE_STATE.zeros(n), plant=core.EMA_PLANT.zeros(n), faults=EMA_FAULT_STATE.zeros(n),
            monitors=_alarms_unset(EMA_MONITOR_STATE.zeros(n)))

    def _load_records(self) -> tuple:
        rig, d, t_rig = self.rig, self.data, self.rig_div * self.dt
        rows = []
        for a, ctrl in zip(self.ids.load_actuators, self.ids.load_ctrl):
            adr, nnz = int(d.moment_rowadr[a]), int(d.moment_rownnz[a])
            if nnz != 1 or int(d.moment_colind[adr]) != self.ids.hinge_dof:
                raise RuntimeError("load actuator transmission must act on the surface hinge only")
            rows.append(dict(ctrl=ctrl, moment_address=adr, share=1.0 / len(self.ids.load_actuators),
                             alpha=1.0 - math.exp(-2.0 * math.pi * rig.load.force_bandwidth_Hz * t_rig),
                             force_max_N=rig.load.force_max_N))
        return core.Loads(params=LOAD_PARAMETERS.pack_rows(rows), state=LOAD_STATE.zeros(len(rows)))

    def _build_loop(self) -> _Loop:
        sc, rig, m, d = self.scenario, self.rig, self.model, self.data
        t_rig = self.rig_div * self.dt
        mujoco.mj_forward(m, d)
        pos_refs, refs = self._references(np.arange(self.n_rig) * t_rig)
        emas, loads = self._ema_records(), self._load_records()
        imps = self.imperfections.values()
        lead_on = any(imp.lead_error_per_m or imp.lead_error_periodic_m for imp in imps)
        ctx = self.context
        io = core.Io(rig_inputs=RIG_INPUTS.zeros(), ema_inputs=EMA_INPUTS.zeros(self.n_ema),
                     u=np.zeros(ctx.n_coordinates), c=np.zeros(self.n_ema), external=np.zeros(self.n_ema))
        if sc.start == "equilibrium":
            eq = self._equilibrium(emas, loads, pos_refs[:, 0], refs[0], lead_on, io)
            equilibrium.apply(eq, d, emas, loads)
            mujoco.mj_forward(m, d)
        n_log = self.n_steps // self.log_div  # rows at steps log_div, 2 log_div, ... (each stamped at its time)
        rig_p = core.RIG_PARAMETERS.pack(
            physics_step_s=self.dt, rig_period_s=t_rig, ecu_div=self.ecu_div, rig_div=self.rig_div,
            log_div=self.log_div, ecu_per_rig=self.rig_div // self.ecu_div, n_steps=self.n_steps, n_log=n_log,
            hinge_qpos=self.ids.hinge_qpos, lead_error_on=int(lead_on),
            # divergence bounds: 10 mm in a 1e8 N/m attachment is 1 MN, not a physical state
            stroke_bound_m=1.5 * rig.ema.stroke_limit_m, housing_bound_m=0.01,
            current_bound_A=10.0 * rig.ema.motor.current_max_A, force_bound_N=20.0 * rig.ema.stall_force_N,
            # a surface past a quarter turn is no aileron state (a control surface moves some tens of degrees)
            deflection_bound_rad=0.5 * math.pi)
        rig_st = core.RIG_STATE.zeros()
        rig_st[0].measured_tick = -1
        rig_st[0].log_countdown = self.log_div - 1  # the first row after step log_div, at t = log_div * dt
        ctl = self.controllers
        compiled = all(c.compiled for c in ctl)  # else the loop hands over to Python every rig tick
        loop = _Loop(
            mj=core.Mj(step=core.mj_step_c(), model=m._address, data=d._address),
            views=core.Views(qpos=d.qpos, qvel=d.qvel, ctrl=d.ctrl, qfrc_applied=d.qfrc_applied,
                             ten_length=d.ten_length, ten_velocity=d.ten_velocity, actuator_moment=d.actuator_moment,
                             frictionloss=m.dof_frictionloss, tendon_stiffness=m.tendon_stiffness,
                             tendon_damping=m.tendon_damping, tendon_lengthspring=m.tendon_lengthspring),
            rig=core.Rig(params=rig_p, state=rig_st, S=ctx.S, D=ctx.D, S_sets=self._S_sets, D_sets=self._D_sets, T=ctx.T,
                         position_refs=pos_refs, references=refs,
                         faults=FAULT_EVENTS.pack_rows(derivation.fault_event_rows(sc.faults)),
                         fault_noise=derivation.fault_noise(sc.faults, sc.seed, self.n_rig),
                         monitor_params=MONITOR_PARAMETERS.pack(**derivation.monitor_row(
                             sc.monitors, rig, design_gains(rig).position_p_rad_per_m_s, t_rig)),
                         monitor_state=_alarms_unset(MONITOR_STATE.zeros()), requests=self._requests,
                         request_actions=self._request_actions),
            emas=emas, loads=loads,
            log=core.Log(rig=self._zeros(RIG_LOG, n_log), emas=self._zeros(EMA_LOG, n_log, self.n_ema),
                         health_rig=self._zeros(HEALTH_RIG_LOG, n_log if self.health else 0),
                         health_emas=self._zeros(HEALTH_EMA_LOG, n_log if self.health else 0, self.n_ema)),
            io=io,
            controllers=tuple(c.data for c in ctl) if compiled else (),
            controller_logs=tuple(self._zeros(c.log_record, n_log) for c in ctl),
            # noise in (sensor, EMA) order per tick: LVDT and load cell at the rig rate, speed and current at the ECU rate
            rig_sigma=derivation.noise_sigmas(RIG_NOISE, rig), ecu_sigma=derivation.noise_sigmas(ECU_NOISE, rig),
            rngs=tuple(np.random.default_rng(s) for s in np.random.SeedSequence(sc.seed).spawn(2)))
        if compiled:
            loop.span = loopgen.span_function(tuple(tuple(c.kernels) for c in ctl), len(self.monitors))
        else:
            loop.python_span = loopgen.python_span(tuple(ctl), len(self.monitors))
        loop.bad_qacc = d.warning[mujoco.mjtWarning.mjWARN_BADQACC]
        return loop

    def _equilibrium(self, emas, loads, position_refs_m, refs0, lead_on: bool, io) -> "equilibrium.Equilibrium":
        """The static state to start from, with the controllers' part in it (controllers.interface: the first
        integrating controller holds the correction the others' static corrections leave; without one, the
        others' static corrections are iterated to a fixed point with the rig)."""
        rig, ctx = self.rig, self.context
        ref_N, moment = float(refs0.force_fight_N), float(refs0.hinge_moment_N_m)

        problem = equilibrium.StaticProblem(
            model=self.model, hinge_dof=self.ids.hinge_dof, emas=emas, loads=loads.params,
            position_refs_m=position_refs_m, hinge_moment_N_m=moment, lead_error_on=lead_on,
            force_scale_N=rig.ema.stall_force_N, stroke_m=rig.ema.stroke_limit_m, lever_m=rig.surface.lever_arm_m,
            D=ctx.D, S=ctx.S, force_fight_ref_N=ref_N)

        def solve(u):
            return equilibrium.solve(problem, correction_m=u)

        def static_u(eq):
            equilibrium.inputs_into(eq, emas, position_refs_m, moment, ref_N, io.rig_inputs, io.ema_inputs)
            u = np.zeros(ctx.n_coordinates)
            for c in self.controllers:
                if not c.integrating:
                    v = c.static_correction(io.rig_inputs[0], io.ema_inputs)
                    u += 0.0 if v is None else np.asarray(v, float)
            return u

        integrating = [c for c in self.controllers if c.integrating]
        if integrating and ctx.n_coordinates:
            clearance = sum(b.surface_clearance_m + b.structure_clearance_m for b in self.builds.values())
            if clearance == 0.0:
                eq = solve(None)
            else:  # a link may carry nothing over a band of u: bracket the correction (no gradient needed)
                z_ref = np.zeros(ctx.n_coordinates)
                z_ref[0] = ref_N
                eq = equilibrium.solve_holding(solve, lambda e: equilibrium.measured_force_fight_N(e, emas, ctx.S),
                                               z_ref, span_m=1e-6 + clearance)
            if integrating[0].hold(eq.correction_m - static_u(eq)):
                return eq
        u = np.zeros(ctx.n_coordinates)
        for _ in range(8):  # a network's correction moves the state it is evaluated at, weakly
            eq = solve(u)
            u_next = static_u(eq)
            if np.max(np.abs(u_next - u), initial=0.0) <= 1e-12:
                break
            u = u_next
        return eq

    def _noise_for(self, loop: _Loop, rk: int) -> None:
        """Noise of the block holding rig tick ``rk`` (pre-drawn in blocks, in a seed-fixed order)."""
        if loop.noise and loop.noise.first_tick <= rk < loop.noise.first_tick + NOISE_BLOCK_RIG_TICKS:
            return
        rk0 = rk - rk % NOISE_BLOCK_RIG_TICKS
        nb = min(NOISE_BLOCK_RIG_TICKS, self.n_rig - rk0)
        epr, n = self.rig_div // self.ecu_div, self.n_ema
        if self.scenario.sensors.noise:
            rng_rig, rng_ecu = loop.rngs
            rig_noise = (rng_rig.standard_normal((nb, len(RIG_NOISE) * n)) * np.repeat(loop.rig_sigma, n)
                         ).reshape(nb, len(RIG_NOISE), n)
            ecu_noise = (rng_ecu.standard_normal((nb * epr, len(ECU_NOISE) * n)) * np.repeat(loop.ecu_sigma, n)
                         ).reshape(nb * epr, len(ECU_NOISE), n)
        else:
            rig_noise, ecu_noise = np.zeros((nb, len(RIG_NOISE), n)), np.zeros((nb * epr, len(ECU_NOISE), n))
        loop.noise = core.Noise(rig=rig_noise, ecu=ecu_noise, first_tick=rk0)

    def _span(self, loop: _Loop, rk0: int, rk1: int) -> int:
        """Rig ticks rk0 .. rk1-1 (inside one noise block); returns the next tick. What the scenario's user
        code raises is said as a :class:`~rigsim.base.errors.UserCodeError` naming it and the time."""
        try:
            return self._span_of(loop, rk0, rk1)
        except RigsimError:
            raise
        except Exception as exc:  # noqa: BLE001 - only re-raised as the user's when it is theirs
            culprit = self._user_culprit(exc)
            if culprit is None:
                raise
            t = float(loop.io.rig_inputs[0].time_s)
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            raise UserCodeError(f"{culprit}: {type(exc).__name__} at t = {t:.4f} s"
                                       + (f": {first}" if first else "")) from exc

    def _user_culprit(self, exc: Exception) -> str | None:
        """The user controller or monitor an exception comes from: the one whose method is in its
        traceback, or, for a compile error of the loop, the compiled ones; None: rigsim's own."""
        if not self._user_code:
            return None
        tb, selves = exc.__traceback__, {}
        while tb is not None:
            me = tb.tb_frame.f_locals.get("self")
            for obj, where in self._user_code:
                if me is obj:
                    selves[where] = True
            tb = tb.tb_next
        if selves:
            return next(iter(selves))
        if type(exc).__module__.startswith("numba"):  # the loop with their kernels does not compile
            compiled = [where for obj, where in self._user_code if obj.compiled]
            return " or ".join(compiled) + ": its kernels do not compile in the rig loop" if compiled else None
        return None

    def _span_of(self, loop: _Loop, rk0: int, rk1: int) -> int:
        if loop.span is not None:
            args = (rk0, rk1, loop.mj, loop.views, loop.rig, loop.emas, loop.loads, loop.noise, loop.log,
                    loop.io, loop.controllers, loop.controller_logs)
            if getattr(loop.span, "signatures", None) == []:  # not compiled yet (None: NUMBA_DISABLE_JIT)
                return loopgen.first_call(loop.span, args, [fn for c in self.controllers for fn in c.kernels])
            return loop.span(*args)
        return self._python_span(loop, rk0, rk1)

    def _python_span(self, loop: _Loop, rk0: int, rk1: int) -> int:
        """The same ticks with the controllers called from Python (a plain Python controller in the set):
        the span function of the same template, run by Python (:func:`rigsim.engine.loopgen.python_span`)."""
        return loop.python_span(rk0, rk1, loop.mj, loop.views, loop.rig, loop.emas, loop.loads, loop.noise, loop.log,
                                loop.io, tuple(self.controllers), loop.controller_logs)

    # ------------------------------------------------------------------ the stepping API
    def loop_cached(self) -> bool:
        """Whether this run's compiled loop is on disk (False: the first span compiles it, seconds); True
        also when a controller runs as Python (no compiled loop). Unlike :func:`loop_cached` it knows
        user controllers' kernels: they are built."""
        if not all(c.compiled for c in self.controllers):
            return True
        return loopgen.cache_present(tuple(tuple(c.kernels) for c in self.controllers), len(self.monitors))

    def reset(self) -> dict:
        """Start the run (t = 0) and return the rig computer's inputs of the first tick (:meth:`inputs`)."""
        self._start()
        self._measure(0)
        return self.inputs()

    def _start(self) -> None:
        if self._loop is not None:
            raise RuntimeError("Simulator.reset: this simulator has run; build a new one for another run")
        self._loop = self._build_loop()
        self._tick = 0
        self._t_wall0 = time.perf_counter()

    def _measure(self, rk: int) -> None:
        loop = self._loop
        if rk < self.n_rig:
            self._noise_for(loop, rk)
            core.measure_tick(rk, loop.views, loop.rig, loop.emas, loop.noise, loop.io)

    def inputs(self) -> dict:
        """What the rig computer sees at the current tick: time, ΔF*, T_h*, whether the force-fight
        compensation is on, whether the coordinates just changed, the force-fight alarm, and per EMA its
        inputs (:data:`rigsim.blocks.rig_computer.EMA_INPUTS`: passivation, motor mode and alarms among
        them), as arrays over the EMAs."""
        rig_in, ema_in = self._loop.io.rig_inputs[0], self._loop.io.ema_inputs
        out = {f: (float(rig_in[f]) if RIG_INPUTS.dtype[f].kind == "f" else int(rig_in[f])) for f in RIG_INPUTS.fields}
        out.update({f: ema_in[f].copy() for f in EMA_INPUTS.fields})
        return out

    def plant_outputs(self) -> dict:
        """The rig's true state now (what a rig cannot measure, a simulator can): per EMA the link force
        [N] and rod position [m] (arrays over the EMAs), the true force-fight coordinates [N] and the
        surface deflection [rad] — the values the log row of this instant holds."""
        loop = self._loop
        if loop is None:
            raise RuntimeError("Simulator.plant_outputs: call reset() first")
        force = np.array([loop.emas.plant[i].force_N for i in range(self.n_ema)])
        rod = np.array([float(self.data.qpos[loop.emas.ids[i].rod_qpos]) for i in range(self.n_ema)])
        return {"force_N": force, "rod_position_m": rod, "force_fight_N": np.asarray(loop.rig.S) @ force,
                "deflection_rad": float(self.data.qpos[self.ids.hinge_qpos])}

    @property
    def done(self) -> bool:
        return self._loop is not None and (self._tick >= self.n_rig or bool(self._loop.counter("diverged")))

    def advance(self, n_ticks: int = 1, correction_m=None) -> dict:
        """Run ``n_ticks`` rig ticks with the external per-EMA position-reference correction
        ``correction_m`` [m] (held; added to the controllers' own) and return the inputs of the next tick
        (after the run's last tick: that tick's). Raises DivergenceError when the run diverges."""
        if self._loop is None:
            raise RuntimeError("Simulator.advance: call reset() first")
        self._loop.io.external[:] = (0.0 if correction_m is None
                               else np.broadcast_to(np.asarray(correction_m, float), (self.n_ema,)))
        self._run_ticks(n_ticks)
        self._measure(self._tick)
        return self.inputs()

    def _run_ticks(self, n_ticks: int) -> None:
        """``n_ticks`` rig ticks (fewer at the end of the run); each span measures its ticks itself."""
        loop = self._loop
        end = min(self.n_rig, self._tick + int(n_ticks))
        while self._tick < end and not loop.counter("diverged"):
            self._noise_for(loop, self._tick)
            rk1 = min(end, loop.noise.first_tick + NOISE_BLOCK_RIG_TICKS)
            self._tick = self._span(loop, self._tick, rk1)
            self._check(loop)

    def _check(self, loop: _Loop) -> None:
        if loop.counter("diverged"):
            st = loop.state
            code, e = int(st.diverged), int(st.diverged_ema)
            state = core.DIVERGED_STATES[code]
            state = f"{self.ema_names[e]}/{state}" if e >= 0 else state
            bound = None if math.isnan(st.divergence_bound) else float(st.divergence_bound)
            # what MuJoCo saw first: the degree of freedom whose acceleration went bad
            note = (f"MuJoCo: bad acceleration of {self._dof_name(loop.bad_qacc.lastinfo)}"
                    if loop.bad_qacc.number else "")
            raise DivergenceError(int(st.step) * self.dt, state, float(st.divergence_value), bound, note)
        bad = loop.bad_qacc
        if bad.number:  # a huge but finite acceleration that no bound caught (the model has auto-reset off)
            raise DivergenceError(loop.counter("step") * self.dt, f"acceleration of {self._dof_name(bad.lastinfo)} "
                                  "(MuJoCo: not finite or huge)", math.inf)

    def _dof_name(self, dof: int) -> str:
        """A degree of freedom by its joint's name (MuJoCo's warnings give the index)."""
        m = self.model
        return f"{m.joint(int(m.dof_jntid[dof])).name} (degree of freedom {dof})" if 0 <= dof < m.nv else f"dof {dof}"

    # ------------------------------------------------------------------ a whole run
    def run(self, progress: Callable[[float, float], None] | None = None, sinks: list | None = None) -> RunResult:
        """Simulate the scenario. ``progress(sim_time_s, wall_time_s)`` is called about 100 times (at most once per
        ``core.CHUNK_RIG_TICKS`` rig ticks).

        ``sinks`` (the MCAP log, a Rerun stream) receive the logged rows in blocks of ``FLUSH_EVERY_S``
        of simulated time while the run goes on (``write_block``; the controllers' series, ``write_series``,
        and the events, ``write_events``, sent before the block's rows) and ``close(status)``
        when it ends. Ctrl-C ends the run early with status "interrupted". The wall time (and real-time
        factor) leave out loading or compiling the compiled loop, a once-per-process cost."""
        self._load_loop()
        loop = self._loop
        sinks = list(sinks or [])
        flush_rows = max(1, int(round(FLUSH_EVERY_S * self.scenario.log_rate_Hz)))
        self._flushed = {"rows": 0}  # what the sinks have: log rows, and samples of each series by name
        progress_every = max(1, self.n_rig // 100)
        next_progress = 0
        status = "completed"
        with _stop_on_signals() as stop:  # restored after the run's own handling of its end
            try:
                while not self.done:
                    if stop[0]:
                        raise KeyboardInterrupt
                    self._run_ticks(core.CHUNK_RIG_TICKS - self._tick % core.CHUNK_RIG_TICKS)
                    if progress is not None and self._tick >= next_progress:
                        progress(loop.counter("step") * self.dt, time.perf_counter() - self._t_wall0)
                        next_progress = self._tick + progress_every
                    if sinks and loop.counter("row") - self._flushed["rows"] >= flush_rows:
                        self._emit(sinks)
            except KeyboardInterrupt:
                status = "interrupted"  # finish the record cleanly; the caller reports the interruption
            except DivergenceError as exc:
                self._emit(sinks)
                # what ran up to the divergence, for the caller to keep (a run folder marked diverged)
                try:
                    exc.result = self.finish("diverged")
                    exc.result.metrics["error"] = str(exc)
                except Exception:  # noqa: BLE001 - an analysis that cannot cope with the blown-up signals
                    exc.result = None
                for s in sinks:
                    s.close("diverged", {"error": str(exc)})
                raise
        self._emit(sinks)
        result = self.finish(status, progress)
        for s in sinks:
            s.close(status, result.metrics)
        return result

    def _load_loop(self) -> None:
        """Start the run and load (or, after a change, compile) the loop by an empty span: a
        once-per-process cost the wall time and real-time factor leave out."""
        t_start = time.perf_counter()
        self._start()  # the first span measures tick 0 itself
        self._noise_for(self._loop, 0)
        t_load = time.perf_counter()
        self._span(self._loop, 0, 0)
        self._t_wall0 = t_start + (time.perf_counter() - t_load)

    def _parts(self, r0: int, r1: int) -> list[np.ndarray]:
        """Log rows r0:r1 of every log record as (rows, its signals) views, in :attr:`signal_names` order:
        every log record is all float64, so each is a 2D view of its rows (the EMAs' side by side)."""
        loop = self._loop
        n = r1 - r0
        # plain ndarrays: a recarray's every column view costs its Python __array_finalize__
        bufs = ([loop.log.rig, loop.log.emas] + ([loop.log.health_rig, loop.log.health_emas] if self.health else [])
                + [b for b in loop.controller_logs if b.dtype.names])
        return [np.asarray(b[r0:r1]).view(np.float64).reshape(n, -1) for b in bufs]

    def _matrix(self, r0: int, r1: int) -> np.ndarray:
        """Log rows r0:r1 as one (rows, signals) matrix in :attr:`signal_names` order."""
        return np.concatenate(self._parts(r0, r1), axis=1)

    def _zeros(self, record, *shape: int) -> np.ndarray:
        """Rows of a log record, in memory or (a long run) mapped from disk (:func:`_mapped_zeros`)."""
        if self.log_dir is None:
            return record.zeros(*shape)
        return _mapped_zeros(record.dtype, shape, self.log_dir).view(np.recarray)

    def _columns(self, n: int) -> dict[str, np.ndarray]:
        """The result's signals: every log column of rows 0:n as its own contiguous array (rows of one
        store, in memory or mapped from disk like the log), then the ground truth along them."""
        store = (np.empty((len(self.signal_names), n)) if self.log_dir is None
                 else _mapped_zeros(np.float64, (len(self.signal_names), n), self.log_dir))
        k = 0
        for part in self._parts(0, n):
            store[k:k + part.shape[1]] = part.T
            k += part.shape[1]
        signals = {name: store[i] for i, name in enumerate(self.signal_names)}
        return {**signals, **self._truth(signals)}

    def _block(self, r0: int, r1: int) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Log rows r0:r1: (the matrix, signal name -> its column, the ground truth along them)."""
        M = self._matrix(r0, r1)
        signals = {name: M[:, k] for k, name in enumerate(self.signal_names)}
        return M, signals, self._truth(signals)

    def _truth(self, signals: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The ground truth along logged rows: the injected mismatch and what the faults applied so far
        make (:mod:`rigsim.model.truth`)."""
        fired = [(bool(ev.fired), float(ev.fired_s)) for ev in self._loop.rig.faults] if self.scenario.faults else []
        return {**truth.mismatch_signals(signals, self.imperfections, self.builds, self.rig),
                **truth.fault_signals(signals["time_s"], signals, self.scenario.faults, fired, self.imperfections,
                                      self.builds, self.rig)}

    def _emit(self, sinks) -> None:
        """Send the controllers' series samples and the events not sent yet, then the rows (with their
        ground truth), to every sink (the events to a sink with ``write_events``): a block's series and
        events before its rows, so that a sink writing in log-time order (the MCAP log) merges them in."""
        if not sinks:
            return
        loop = self._loop
        for ctl in self.controllers:
            for series in ctl.series:
                t, v = ctl.series_samples(series.name)
                k0 = self._flushed.get(series.name, 0)
                if len(t) > k0:
                    for s in sinks:
                        s.write_series(series.name, t[k0:], v[k0:])
                self._flushed[series.name] = len(t)
        if self.health:  # the faults, alarms and passivations since the last block, to the sinks that take them
            sent = self._flushed.setdefault("events", set())
            new = [e for e in self.events() if (e["time_s"], e["what"]) not in sent]
            for s in sinks:
                if new and hasattr(s, "write_events"):
                    s.write_events(new)
            sent.update((e["time_s"], e["what"]) for e in new)
        r0, r1 = self._flushed["rows"], loop.counter("row")
        if r1 > r0:
            M, _, tr = self._block(r0, r1)
            full = np.column_stack([M] + [tr[n] for n in TRUTH_NAMES])
            for s in sinks:
                s.write_block(full[:, 0], full)
        self._flushed["rows"] = r1

    def series_names(self) -> list[str]:
        """The controllers' series of this run (:attr:`Controller.series`)."""
        return [s.name for c in self.controllers for s in c.series]

    def _arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for ctl in self.controllers:
            out.update(ctl.arrays())
        return out

    def finish(self, status: str = "completed", progress: Callable | None = None) -> RunResult:
        """The result of what has run so far (signals, metrics, the controllers' analysis)."""
        loop = self._loop
        signals = self._columns(loop.counter("row"))
        wall = time.perf_counter() - self._t_wall0
        if progress is not None:
            progress(self.n_steps * self.dt, wall)
        metrics = compute_metrics(signals, self.scenario, wall, status)
        evs, arrays = self.events(), self._arrays()
        if self.health:
            twin = self._healthy_twin_signals(status)
            metrics.update(fault_metrics(signals, evs, twin))
            if twin is not None:  # for the figures: what the rig did without its faults
                arrays.update({f"healthy_twin/{n}": twin[n].copy()
                               for n in ("time_s", "force_fight/true_N", "surface/deflection_rad")})
        result = RunResult(self.scenario, self.rig, signals, metrics, status, wall, self.spec.to_xml(), self.builds,
                           arrays=arrays, controllers=list(self.controllers), events=evs)
        for ctl in self.controllers:
            extra, data = ctl.analyse(result)
            metrics.update(extra)
            result.analysis[ctl.name] = data
        return result


    def events(self) -> list[dict]:
        """What happened so far: the faults applied, the monitors' alarms, the passivations, in time order
        (:func:`rigsim.simulation.fault_metrics.events`)."""
        loop = self._loop
        if loop is None or not self.health:
            return []
        fired = [(int(ev.fired), float(ev.fired_s)) for ev in loop.rig.faults]
        return events(loop.rig.monitor_state[0], fired, loop.emas.monitors, loop.emas.faults, self.scenario,
                      user=[(m.name, loop.rig.request_actions[k]) for k, m in enumerate(self.monitors)])

    def _healthy_twin_signals(self, status: str) -> dict | None:
        """The signals of this run's scenario without its faults (same seed: the same noise), for what the
        faults alone changed; None without faults, after a run that did not complete, or with extra
        controllers given to this simulator (their state cannot be copied)."""
        if not self.scenario.faults or status != "completed" or self._extra_controllers:
            return None
        twin = self.scenario.model_copy(update={"faults": []})
        return Simulator(twin, physics_step_s=self.dt, handover=self._handover).run().signals


def loop_cached(scenario: Scenario) -> bool:
    """Whether the scenario's compiled loop is on disk (False: the next run compiles it first, seconds),
    without building the run (a sweep's notice); True with user controllers, unknown before they are
    built (:meth:`Simulator.loop_cached` knows)."""
    kernels = scenario_kernels(scenario)
    return True if kernels is None else loopgen.cache_present(kernels)


def run(scenario: Scenario, progress: Callable[[float, float], None] | None = None,
        physics_step_s: float | None = None, handover: dict | None = None) -> RunResult:
    """Run ``scenario`` on its rig; the library entry point used by the CLI, the tests and the sweeps.

    ``handover``: what the controllers start from, by controller name, instead of the scenario's (a
    previous stage's :meth:`~rigsim.simulation.controller.Controller.handover`: the GRNN's weights).
    """
    return Simulator(scenario, physics_step_s=physics_step_s, handover=handover).run(progress)
