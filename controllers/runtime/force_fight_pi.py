"""The force-fight PI feedback of Chapter 3.1 at run time: a compiled controller of the rig computer.

In each force-fight coordinate j (z = S·F: EMA j's load cell against the mean of the others'; for two
EMAs ΔF = F_1 − F_2, :mod:`rigsim.blocks.rig_computer`), every rig tick:

    e_j = z*_j − z_j (load cells through the bus latency),   u_j = K_P·e_j + K_I·∫e_j,   |u_j| ≤ limit

with clamping anti-windup (the integrator holds while u_j is saturated and e_j drives it further out,
and while the monitors have the compensation stopped: u does not reach the EMAs then);
z*_1 = ΔF* (the scenario's force-fight reference), the other z*_j = 0. u goes to the rig computer in the
force-fight coordinates, which puts +½u on EMA 1's and −½u on EMA 2's reference for two EMAs
(``controllers.split_ema1``). The gains K_P, K_I come from the LQ output-regulator design (:mod:`rigsim.controllers.design.feedback`):
the coordinates decouple with the same plant G for any number of EMAs, so one design serves all.

When the rig computer switches to a reduced set's coordinates (``inputs.reconfigured``, three or more
EMAs, one passivated) the integrals map with T (∫e_new = T·∫e_old, :class:`~rigsim.simulation.controller.RigContext`):
the correction the driven EMAs' differences need carries over. The gains stay: the design model is one
force-fight coordinate's, the same for every set.

Signals: ``feedback/correction_m`` (u_1), ``feedback/integral_N_s`` (∫e_1).
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np

from rigsim.base.jit import inline_kernel
from rigsim.blocks.pi import clamped_pi_step
from rigsim.base.records import Record
from rigsim.blocks.rig_computer import measured_coordinate_N
from rigsim.engine.signals import Signal
from rigsim.simulation.controller import CompiledController, Kernels, RigContext
from rigsim.controllers.analysis.correction import correction_figure
from rigsim.controllers.design.design_cache import run_design
from rigsim.model.trajectory import Chirp

PI_PARAMETERS = Record("force-fight PI parameters", {
    "kp_m_per_N": "K_P", "ki_m_per_N_s": "K_I", "period_s": "T_rig", "limit_m": "|u| limit (the integrator clamps there)",
})
PiData = namedtuple("PiData", "params state S T scratch")  # the kernels' ``data`` (S, T: the rig's, live)
PI_STATE = Record("force-fight PI state", {
    "integral_N_s": "∫e: the integral of the force-fight error", "correction_m": "u: the last correction",
})


@inline_kernel
def pi_correct(data, inputs, ema_inputs, u, c):
    """u_j += PI(z*_j − z_j) in every force-fight coordinate."""
    p, st, S = data.params[0], data.state, data.S
    if inputs.reconfigured:  # ∫e ← T·∫e
        T, w = data.T, data.scratch
        for a in range(S.shape[0]):
            w[a] = 0.0
            for b in range(S.shape[0]):
                w[a] += T[a, b] * st[b].integral_N_s
        for a in range(S.shape[0]):
            st[a].integral_N_s = w[a]
    # the integrator holds while the compensation is stopped (its output does not reach the EMAs)
    period = p.period_s if inputs.compensation_on else 0.0
    for j in range(S.shape[0]):
        z = measured_coordinate_N(S, j, ema_inputs)
        ref = inputs.force_fight_ref_N if j == 0 else 0.0
        out, st[j].integral_N_s = clamped_pi_step(st[j].integral_N_s, p.kp_m_per_N, p.ki_m_per_N_s, ref - z,
                                                  period, p.limit_m)
        st[j].correction_m = out
        u[j] += out


@inline_kernel
def pi_update(data, inputs, ema_inputs, u, c):
    """Nothing to learn."""


@inline_kernel
def pi_log(data, row):
    st = data.state
    row.correction_m = st[0].correction_m
    row.integral_N_s = st[0].integral_N_s


class ForceFightPI(CompiledController):
    """The runtime PI on the compiled-controller protocol; ``data`` = :data:`PiData` (parameters, state per
    coordinate, S)."""

    name = "feedback"
    integrating = True
    signals = (Signal("correction_m", "m", "Δx* of the PI feedback (coordinate 1)", "feedback"),
               Signal("integral_N_s", "N·s", "∫(ΔF* − ΔF) of the PI feedback (coordinate 1)", "feedback"))
    kernels = Kernels(correct=pi_correct, update=pi_update, log=pi_log)
    metrics = (  # what analyse() adds to metrics.json
        Signal("feedback_kp_m_per_N", "m/N", "K_P of the PI", "feedback"),
        Signal("feedback_ki_m_per_N_s", "m/(N·s)", "K_I of the PI", "feedback"),
        Signal("bandwidth_3db_predicted_Hz", "Hz", "-3 dB bandwidth of ΔF/ΔF*, linear model (null: unstable)",
               "feedback"),
        Signal("gain_margin_dB", "dB", "gain margin of the loop as run (latency, load cells)", "feedback"),
        Signal("phase_margin_deg", "deg", "phase margin of the loop as run", "feedback"),
        Signal("delay_margin_s", "s", "extra delay to the stability limit", "feedback"),
        Signal("critical_bus_latency_s", "s", "bus latency at the stability limit", "feedback"),
        Signal("feedback_stable", "", "the loop is stable at the rig's latency", "feedback"),
        Signal("feedback_margin_warnings", "", "margins below the minimum (list of messages)", "feedback"),
        Signal("feedback_correction_max_of_limit", "", "largest |Δx*| over the correction limit", "feedback"),
        Signal("feedback_correction_at_limit_fraction", "", "fraction of the samples at the limit", "feedback"),
        Signal("bandwidth_3db_measured_Hz", "Hz", "-3 dB bandwidth from the run's H1 estimate (a chirp ΔF*)",
               "feedback"),
        Signal("frequency_response_max_deviation_dB", "dB", "largest |H1| - |model| below the bandwidth (a chirp)",
               "feedback"),
        Signal("bandwidth_3db_predicted_with_friction_Hz", "Hz", "-3 dB bandwidth of the loop with the dry friction's "
               "describing function (a chirp: at its amplitude and load; else controllers.feedback's operating point)",
               "feedback"),
        Signal("frequency_response_max_deviation_with_friction_dB", "dB", "largest |H1| - |model with friction| below "
               "the measured bandwidth (a chirp, friction on)", "feedback"),
        Signal("friction_viscous_equivalent_N_m_s_per_rad", "N·m·s/rad", "the dry friction's describing function "
               "at that bandwidth, per motor", "feedback"),
        Signal("gain_margin_with_friction_dB", "dB", "gain margin of the loop as run with that friction term", "feedback"),
        Signal("phase_margin_with_friction_deg", "deg", "phase margin of the loop as run with that friction term",
               "feedback"),
        Signal("gain_margin_without_friction_dB", "dB", "gain margin on the frictionless model of Eq. 9", "feedback"),
        Signal("phase_margin_without_friction_deg", "deg", "phase margin on the frictionless model of Eq. 9", "feedback"),
    )

    def __init__(self, kp_m_per_N: float, ki_m_per_N_s: float, period_s: float, limit_m: float,
                 S: np.ndarray | None = None, settings=None, T: np.ndarray | None = None):
        """``S``, ``T``: the rig's force-fight coordinates and reconfiguration map (:class:`RigContext`; kept,
        not copied: the rig computer changes them in place); None: two EMAs, F_1 − F_2."""
        S = np.array([[1.0, -1.0]]) if S is None else S
        T = np.eye(S.shape[0]) if T is None else T
        self.params = PI_PARAMETERS.pack(kp_m_per_N=kp_m_per_N, ki_m_per_N_s=ki_m_per_N_s, period_s=period_s,
                                         limit_m=limit_m)
        self.state = PI_STATE.zeros(S.shape[0])
        self.data = PiData(params=self.params, state=self.state, S=S, T=T, scratch=np.zeros(S.shape[0]))
        self.settings = settings
        self.design_metrics = None  # the design's metrics, when built from_settings (analyse reports them)

    @classmethod
    def from_settings(cls, ctx: RigContext, settings) -> "ForceFightPI":
        """The PI of the scenario's ``controllers.feedback`` on the rig (LQ design, or explicit gains); a loop
        unstable at the rig's latency is refused here, before the run (:mod:`.design_cache`: a design made
        before is read back without importing python-control)."""
        d = run_design(ctx.rig, settings)
        pi = cls(d["kp_m_per_N"], d["ki_m_per_N_s"], ctx.rig_period_s, settings.correction_limit_m, ctx.S, settings,
                 ctx.T)
        pi.design_metrics = d["metrics"]
        return pi

    def tick(self, reference_N: float, measured_N: float) -> float:
        """One step for two EMAs outside the loop: ΔF* and the measured ΔF [N] in, Δx* [m] out."""
        from rigsim.blocks.rig_computer import EMA_INPUTS, RIG_INPUTS  # numba, scipy: loaded only where needed

        inputs = RIG_INPUTS.zeros()
        inputs[0].force_fight_ref_N, inputs[0].compensation_on = reference_N, 1
        ema = EMA_INPUTS.zeros(2)
        ema[0].load_cell_force_N = measured_N
        u = np.zeros(1)
        pi_correct(self.data, inputs[0], ema, u, np.zeros(2))
        return float(u[0])

    def hold(self, u_m: np.ndarray) -> bool:
        """At zero error u = K_I·∫e: the integral that holds ``u_m`` (not beyond the correction limit)."""
        u_m = np.asarray(u_m, float)
        if u_m.shape != (self.state.shape[0],) or np.any(np.abs(u_m) > self.params[0].limit_m):
            return False
        self.state.integral_N_s[:] = u_m / self.params[0].ki_m_per_N_s
        self.state.correction_m[:] = u_m
        return True

    integral_N_s = property(lambda self: float(self.state[0].integral_N_s))
    correction_m = property(lambda self: float(self.state[0].correction_m))

    def analyse(self, result) -> tuple[dict, dict]:
        """The design figures and margins (:func:`validation.feedback_analysis`), and how hard the
        run used the correction limit: its largest |Δx*| as a fraction of the limit and the fraction of the
        log samples at the limit (coordinate 1)."""
        if isinstance(result.scenario.controllers.force_fight_reference, Chirp) or self.design_metrics is None:
            from rigsim.controllers.analysis.validation import feedback_analysis  # MuJoCo, numba, matplotlib, python-control, scipy: loaded only where needed

            metrics, data = feedback_analysis(result, self.settings)  # the measured response against the loop
        else:
            metrics, data = dict(self.design_metrics), {}
        u = np.abs(result.signals.get(f"{self.name}/correction_m", np.zeros(0)))
        limit = float(self.params[0].limit_m)
        if u.size:
            metrics["feedback_correction_max_of_limit"] = float(u.max() / limit)
            metrics["feedback_correction_at_limit_fraction"] = float(np.mean(u >= limit * (1.0 - 1e-9)))
        return metrics, data

    def figures(self, result, data, folder):
        out = [correction_figure(result, self.name, folder / "feedback.png")]
        if "H" in data:  # a chirp's measured response: only then the loop model (python-control, a slow import)
            from rigsim.controllers.analysis.validation import frequency_response_figure  # MuJoCo, numba, matplotlib, python-control, scipy: loaded only where needed

            out.append(frequency_response_figure(result, data, folder / "frequency_response.png"))
        return out
