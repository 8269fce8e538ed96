"""The signal table: every logged signal once, with its unit, description and the block that writes it.

A signal's name is its path (``ema1/motor/current_q_A``): the key in :attr:`RunResult.signals`, the
MCAP topic (``/ema1/motor``) and field (``current_q_A``), the Rerun entity (``/series/ema1/motor/current_q_A``),
the npz and CSV column (:func:`channel_of`).
The compiled loop writes rows of two log records generated from this table — rig-wide signals
(:data:`RIG_LOG`) and per-EMA signals (:data:`EMA_LOG`, one row per EMA) — so adding a signal is a line
here and the line of the kernel that computes it. Controllers bring their own signals
(:class:`rigsim.simulation.controller.Controller.signals`), the ground truth adds ``truth/*`` after the run.
"""

from __future__ import annotations

from dataclasses import dataclass

from rigsim.model.names import emas
from rigsim.base.records import Record


@dataclass(frozen=True)
class Signal:
    name: str         # path; for per-EMA signals without the ``emaN/`` prefix
    unit: str
    description: str
    block: str        # the block that writes it
    rate_Hz: float | None = None  # a series on its own time base (None: a log-rate signal)

    @property
    def field(self) -> str:
        """The compiled loop's log-record field: the path with '/' -> '_' (the MCAP field is the last part)."""
        return self.name.replace("/", "_")


RIG_SIGNALS = (
    Signal("time_s", "s", "simulated time of the sample", "rig loop"),
    Signal("surface/deflection_rad", "rad", "aileron deflection δ", "MuJoCo"),
    Signal("surface/hinge_moment_ref_N_m", "N·m", "hinge moment T_h demanded of the load control", "rig computer"),
    Signal("surface/hinge_moment_N_m", "N·m", "hinge moment the load cylinders apply, Σ F_j·a_j", "load control"),
    Signal("force_fight/true_N", "N", "true force fight in the load paths, F_1 minus the mean of the others "
           "(F_1 - F_2 for two EMAs)", "MuJoCo"),
    Signal("force_fight/measured_N", "N", "the same from the load cells as the rig computer sees them", "sensors"),
    Signal("force_fight/reference_N", "N", "ΔF* demanded of the force-fight controller", "rig computer"),
)
EMA_SIGNALS = (
    Signal("position_ref_m", "m", "position reference x*_rod with the force-fight correction", "rig computer"),
    Signal("rod/position_m", "m", "rod position x_rod relative to the housing", "MuJoCo"),
    Signal("lvdt/position_m", "m", "LVDT reading (offset, gain error, noise, resolution): the rig computer's "
           "sample of the rig tick, held", "sensors"),
    Signal("position_meas_m", "m", "position the EMA's loop measures (LVDT, or r × resolver angle)", "sensors"),
    Signal("housing/position_m", "m", "housing displacement x_h in its structure attachment", "MuJoCo"),
    Signal("motor/angle_rad", "rad", "rotor angle φ", "MuJoCo"),
    Signal("motor/speed_rad_s", "rad/s", "rotor speed φ' at the sample's time (after the physics step)", "MuJoCo"),
    Signal("motor/speed_demand_rad_s", "rad/s", "speed demand of the position loop", "cascade"),
    Signal("motor/current_q_A", "A", "q-axis current I_q", "motor"),
    Signal("motor/current_demand_A", "A", "current demand of the speed loop", "cascade"),
    Signal("motor/voltage_q_V", "V", "q-axis voltage V_q of the current loop", "cascade"),
    Signal("motor/current_d_A", "A", "d-axis current I_d (0 without rig.ema.motor.d_axis)", "motor"),
    Signal("motor/current_d_demand_A", "A", "d-axis current demand I_d* (0 without rig.cascade.field_weakening)",
           "cascade"),
    Signal("motor/voltage_d_V", "V", "d-axis voltage V_d of the current loop", "cascade"),
    Signal("motor/torque_N_m", "N·m", "electromagnetic torque, mean over the physics step", "motor"),
    Signal("force_N", "N", "force in the surface link (compression +)", "drivetrain"),
    Signal("load_cell/force_N", "N", "load-cell reading as the rig computer sees it (through the bus latency), "
           "held over the rig tick", "sensors"),
    Signal("load_cell/sampled_N", "N", "load-cell reading when sampled, before the bus latency", "sensors"),
)
TRUTH_SIGNALS = (
    Signal("truth/mismatch_m", "m", "injected static position mismatch between the actuator outputs", "truth"),
    Signal("truth/static_force_fight_N", "N", "the static force fight that mismatch causes (Eq. 10)", "truth"),
    Signal("truth/fault/static_force_fight_N", "N", "the static force fight the LVDT faults' offsets alone make, "
           "uncompensated (Eq. 10)", "truth"),
    Signal("truth/fault/compensated_force_fight_N", "N", "the force fight the load-cell faults alone make under an "
           "integrating force-fight feedback", "truth"),
)

# the rig's health, logged when a scenario injects faults or runs monitors (rigsim.model.faults)
HEALTH_RIG_SIGNALS = (
    Signal("monitor/force_fight_N", "N", "the force-fight monitor's residual, max over the coordinates of |z_j|",
           "monitors"),
    Signal("monitor/compensation_on", "-", "1 while the force-fight compensation is applied, 0 once stopped",
           "monitors"),
    Signal("monitor/corrections_held", "-", "1 while a load-cell monitor confirms: the corrections hold", "monitors"),
)
HEALTH_EMA_SIGNALS = (
    Signal("fault/active", "-", "number of injected faults active on this EMA (the ground truth)", "truth"),
    Signal("motor/mode", "-", "0: driven by its ECU, 1: windings open, 2: windings shorted", "faults"),
    Signal("monitor/passivated", "-", "1 once the rig computer has passivated this EMA", "monitors"),
    Signal("monitor/tracking_residual_m", "m", "measured position against the position-loop model", "monitors"),
    Signal("monitor/lvdt_residual_m", "m", "LVDT against the rod position the resolver implies, from its start",
           "monitors"),
    Signal("monitor/load_cell_residual_N", "N", "load cell against the force the motor current implies, low-passed",
           "monitors"),
    Signal("monitor/load_cell_raw_residual_N", "N", "load cell against the force the motor current implies, "
           "unfiltered (the gross level)", "monitors"),
)

RIG_LOG = Record("rig log row", {s.field: f"{s.description} [{s.unit}]" for s in RIG_SIGNALS})
EMA_LOG = Record("EMA log row", {s.field: f"{s.description} [{s.unit}]" for s in EMA_SIGNALS})
HEALTH_RIG_LOG = Record("rig health log row", {s.field: f"{s.description} [{s.unit}]" for s in HEALTH_RIG_SIGNALS})
HEALTH_EMA_LOG = Record("EMA health log row", {s.field: f"{s.description} [{s.unit}]" for s in HEALTH_EMA_SIGNALS})


def channel_of(name: str) -> tuple[str, str]:
    """MCAP topic and field of a signal or series: the name up to its last ``/``, and the rest
    (``ema1/rod/position_m`` -> ``('/ema1/rod', 'position_m')``; ``grnn/weights_m`` -> ``('/grnn',
    'weights_m')``): topic + ``/`` + field is the signal's one name."""
    topic, _, field = name.rpartition("/")
    return "/" + topic, field


def signal_of(topic: str, field: str) -> str:
    """The inverse of :func:`channel_of`."""
    return f"{topic.strip('/')}/{field}" if topic.strip("/") else field


def loop_signal_names(n_ema: int, health: bool = False) -> tuple[str, ...]:
    """The names of the loop's signals, in log order: rig-wide, then each EMA's; with ``health``, the
    rig's health signals after them (rig-wide, then each EMA's)."""
    out = (tuple(s.name for s in RIG_SIGNALS)
           + tuple(f"{e}/{s.name}" for e in emas(n_ema) for s in EMA_SIGNALS))
    if health:
        out += (tuple(s.name for s in HEALTH_RIG_SIGNALS)
                + tuple(f"{e}/{s.name}" for e in emas(n_ema) for s in HEALTH_EMA_SIGNALS))
    return out
