"""The simulation loop: MuJoCo mechanics stepped with the Python EMAs, sensors and rig computer.

Rates (all periods integer multiples of the physics step, refused otherwise):
- physics step (``rates.physics_step_s``): mj_step, PMSM electrical dynamics (exact step), load-cell
  analogue filters;
- ECU rate (``rates.ecu_rate_Hz``): PI speed and PI current loops of each EMA;
- rig computer rate (``rates.rig_rate_Hz``): P position loops, load control of the hydraulic
  actuators, load-cell sampling through the bus latency;
- log rate (scenario ``log_rate_Hz``).

The hot loop is compiled (:mod:`rigsim.core`, numba): ids and array views resolved once, noise
pre-drawn in blocks, signals buffered in a preallocated array; Python runs between spans of
``core.CHUNK_RIG_TICKS`` rig ticks (sinks, progress, Ctrl-C).
"""

from __future__ import annotations

import math
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import mujoco
import numpy as np

from . import cascade, core, motor, names, truth
from .cascade import cascade_parameters, design_gains
from .errors import DivergenceError, ScenarioError
from .model import EmaBuild, RigIds, build_spec
from .motor import pmsm_parameters
from .params import RigParameters
from .scenario import EmaImperfections, Scenario

NOISE_BLOCK_RIG_TICKS = 1000


def _ratio(period_s: float, step_s: float, what: str) -> int:
    n = period_s / step_s
    k = int(round(n))
    if k < 1 or abs(n - k) > 1e-6 * max(1.0, n):
        raise ScenarioError(f"{what}: period {period_s:.6g} s is not an integer multiple of the physics "
                            f"step {step_s:.6g} s")
    return k


def ema_build(rig: RigParameters, imp: EmaImperfections) -> EmaBuild:
    nominal = EmaBuild.nominal(rig)
    return EmaBuild(
        structure_stiffness_N_per_m=nominal.structure_stiffness_N_per_m * imp.structure_stiffness_scale,
        surface_stiffness_N_per_m=nominal.surface_stiffness_N_per_m * imp.surface_stiffness_scale,
        gearbox_stiffness_N_per_m=nominal.gearbox_stiffness_N_per_m * imp.gearbox_stiffness_scale,
        rotor_inertia_kg_m2=nominal.rotor_inertia_kg_m2 * imp.rotor_inertia_scale,
        structure_clearance_m=imp.structure_clearance_m,
        surface_clearance_m=imp.surface_clearance_m,
    )


@dataclass
class RunResult:
    """Everything a run produced. ``signals`` maps each signal name to its samples at the log rate."""

    scenario: Scenario
    rig: RigParameters
    signals: dict[str, np.ndarray]
    metrics: dict[str, float | str]
    status: str
    wall_time_s: float
    mjcf_xml: str
    builds: dict[str, EmaBuild] = field(default_factory=dict)
    analysis: dict = field(default_factory=dict)  # controller analysis data for figures (e.g. the H1 estimate)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)  # lower-rate vector series (GRNN weights)
    grnn: object | None = None  # the trained network (controllers.grnn.Grnn) when the feedforward ran

    @property
    def time_s(self) -> np.ndarray:
        return self.signals["time_s"]


SIGNALS_PER_EMA = (
    "position_ref_m", "rod/position_m", "lvdt/position_m", "position_meas_m", "housing/position_m", "motor/angle_rad",
    "motor/speed_rad_s",
    "motor/speed_demand_rad_s", "motor/current_q_A", "motor/current_demand_A", "motor/voltage_q_V",
    "motor/torque_N_m", "force_N", "load_cell/force_N",
)
SIGNALS = (
    ("time_s", "surface/deflection_rad", "surface/hinge_moment_ref_N_m", "surface/hinge_moment_N_m")
    + tuple(f"{e}/{s}" for e in names.EMAS for s in SIGNALS_PER_EMA)
    + ("force_fight/true_N", "force_fight/measured_N", "force_fight/reference_N",
       "feedback/correction_m", "feedback/integral_N_s",
       "feedforward/correction_m", "feedforward/identified_mismatch_m", "feedforward/observer_error_N")
)


TRUTH_SIGNALS = ("truth/mismatch_m", "truth/static_force_fight_N")
LOG_SIGNALS = SIGNALS + TRUTH_SIGNALS  # the columns the sinks receive
FLUSH_EVERY_S = 0.25  # simulated time between blocks sent to the sinks (and MCAP flushes)


class Simulator:
    """One run of a scenario. Build once (:meth:`__init__`), then :meth:`run`."""

    def __init__(self, scenario: Scenario, physics_step_s: float | None = None,
                 initial_weights_m: np.ndarray | None = None):
        self.scenario = scenario
        self.rig = rig = scenario.rig_parameters()
        self.dt = dt = physics_step_s if physics_step_s is not None else rig.rates.physics_step_s
        self.ecu_div = _ratio(1.0 / rig.rates.ecu_rate_Hz, dt, "rig.rates.ecu_rate_Hz")
        self.rig_div = _ratio(1.0 / rig.rates.rig_rate_Hz, dt, "rig.rates.rig_rate_Hz")
        if self.rig_div % self.ecu_div:
            raise ScenarioError("rig.rates.rig_rate_Hz: the rig period must be a multiple of the ECU period")
        self.log_div = _ratio(1.0 / scenario.log_rate_Hz, dt, "log_rate_Hz")
        self.latency_ticks = (_ratio(rig.rates.bus_latency_s, 1.0 / rig.rates.rig_rate_Hz, "rig.rates.bus_latency_s")
                              if rig.rates.bus_latency_s > 0 else 0)
        self.n_steps = int(round(scenario.duration_s / dt))
        self.n_rig = -(-self.n_steps // self.rig_div)
        imps = {"ema1": scenario.imperfections.ema1, "ema2": scenario.imperfections.ema2}
        self.imperfections = imps
        self.builds = {e: ema_build(rig, imps[e]) for e in names.EMAS}
        self.spec = build_spec(rig, self.builds, physics_step_s=dt)
        self.model = self.spec.compile()
        self.data = mujoco.MjData(self.model)
        self.ids = RigIds.resolve(self.model)
        self.feedback_design = None
        if scenario.controllers.feedback.enabled:
            from controllers.feedback import design

            self.feedback_design = design(rig, scenario.controllers.feedback)
        self.grnn = None
        if scenario.controllers.grnn.enabled:
            from controllers.feedforward import build_network, cached_error_model

            self.grnn = build_network(scenario.controllers.grnn, initial_weights_m)
            self.grnn_error_model = cached_error_model(rig, scenario.controllers.grnn.observer_disturbance_m)

    def run(self, progress: Callable[[float, float], None] | None = None, sinks: list | None = None) -> RunResult:
        """Simulate the scenario. ``progress(sim_time_s, wall_time_s)`` is called about 100 times (at most once per
        ``core.CHUNK_RIG_TICKS`` rig ticks).

        ``sinks`` (the MCAP log, a Rerun stream) receive the logged rows in blocks of ``FLUSH_EVERY_S``
        of simulated time while the run goes on (``write_block``, ``write_weights``) and ``close(status)``
        when it ends. Ctrl-C ends the run early with status "interrupted". The wall time (and real-time
        factor) leave out loading or compiling the compiled loop, a once-per-process cost."""
        t_wall0 = time.perf_counter()
        sc, rig, m, d, ids = self.scenario, self.rig, self.model, self.data, self.ids
        dt, ecu_div, rig_div = self.dt, self.ecu_div, self.rig_div
        t_rig = rig_div * dt
        mujoco.mj_forward(m, d)

        # --- references on the rig-computer grid
        t_grid = np.arange(self.n_rig) * t_rig
        pos_ref = sc.position.evaluate(t_grid)
        half_diff = 0.5 * sc.position_difference.evaluate(t_grid)
        refs = {"ema1": pos_ref + half_diff, "ema2": pos_ref - half_diff}
        for name, ref in refs.items():
            k = int(np.argmax(np.abs(ref))) if len(ref) else 0
            if len(ref) and abs(ref[k]) > rig.ema.stroke_limit_m:
                raise ScenarioError(f"position: {name}'s reference reaches {ref[k] * 1e3:.1f} mm at t = {t_grid[k]:.3f} s, "
                                    f"beyond the stroke limit +-{rig.ema.stroke_limit_m * 1e3:.1f} mm (rig.ema.stroke_limit_m)")
        ref_table = np.ascontiguousarray(np.stack([  # rows: core.REF_*
            refs["ema1"], refs["ema2"], sc.hinge_moment.evaluate(t_grid) * np.ones(self.n_rig),
            sc.controllers.force_fight_reference.evaluate(t_grid) * np.ones(self.n_rig)]), dtype=float)

        # --- force-fight feedback (rig computer): Δx* split over the two position references
        fb_set = sc.controllers.feedback
        fb_st, fb_p = np.zeros(2), np.zeros(4)
        if fb_set.enabled:
            from controllers.feedback import ForceFightPI

            d_fb = self.feedback_design
            fb = ForceFightPI(d_fb.kp_m_per_N, d_fb.ki_m_per_N_s, t_rig, fb_set.correction_limit_m)
            fb_st, fb_p = fb.state, fb.params

        # --- GRNN feedforward (rig computer): Δx*_GRNN joins the feedback's Δx* on the same split
        from controllers.feedforward import GrnnFeedforward

        gset = sc.controllers.grnn
        w_div = 1
        theta, ff_q, ff_inputs = np.zeros(1), np.zeros(1), np.zeros(1, np.int64)
        (ff_corr, ff_learn), n_w = GrnnFeedforward.placeholder_arrays(), 1
        w_width = 1
        if self.grnn is not None:
            ff = GrnnFeedforward(self.grnn, self.grnn_error_model,
                                 gset.learning_rate_per_s, gset.weight_limit_m, self.latency_ticks,
                                 learning=gset.learning, leakage_per_s=gset.leakage_per_s)
            ff_inputs = np.array([core.GRNN_INPUTS.index(i.name) for i in gset.inputs], np.int64)
            ff_q = np.zeros(len(ff_inputs))
            theta = self.grnn.theta  # learnt in place
            ff_corr, ff_learn = ff.correction_arrays(), ff.learn_arrays()
            w_div = max(1, int(round(rig.rates.rig_rate_Hz / gset.weights_log_rate_Hz)))
            n_w, w_width = self.n_rig // w_div + 1, self.grnn.n_neurons
        w_t, w_buf = np.zeros(n_w), np.zeros((n_w, w_width))

        # --- EMAs: plant (with mismatch) and controllers (nominal gains x tuning mismatch)
        gains = design_gains(rig)
        mot = rig.ema.motor
        mot_p, casc_p = [], []
        for e in names.EMAS:
            imp = self.imperfections[e]
            mot_p.append(pmsm_parameters(mot.resistance_ohm * imp.resistance_scale,
                                         mot.inductance_q_H * imp.inductance_scale,
                                         mot.torque_constant_V_s_per_rad * imp.torque_constant_scale, dt))
            casc_p.append(cascade_parameters(gains.scaled(imp.control_gain_scale), ecu_div * dt,
                                             rig.ema.motor_speed_max_rad_s, mot.current_max_A, mot.voltage_max_V))
        mot_p, casc_p = np.array(mot_p), np.array(casc_p)
        mot_st, casc_st = np.zeros((2, motor.N_STATE)), np.zeros((2, cascade.N_STATE))
        e1, e2 = ids.emas["ema1"], ids.emas["ema2"]
        imp1, imp2 = self.imperfections["ema1"], self.imperfections["ema2"]

        # --- sensors, drivetrain, links, load actuators: the compiled loop's parameters
        sens = rig.sensors
        noise_on = sc.sensors.noise
        seeds = np.random.SeedSequence(sc.seed).spawn(2)
        rng_rig, rng_ecu = (np.random.default_rng(s) for s in seeds)
        ecu_per_rig = rig_div // ecu_div
        rig_sigma = np.array([sens.lvdt_noise_m, sens.lvdt_noise_m, sens.load_cell_noise_N, sens.load_cell_noise_N])
        ecu_sigma = np.array([sens.resolver_speed_noise_rad_s, sens.resolver_speed_noise_rad_s,
                              sens.current_noise_A, sens.current_noise_A])
        l1t, l2t = e1.link_tendon, e2.link_tendon
        moment_adr = []
        for a in ids.load_actuators:
            adr, nnz = int(d.moment_rowadr[a]), int(d.moment_rownnz[a])
            if nnz != 1 or int(d.moment_colind[adr]) != ids.hinge_dof:
                raise RuntimeError("load actuator transmission must act on the surface hinge only")
            moment_adr.append(adr)
        lead_on = bool(imp1.lead_error_per_m or imp1.lead_error_periodic_m
                       or imp2.lead_error_per_m or imp2.lead_error_periodic_m)
        n_log = self.n_steps // self.log_div + 1
        ip = np.zeros(core.N_INT, np.int64)
        ip[[core.I_HINGE_Q, core.I_ROD1_Q, core.I_ROD2_Q, core.I_HOUSING1_Q, core.I_HOUSING2_Q, core.I_MOTOR1_Q,
            core.I_MOTOR2_Q, core.I_MOTOR1_V, core.I_MOTOR2_V, core.I_ROD1_V, core.I_ROD2_V, core.I_TORQUE1_U,
            core.I_TORQUE2_U, core.I_LINK1_T, core.I_LINK2_T, core.I_LOAD1_U, core.I_LOAD2_U, core.I_MOMENT1,
            core.I_MOMENT2]] = [
            ids.hinge_qpos, e1.rod_qpos, e2.rod_qpos, e1.housing_qpos, e2.housing_qpos, e1.motor_qpos, e2.motor_qpos,
            e1.motor_dof, e2.motor_dof, e1.rod_dof, e2.rod_dof, e1.motor_ctrl, e2.motor_ctrl, l1t, l2t,
            ids.load_ctrl[0], ids.load_ctrl[1], moment_adr[0], moment_adr[1]]
        ip[[core.I_ECU_DIV, core.I_RIG_DIV, core.I_LOG_DIV, core.I_N_STEPS, core.I_RESOLVER, core.I_LEAD_ON,
            core.I_FEEDBACK_ON, core.I_GRNN_ON, core.I_WEIGHTS_DIV, core.I_N_LOG, core.I_ECU_PER_RIG]] = [
            ecu_div, rig_div, self.log_div, self.n_steps, sens.position_feedback == "resolver", lead_on,
            fb_set.enabled, self.grnn is not None, w_div, n_log, ecu_per_rig]
        fp = np.zeros(core.N_FLOAT)
        lo1, hi1 = m.tendon_lengthspring[l1t]
        lo2, hi2 = m.tendon_lengthspring[l2t]
        fp[[core.F_DT, core.F_T_RIG, core.F_SPLIT1, core.F_SPLIT2, core.F_LVDT_RES, core.F_LVDT_G1, core.F_LVDT_O1,
            core.F_LVDT_G2, core.F_LVDT_O2, core.F_LC_G1, core.F_LC_O1, core.F_LC_G2, core.F_LC_O2, core.F_LC_ALPHA,
            core.F_R_DRIVE, core.F_RES_Q, core.F_KGB1, core.F_KGB2, core.F_EPS1, core.F_LPA1, core.F_EPS2,
            core.F_LPA2, core.F_KW, core.F_K1, core.F_K2, core.F_DMP1, core.F_DMP2, core.F_LO1, core.F_HI1,
            core.F_LO2, core.F_HI2, core.F_LOAD_ALPHA, core.F_LOAD_FMAX]] = [
            dt, t_rig, fb_set.split_ema1, 1.0 - fb_set.split_ema1,
            sens.lvdt_resolution_m if sc.sensors.quantization else 0.0,
            1.0 + imp1.lvdt_gain_error, imp1.lvdt_offset_m, 1.0 + imp2.lvdt_gain_error, imp2.lvdt_offset_m,
            1.0 + imp1.load_cell_gain_error, imp1.load_cell_offset_N, 1.0 + imp2.load_cell_gain_error,
            imp2.load_cell_offset_N, 1.0 - math.exp(-2.0 * math.pi * sens.load_cell_bandwidth_Hz * dt),
            rig.ema.drivetrain.ratio_m_per_rad, sens.resolver_resolution_rad if sc.sensors.quantization else 0.0,
            m.tendon_stiffness[e1.gearbox_tendon], m.tendon_stiffness[e2.gearbox_tendon],
            imp1.lead_error_per_m, imp1.lead_error_periodic_m, imp2.lead_error_per_m, imp2.lead_error_periodic_m,
            2.0 * math.pi / rig.ema.drivetrain.screw_lead_m,
            m.tendon_stiffness[l1t], m.tendon_stiffness[l2t], m.tendon_damping[l1t], m.tendon_damping[l2t],
            lo1, hi1, lo2, hi2, 1.0 - math.exp(-2.0 * math.pi * rig.load.force_bandwidth_Hz * t_rig),
            rig.load.force_max_N]
        # bounds for divergence detection
        fp[[core.F_STROKE_BOUND, core.F_HOUSING_BOUND, core.F_CURRENT_BOUND, core.F_FORCE_BOUND]] = [
            1.5 * rig.ema.stroke_limit_m,
            0.01,  # 10 mm in a 1e8 N/m attachment is 1 MN: not a physical state
            10.0 * mot.current_max_A, 20.0 * rig.ema.stall_force_N]
        st, ist = np.zeros(core.N_STATE), np.zeros(core.N_ISTATE, np.int64)
        lat_buf = np.zeros((2, self.latency_ticks + 1))  # load cells through the bus latency (rig ticks)
        buf = np.full((n_log, len(SIGNALS)), np.nan)

        progress_every = max(1, self.n_rig // 100)
        status = "completed"
        sinks = list(sinks or [])
        flush_rows = max(1, int(round(FLUSH_EVERY_S * sc.log_rate_Hz)))
        head = (core.mj_step_c(), m._address, d._address)
        views = (d.qpos, d.qvel, d.ctrl, d.qfrc_applied, d.ten_length, d.ten_velocity, d.actuator_moment)
        tail = (casc_st, casc_p, mot_st, mot_p, st, ist, lat_buf, fb_st, fb_p, theta, ff_q, ff_inputs, ff_corr,
                ff_learn, buf, w_t, w_buf)

        def span(rk0, rk1, rig_noise, ecu_noise, noise_rk0):
            core.rig_ticks(*head, rk0, rk1, *views, ip, fp, ref_table, rig_noise, ecu_noise, noise_rk0, *tail)

        flushed = [0, 0]  # rows and weight rows already sent

        def emit(targets):
            flushed[:] = self._emit(targets, buf, flushed[0], int(ist[core.J_ROW]), w_t, w_buf, flushed[1],
                                    int(ist[core.J_N_WEIGHTS]))
        bad_qacc = d.warning[mujoco.mjtWarning.mjWARN_BADQACC]
        # Ctrl-C sets a flag the loop checks between calls of the compiled loop, so that it never
        # lands inside a block being written to the sinks (a second Ctrl-C interrupts at once)
        stop = [False]

        def on_sigint(signum, frame):
            if stop[0]:
                raise KeyboardInterrupt
            stop[0] = True

        old_handler = (signal.signal(signal.SIGINT, on_sigint)
                       if threading.current_thread() is threading.main_thread() else None)
        rig_noise = ecu_noise = None
        noise_rk0 = 0
        next_progress = 0
        # an empty span loads (or, after a change, compiles) the loop: a once-per-process cost the
        # wall time and real-time factor leave out
        t_load = time.perf_counter()
        span(0, 0, np.zeros((1, 4)), np.zeros((1, 4)), 0)
        t_wall0 += time.perf_counter() - t_load
        try:
            rk = 0
            while rk < self.n_rig:
                if stop[0]:
                    raise KeyboardInterrupt
                if rk % NOISE_BLOCK_RIG_TICKS == 0:  # noise pre-drawn in blocks, in a seed-fixed order
                    nb = min(NOISE_BLOCK_RIG_TICKS, self.n_rig - rk)
                    noise_rk0 = rk
                    if noise_on:
                        rig_noise = rng_rig.standard_normal((nb, 4)) * rig_sigma
                        ecu_noise = rng_ecu.standard_normal((nb * ecu_per_rig, 4)) * ecu_sigma
                    else:
                        rig_noise, ecu_noise = np.zeros((nb, 4)), np.zeros((nb * ecu_per_rig, 4))
                rk1 = min(rk + core.CHUNK_RIG_TICKS, noise_rk0 + NOISE_BLOCK_RIG_TICKS, self.n_rig)
                span(rk, rk1, rig_noise, ecu_noise, noise_rk0)
                rk = rk1
                if ist[core.J_DIVERGED]:
                    self._diverged(ist[core.J_STEP] * dt, core.DIVERGED_STATES[int(ist[core.J_DIVERGED])],
                                   st[core.S_DIV_VALUE], None if math.isnan(st[core.S_DIV_BOUND]) else st[core.S_DIV_BOUND])
                if bad_qacc.number:  # MuJoCo reset the state after a non-finite or huge acceleration
                    self._diverged(ist[core.J_STEP] * dt, f"qacc of degree of freedom {bad_qacc.lastinfo} "
                                   "(MuJoCo reset the simulation)", math.inf)
                if progress is not None and rk >= next_progress:
                    progress(ist[core.J_STEP] * dt, time.perf_counter() - t_wall0)
                    next_progress = rk + progress_every
                if sinks and ist[core.J_ROW] - flushed[0] >= flush_rows:
                    emit(sinks)
        except KeyboardInterrupt:
            status = "interrupted"  # finish the record cleanly; the caller reports the interruption
        except DivergenceError as exc:
            emit(sinks)
            for s in sinks:
                s.close("diverged", {"error": str(exc)})
            raise
        finally:
            if old_handler is not None:
                signal.signal(signal.SIGINT, old_handler)
        if sinks:
            emit(sinks)
        row, n_w = int(ist[core.J_ROW]), int(ist[core.J_N_WEIGHTS])

        buf = buf[:row]
        signals = {name: buf[:, k].copy() for k, name in enumerate(SIGNALS)}
        signals.update(truth.mismatch_signals(signals, self.imperfections, self.builds, rig))
        wall = time.perf_counter() - t_wall0
        if progress is not None:
            progress(self.n_steps * dt, wall)
        from .metrics import compute_metrics

        metrics = compute_metrics(signals, sc, wall, status)
        result = RunResult(sc, rig, signals, metrics, status, wall, self.spec.to_xml(), self.builds)
        if self.grnn is not None:
            result.grnn = self.grnn
            result.arrays = {"grnn/weights_time_s": w_t[:n_w].copy(), "grnn/weights_m": w_buf[:n_w].copy()}
        if sc.controllers.feedback.enabled:
            from controllers.validation import feedback_analysis

            extra, result.analysis = feedback_analysis(result)
            metrics.update(extra)
        if self.grnn is not None:
            from controllers.learning import learning_metrics

            metrics.update(learning_metrics(result))
        for s in sinks:
            s.close(status, metrics)
        return result

    def _emit(self, sinks, buf, r0, r1, w_t, w, w0, w1):
        """Send rows r0:r1 (with their ground truth) and weight rows w0:w1 to every sink."""
        if r1 > r0:
            rows = buf[r0:r1]
            block = {name: rows[:, k] for k, name in enumerate(SIGNALS)}
            tr = truth.mismatch_signals(block, self.imperfections, self.builds, self.rig)
            full = np.column_stack([rows] + [tr[n] for n in TRUTH_SIGNALS])
            for s in sinks:
                s.write_block(rows[:, 0], full)
        if w1 > w0:
            for s in sinks:
                s.write_weights(w_t[w0:w1], w[w0:w1])
        return r1, w1

    @staticmethod
    def _diverged(t: float, state: str, value: float, bound: float | None = None) -> None:
        raise DivergenceError(t, state, float(value), bound)


def run(scenario: Scenario, progress: Callable[[float, float], None] | None = None,
        physics_step_s: float | None = None, initial_weights_m: np.ndarray | None = None) -> RunResult:
    """Run ``scenario`` on its rig; the library entry point used by the CLI, the tests and the sweeps.

    ``initial_weights_m``: GRNN weights to start from (a previous stage's), instead of the scenario's.
    """
    return Simulator(scenario, physics_step_s=physics_step_s, initial_weights_m=initial_weights_m).run(progress)
