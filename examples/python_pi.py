"""The shipped force-fight PI written as a user's plain Python controller (``rigsim.simulation.controller``).

The same law as :mod:`rigsim.controllers.runtime.force_fight_pi` (e = ΔF* − z in each force-fight coordinate,
u = K_P·e + K_I·∫e, clamped at ±limit with conditional integration), with the gains of the same LQ
design, in a few lines of Python that the rig loop calls every rig tick. A test shows it gives the
built-in PI's samples bit for bit; ``bench/step_cost.py`` prints what the hand-over to Python costs.

Use it from a scenario (``rigsim examples copy python_pi DEST``, then ``rigsim run ... --controller-path DEST``)::

    [[controllers.custom]]
    object = "python_pi:factory"
    settings = { correction_limit_m = 5e-4 }   # optional; the design weights come from [controllers.feedback]
"""

from __future__ import annotations

from rigsim.simulation.controller import PythonController, RigContext
from rigsim.engine.signals import Signal


class PythonPI(PythonController):
    name = "python_pi"
    integrating = True  # at the equilibrium start it holds the static mismatch's correction (hold below)
    signals = (Signal("correction_m", "m", "Δx* of the Python PI (coordinate 1)", "python_pi"),
               Signal("integral_N_s", "N·s", "∫(ΔF* − ΔF) of the Python PI (coordinate 1)", "python_pi"))

    def __init__(self, kp_m_per_N: float, ki_m_per_N_s: float, period_s: float, limit_m: float, S):
        self.kp, self.ki, self.period, self.limit = kp_m_per_N, ki_m_per_N_s, period_s, limit_m
        self.S = [list(map(float, row)) for row in S]
        self.integral = [0.0] * len(self.S)
        self.correction = [0.0] * len(self.S)

    def correct(self, inputs, ema_inputs, u, c) -> None:
        for j, row in enumerate(self.S):
            z = 0.0
            for i, s in enumerate(row):
                z += s * float(ema_inputs[i].load_cell_force_N)
            e = (float(inputs.force_fight_ref_N) if j == 0 else 0.0) - z
            out = self.kp * e + self.ki * self.integral[j]
            if out > self.limit:  # clamping anti-windup: hold the integral while saturated further out
                out = self.limit
                if e < 0.0:
                    self.integral[j] += e * self.period
            elif out < -self.limit:
                out = -self.limit
                if e > 0.0:
                    self.integral[j] += e * self.period
            else:
                self.integral[j] += e * self.period
            self.correction[j] = out
            u[j] += out

    def hold(self, u_m) -> bool:
        """At zero error u = K_I·∫e: start with the integral that holds ``u_m`` (within the limit)."""
        if any(abs(float(v)) > self.limit for v in u_m):
            return False
        self.integral = [float(v) / self.ki for v in u_m]
        self.correction = [float(v) for v in u_m]
        return True

    def log(self, row) -> None:
        row.correction_m = self.correction[0]
        row.integral_N_s = self.integral[0]


def factory(ctx: RigContext, settings: dict) -> PythonPI:
    """The PI of the scenario's feedback design (``[controllers.feedback]`` weights) on the rig."""
    from rigsim.controllers.design.feedback import design

    fb = ctx.scenario.controllers.feedback
    d = design(ctx.rig, fb)
    return PythonPI(d.kp_m_per_N, d.ki_m_per_N_s, ctx.rig_period_s,
                    float(settings.get("correction_limit_m", fb.correction_limit_m)), ctx.S)
