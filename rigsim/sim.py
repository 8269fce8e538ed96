"""The simulation loop: MuJoCo mechanics stepped with the Python EMAs, sensors and rig computer.

Rates (all periods integer multiples of the physics step, refused otherwise):
- physics step (``rates.physics_step_s``): mj_step, PMSM electrical dynamics (exact step), load-cell
  analogue filters;
- ECU rate (``rates.ecu_rate_Hz``): PI speed and PI current loops of each EMA;
- rig computer rate (``rates.rig_rate_Hz``): P position loops, load control of the hydraulic
  actuators, load-cell sampling through the bus latency;
- log rate (scenario ``log_rate_Hz``).

The hot loop is built for speed: ids and array views resolved once, plain Python floats, noise
pre-drawn in blocks, signals buffered in a preallocated array.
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

from . import names, truth
from .cascade import CascadeController, design_gains
from .errors import DivergenceError, ScenarioError
from .model import EmaBuild, RigIds, build_spec
from .motor import PmsmElectrical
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
        """Simulate the scenario. ``progress(sim_time_s, wall_time_s)`` is called about 100 times.

        ``sinks`` (the MCAP log, a Rerun stream) receive the logged rows in blocks of ``FLUSH_EVERY_S``
        of simulated time while the run goes on (``write_block``, ``write_weights``) and ``close(status)``
        when it ends. Ctrl-C ends the run early with status "interrupted"."""
        t_wall0 = time.perf_counter()
        sc, rig, m, d, ids = self.scenario, self.rig, self.model, self.data, self.ids
        dt, ecu_div, rig_div = self.dt, self.ecu_div, self.rig_div
        t_rig = rig_div * dt
        mujoco.mj_forward(m, d)

        # --- references on the rig-computer grid
        t_grid = np.arange(self.n_rig) * t_rig
        pos_ref = sc.position.evaluate(t_grid)
        half_diff = 0.5 * sc.position_difference.evaluate(t_grid)
        moment_ref = sc.hinge_moment.evaluate(t_grid).tolist()
        refs = {"ema1": pos_ref + half_diff, "ema2": pos_ref - half_diff}
        for name, ref in refs.items():
            k = int(np.argmax(np.abs(ref))) if len(ref) else 0
            if len(ref) and abs(ref[k]) > rig.ema.stroke_limit_m:
                raise ScenarioError(f"position: {name}'s reference reaches {ref[k] * 1e3:.1f} mm at t = {t_grid[k]:.3f} s, "
                                    f"beyond the stroke limit +-{rig.ema.stroke_limit_m * 1e3:.1f} mm (rig.ema.stroke_limit_m)")
        ref1_list, ref2_list = refs["ema1"].tolist(), refs["ema2"].tolist()
        ff_ref_list = sc.controllers.force_fight_reference.evaluate(t_grid).tolist()

        # --- force-fight feedback (rig computer): Δx* split over the two position references
        fb_set = sc.controllers.feedback
        fb = None
        split1, split2 = fb_set.split_ema1, 1.0 - fb_set.split_ema1
        if fb_set.enabled:
            from controllers.feedback import ForceFightPI

            d_fb = self.feedback_design
            fb = ForceFightPI(d_fb.kp_m_per_N, d_fb.ki_m_per_N_s, t_rig, fb_set.correction_limit_m)
        fb_u = fb_int = 0.0

        # --- GRNN feedforward (rig computer): Δx*_GRNN joins the feedback's Δx* on the same split
        ff = None
        ff_u = ff_est = ff_err = 0.0
        gset = sc.controllers.grnn
        w_arrays_t, w_arrays = [], []
        w_div = 0
        if self.grnn is not None:
            from controllers.feedforward import GrnnFeedforward

            ff = GrnnFeedforward(self.grnn, self.grnn_error_model,
                                 gset.learning_rate_per_s, gset.weight_limit_m, self.latency_ticks,
                                 learning=gset.learning, leakage_per_s=gset.leakage_per_s)
            ff_inputs = [("force", "stroke", "speed").index(i.name) for i in gset.inputs]
            w_div = max(1, int(round(rig.rates.rig_rate_Hz / gset.weights_log_rate_Hz)))

        # --- EMAs: plant (with mismatch) and controllers (nominal gains x tuning mismatch)
        gains = design_gains(rig)
        mot = rig.ema.motor
        motors, ctrls = [], []
        for e in names.EMAS:
            imp = self.imperfections[e]
            motors.append(PmsmElectrical(mot.resistance_ohm * imp.resistance_scale,
                                         mot.inductance_q_H * imp.inductance_scale,
                                         mot.torque_constant_V_s_per_rad * imp.torque_constant_scale, dt))
            ctrls.append(CascadeController(gains.scaled(imp.control_gain_scale), ecu_div * dt,
                                           rig.ema.motor_speed_max_rad_s, mot.current_max_A, mot.voltage_max_V))
        mot1, mot2 = motors
        c1, c2 = ctrls
        e1, e2 = ids.emas["ema1"], ids.emas["ema2"]
        imp1, imp2 = self.imperfections["ema1"], self.imperfections["ema2"]

        # --- sensors
        sens = rig.sensors
        noise_on = sc.sensors.noise
        lvdt_res = sens.lvdt_resolution_m if sc.sensors.quantization else 0.0
        lvdt_g1, lvdt_o1 = 1.0 + imp1.lvdt_gain_error, imp1.lvdt_offset_m
        lvdt_g2, lvdt_o2 = 1.0 + imp2.lvdt_gain_error, imp2.lvdt_offset_m
        lc_g1, lc_o1 = 1.0 + imp1.load_cell_gain_error, imp1.load_cell_offset_N
        lc_g2, lc_o2 = 1.0 + imp2.load_cell_gain_error, imp2.load_cell_offset_N
        lc_alpha = 1.0 - math.exp(-2.0 * math.pi * sens.load_cell_bandwidth_Hz * dt)
        seeds = np.random.SeedSequence(sc.seed).spawn(2)
        rng_rig, rng_ecu = (np.random.default_rng(s) for s in seeds)
        ecu_per_rig = rig_div // ecu_div
        rig_sigma = np.array([sens.lvdt_noise_m, sens.lvdt_noise_m, sens.load_cell_noise_N, sens.load_cell_noise_N])
        ecu_sigma = np.array([sens.resolver_speed_noise_rad_s, sens.resolver_speed_noise_rad_s,
                              sens.current_noise_A, sens.current_noise_A])

        # --- position feedback (LVDT or resolver) and the ball screw's lead error
        r_drive = rig.ema.drivetrain.ratio_m_per_rad
        pf_resolver = sens.position_feedback == "resolver"
        res_q = sens.resolver_resolution_rad if sc.sensors.quantization else 0.0
        m1q, m2q = e1.motor_qpos, e2.motor_qpos
        r1v, r2v = e1.rod_dof, e2.rod_dof
        qfrc = d.qfrc_applied
        kgb1 = float(m.tendon_stiffness[e1.gearbox_tendon])
        kgb2 = float(m.tendon_stiffness[e2.gearbox_tendon])
        eps1, lpa1 = imp1.lead_error_per_m, imp1.lead_error_periodic_m
        eps2, lpa2 = imp2.lead_error_per_m, imp2.lead_error_periodic_m
        lead_on = bool(eps1 or lpa1 or eps2 or lpa2)
        kw = 2.0 * math.pi / rig.ema.drivetrain.screw_lead_m
        pos1 = pos2 = 0.0

        # --- mechanics: array views and compliant-element constants, resolved once
        qpos, qvel, ctrl = d.qpos, d.qvel, d.ctrl
        ten_len, ten_vel = d.ten_length, d.ten_velocity
        hq = ids.hinge_qpos
        r1q, r2q = e1.rod_qpos, e2.rod_qpos
        h1q, h2q = e1.housing_qpos, e2.housing_qpos
        m1v, m2v = e1.motor_dof, e2.motor_dof
        u1, u2 = e1.motor_ctrl, e2.motor_ctrl
        l1t, l2t = e1.link_tendon, e2.link_tendon
        k1, k2 = float(m.tendon_stiffness[l1t]), float(m.tendon_stiffness[l2t])
        dmp1, dmp2 = float(m.tendon_damping[l1t]), float(m.tendon_damping[l2t])
        lo1, hi1 = (float(v) for v in m.tendon_lengthspring[l1t])
        lo2, hi2 = (float(v) for v in m.tendon_lengthspring[l2t])
        la1, la2 = ids.load_ctrl
        load_acts = ids.load_actuators
        moment_adr = []
        for a in load_acts:
            adr, nnz = int(d.moment_rowadr[a]), int(d.moment_rownnz[a])
            if nnz != 1 or int(d.moment_colind[adr]) != ids.hinge_dof:
                raise RuntimeError("load actuator transmission must act on the surface hinge only")
            moment_adr.append(adr)
        ma1, ma2 = moment_adr
        act_moment = d.actuator_moment
        load_alpha = 1.0 - math.exp(-2.0 * math.pi * rig.load.force_bandwidth_Hz * t_rig)
        fmax_load = rig.load.force_max_N
        load_f1 = load_f2 = 0.0

        # --- bounds for divergence detection
        stroke_bound = 1.5 * rig.ema.stroke_limit_m
        housing_bound = 0.01  # 10 mm in a 1e8 N/m attachment is 1 MN: not a physical state
        current_bound = 10.0 * mot.current_max_A
        force_bound = 20.0 * rig.ema.stall_force_N

        # --- logging buffers
        n_log = self.n_steps // self.log_div + 1
        buf = np.full((n_log, len(SIGNALS)), np.nan)
        row = 0
        log_countdown = 0

        # --- load-cell state: analogue filter (physics rate) and bus latency (rig ticks)
        f1_filt = f2_filt = 0.0
        lat = self.latency_ticks
        lat_buf1 = [0.0] * (lat + 1)
        lat_buf2 = [0.0] * (lat + 1)
        lat_idx = 0
        lc1_seen = lc2_seen = 0.0
        lvdt1 = lvdt2 = 0.0
        torque1 = torque2 = 0.0

        progress_every = max(1, self.n_rig // 100)
        step = 0
        rig_noise = ecu_noise = None
        mj_step = mujoco.mj_step
        status = "completed"
        sinks = list(sinks or [])
        flush_rows = max(1, int(round(FLUSH_EVERY_S * sc.log_rate_Hz)))
        flushed_rows = flushed_w = 0
        # Ctrl-C sets a flag the loop checks at each rig tick, so that it never lands inside a block
        # being written to the sinks (a second Ctrl-C interrupts at once)
        stop = [False]

        def on_sigint(signum, frame):
            if stop[0]:
                raise KeyboardInterrupt
            stop[0] = True

        old_handler = (signal.signal(signal.SIGINT, on_sigint)
                       if threading.current_thread() is threading.main_thread() else None)
        try:
            for rk in range(self.n_rig):
                if stop[0]:
                    raise KeyboardInterrupt
                b = rk % NOISE_BLOCK_RIG_TICKS
                if b == 0:
                    nb = min(NOISE_BLOCK_RIG_TICKS, self.n_rig - rk)
                    if noise_on:
                        rig_noise = (rng_rig.standard_normal((nb, 4)) * rig_sigma).tolist()
                        ecu_noise = (rng_ecu.standard_normal((nb * ecu_per_rig, 4)) * ecu_sigma).tolist()
                    else:
                        rig_noise = [[0.0] * 4] * nb
                        ecu_noise = [[0.0] * 4] * (nb * ecu_per_rig)
                n_lvdt1, n_lvdt2, n_lc1, n_lc2 = rig_noise[b]

                # ---- rig computer tick: sensors in, position loops, load control
                x1 = qpos[r1q]
                x2 = qpos[r2q]
                lvdt1 = lvdt_g1 * x1 + lvdt_o1 + n_lvdt1
                lvdt2 = lvdt_g2 * x2 + lvdt_o2 + n_lvdt2
                if lvdt_res:
                    lvdt1 = round(lvdt1 / lvdt_res) * lvdt_res
                    lvdt2 = round(lvdt2 / lvdt_res) * lvdt_res
                if pf_resolver:  # nut travel from the resolver angle: r * phi
                    a1 = qpos[m1q]
                    a2 = qpos[m2q]
                    if res_q:
                        a1 = round(a1 / res_q) * res_q
                        a2 = round(a2 / res_q) * res_q
                    pos1 = r_drive * a1
                    pos2 = r_drive * a2
                else:
                    pos1 = lvdt1
                    pos2 = lvdt2
                lat_buf1[lat_idx] = lc_g1 * f1_filt + lc_o1 + n_lc1
                lat_buf2[lat_idx] = lc_g2 * f2_filt + lc_o2 + n_lc2
                lat_idx = (lat_idx + 1) % (lat + 1)
                lc1_seen = lat_buf1[lat_idx]
                lc2_seen = lat_buf2[lat_idx]
                ff_ref = ff_ref_list[rk]
                dF_seen = lc1_seen - lc2_seen
                if fb is not None:
                    fb_u = fb.tick(ff_ref, dF_seen)
                    fb_int = fb.integral_N_s
                if ff is not None:
                    ops = (0.5 * (lc1_seen + lc2_seen), 0.5 * (pos1 + pos2), 0.5 * r_drive * (qvel[m1v] + qvel[m2v]))
                    ff_u = ff.correction([ops[k] for k in ff_inputs])
                    ff_est = ff.estimate_m
                u_corr = fb_u + ff_u  # 0.0 with both controllers off: the references pass unchanged
                xref1 = ref1_list[rk] + split1 * u_corr
                xref2 = ref2_list[rk] - split2 * u_corr
                if ff is not None:
                    ff.learn(dF_seen, u_corr)
                    ff_err = ff.error_N
                    if rk % w_div == 0:
                        w_arrays_t.append(rk * t_rig)
                        w_arrays.append(self.grnn.theta.copy())
                c1.position_tick(xref1, pos1)
                c2.position_tick(xref2, pos2)
                # load control: demanded moment split over the two cylinders, divided by each moment arm
                t_h = moment_ref[rk]
                cmd1 = 0.5 * t_h / act_moment[ma1]
                cmd2 = 0.5 * t_h / act_moment[ma2]
                load_f1 += load_alpha * (cmd1 - load_f1)
                load_f2 += load_alpha * (cmd2 - load_f2)
                load_f1 = fmax_load if load_f1 > fmax_load else (-fmax_load if load_f1 < -fmax_load else load_f1)
                load_f2 = fmax_load if load_f2 > fmax_load else (-fmax_load if load_f2 < -fmax_load else load_f2)
                ctrl[la1] = load_f1
                ctrl[la2] = load_f2

                for j in range(rig_div):
                    w1 = qvel[m1v]
                    w2 = qvel[m2v]
                    if j % ecu_div == 0:
                        ns1, ns2, ni1, ni2 = ecu_noise[b * ecu_per_rig + j // ecu_div]
                        c1.ecu_tick(w1 + ns1, mot1.current_q_A + ni1)
                        c2.ecu_tick(w2 + ns2, mot2.current_q_A + ni2)
                    torque1 = mot1.step(c1.voltage_q_V, w1)
                    torque2 = mot2.step(c2.voltage_q_V, w2)
                    ctrl[u1] = torque1
                    ctrl[u2] = torque2
                    if lead_on:  # the ball screw's lead error: the nut sits e(s) off the nominal screw
                        s1 = r_drive * qpos[m1q]
                        s2 = r_drive * qpos[m2q]
                        g1 = kgb1 * (eps1 * s1 + lpa1 * math.sin(kw * s1))
                        g2 = kgb2 * (eps2 * s2 + lpa2 * math.sin(kw * s2))
                        qfrc[r1v] = g1
                        qfrc[m1v] = -r_drive * g1
                        qfrc[r2v] = g2
                        qfrc[m2v] = -r_drive * g2
                    mj_step(m, d)
                    step += 1
                    # load path forces (compression +), from the compliant links themselves
                    L1 = ten_len[l1t]
                    L2 = ten_len[l2t]
                    f1 = (k1 * (hi1 - L1) if L1 > hi1 else (k1 * (lo1 - L1) if L1 < lo1 else 0.0)) - dmp1 * ten_vel[l1t]
                    f2 = (k2 * (hi2 - L2) if L2 > hi2 else (k2 * (lo2 - L2) if L2 < lo2 else 0.0)) - dmp2 * ten_vel[l2t]
                    f1_filt += lc_alpha * (f1 - f1_filt)
                    f2_filt += lc_alpha * (f2 - f2_filt)

                    if log_countdown == 0:
                        log_countdown = self.log_div
                        if row < n_log:
                            delta = qpos[hq]
                            x1 = qpos[r1q]
                            x2 = qpos[r2q]
                            i1 = mot1.current_q_A
                            i2 = mot2.current_q_A
                            buf[row] = (
                                step * dt, delta, t_h,
                                load_f1 * act_moment[ma1] + load_f2 * act_moment[ma2],
                                xref1, x1, lvdt1, pos1, qpos[h1q], qpos[m1q], w1, c1.speed_demand_rad_s, i1, c1.current_demand_A,
                                c1.voltage_q_V, torque1, f1, lc1_seen,
                                xref2, x2, lvdt2, pos2, qpos[h2q], qpos[m2q], w2, c2.speed_demand_rad_s, i2, c2.current_demand_A,
                                c2.voltage_q_V, torque2, f2, lc2_seen,
                                f1 - f2, lc1_seen - lc2_seen, ff_ref, fb_u, fb_int, ff_u, ff_est, ff_err,
                            )
                            row += 1
                            if not (abs(x1) < stroke_bound and abs(x2) < stroke_bound):
                                self._diverged(step * dt, "ema rod position_m", x1 if not abs(x1) < stroke_bound else x2, stroke_bound)
                            if not (abs(qpos[h1q]) < housing_bound and abs(qpos[h2q]) < housing_bound):
                                self._diverged(step * dt, "ema housing position_m", max(qpos[h1q], qpos[h2q], key=abs), housing_bound)
                            if not (abs(i1) < current_bound and abs(i2) < current_bound):
                                self._diverged(step * dt, "ema motor current_q_A", max(i1, i2, key=abs), current_bound)
                            if not (abs(f1) < force_bound and abs(f2) < force_bound):
                                self._diverged(step * dt, "ema force_N", max(f1, f2, key=abs), force_bound)
                            if not math.isfinite(delta + w1 + w2):
                                self._diverged(step * dt, "surface/deflection_rad or motor speed", delta + w1 + w2)
                    log_countdown -= 1
                    if step >= self.n_steps:
                        break
                if progress is not None and rk % progress_every == 0:
                    progress(step * dt, time.perf_counter() - t_wall0)
                if sinks and row - flushed_rows >= flush_rows:
                    flushed_rows, flushed_w = self._emit(sinks, buf, flushed_rows, row, w_arrays_t, w_arrays, flushed_w)
        except KeyboardInterrupt:
            status = "interrupted"  # finish the record cleanly; the caller reports the interruption
        except DivergenceError as exc:
            for s in sinks:
                self._emit([s], buf, flushed_rows, row, w_arrays_t, w_arrays, flushed_w)
                s.close("diverged", {"error": str(exc)})
            raise
        finally:
            if old_handler is not None:
                signal.signal(signal.SIGINT, old_handler)
        if sinks:
            self._emit(sinks, buf, flushed_rows, row, w_arrays_t, w_arrays, flushed_w)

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
            result.arrays = {"grnn/weights_time_s": np.asarray(w_arrays_t),
                             "grnn/weights_m": np.asarray(w_arrays).reshape(len(w_arrays), self.grnn.n_neurons)}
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

    def _emit(self, sinks, buf, r0, r1, w_t, w, w0):
        """Send rows r0:r1 (with their ground truth) and the weights logged since w0 to every sink."""
        if r1 > r0:
            rows = buf[r0:r1]
            block = {name: rows[:, k] for k, name in enumerate(SIGNALS)}
            tr = truth.mismatch_signals(block, self.imperfections, self.builds, self.rig)
            full = np.column_stack([rows] + [tr[n] for n in TRUTH_SIGNALS])
            for s in sinks:
                s.write_block(rows[:, 0], full)
        if len(w) > w0:
            for s in sinks:
                s.write_weights(np.asarray(w_t[w0:]), np.asarray(w[w0:]))
        return r1, len(w)

    @staticmethod
    def _diverged(t: float, state: str, value: float, bound: float | None = None) -> None:
        raise DivergenceError(t, state, float(value), bound)


def run(scenario: Scenario, progress: Callable[[float, float], None] | None = None,
        physics_step_s: float | None = None, initial_weights_m: np.ndarray | None = None) -> RunResult:
    """Run ``scenario`` on its rig; the library entry point used by the CLI, the tests and the sweeps.

    ``initial_weights_m``: GRNN weights to start from (a previous stage's), instead of the scenario's.
    """
    return Simulator(scenario, physics_step_s=physics_step_s, initial_weights_m=initial_weights_m).run(progress)
