"""The faults a scenario injects into an EMA while it runs, and the rig computer's monitors that look for them.

A fault is an event: an EMA, an onset time (applied at the first rig tick at or after it, 0.5 ms at
2 kHz) and, for a sensor fault, a size and how it grows. Its model sits in the block it belongs to
(:mod:`rigsim.blocks.faults`); the simulator knows each fault's true onset and size, so detection is
measured against ground truth (:mod:`rigsim.simulation.fault_metrics`).

- ``jam``: the ball screw seizes. The motor shaft, and the screw with it, stops turning (a dry-friction
  level far beyond any torque the motor or the load can put on it, held by MuJoCo's no-slip solver);
  the rod stays tied to the housing through the gearbox and screw stiffness k_GB.
- ``disconnect``: the rod end breaks: the surface link carries nothing (its stiffness and damping 0).
- ``ecu_loss``: the EMA's electronics stop driving the motor. ``windings = "open"``: no current, the
  motor turns freely; ``"short"``: the windings short-circuited (v_d = v_q = 0), the motor brakes with
  its back-EMF current (the damping mode of a standby actuator).
- ``motor``: the PMSM's magnets lose flux (``flux_scale`` on ψ_PM, hence k_t and the back-EMF) or an
  inter-turn short changes its windings (``resistance_scale``, ``inductance_scale``), from the onset.
- ``lvdt``: the LVDT's reading gets a ``bias`` (a step of ``size_m``), a ``drift`` (``rate_m_per_s``
  from the onset, up to ``size_m`` when that is not 0), sticks (``stuck``: it keeps its last value) or
  gets a noise burst (``noise``: white noise of standard deviation ``size_m``, drawn from the run's seed).
- ``load_cell``: the load cell's sample gets a ``bias`` (``size_N``), a ``gain`` (times ``gain``), reads
  ``zero`` or sticks (``stuck``).

- ``resolver``: the resolver's signal is lost: its angle freezes and its speed reads 0; the ECU commutates
  on the frozen angle (a frame error P·(φ − φ_0) between the voltages it applies and the rotor's d, q
  axes) and its speed loop sees a motor at rest.
- ``wear``: the rod end's bearing wears: the surface attachment's clearance grows by ``rate_m_per_s``
  from the onset, up to ``size_m`` more (the dead band of the link widens symmetrically, every rig tick).

A sensor fault lasts ``duration_s`` (0: to the end) and may be intermittent (on for ``on_s`` of every
``period_s``). Any fault may wait for a trigger after its onset: the surface deflection
(``trigger_deflection_rad``) or the demanded hinge moment (``trigger_hinge_moment_N_m``) reaching a value.

The monitors (:class:`Monitors`, ``[monitors]``) run in the rig computer every rig tick on what it
measures; a confirmed alarm latches, and its action reconfigures the rig (:mod:`rigsim.blocks.monitors`).
"""

from __future__ import annotations

from typing import Annotated, Literal, Union

from pydantic import Field, NonNegativeFloat, PositiveFloat, PositiveInt, model_validator

from rigsim.base.schema import Strict, UserObject


class _Fault(Strict):
    ema: PositiveInt = Field(le=4, description="the faulty EMA, 1 .. rig.ema_count")
    onset_s: NonNegativeFloat = Field(description="when the fault appears [s] (with a trigger: from when it may)")
    trigger_deflection_rad: float | None = Field(None, ge=-1.0, le=1.0, description=(
        "applies at the first rig tick at or after onset_s at which the surface deflection δ has reached "
        "this value: δ >= it for a value >= 0, δ <= it for a negative one (None: at onset_s)"))
    trigger_hinge_moment_N_m: float | None = Field(None, ge=-1.0e6, le=1.0e6, description=(
        "applies at the first rig tick at or after onset_s at which the hinge moment demanded of the load "
        "control has reached this value (as trigger_deflection_rad; None: at onset_s)"))

    @model_validator(mode="after")
    def _one_trigger(self):
        if self.trigger_deflection_rad is not None and self.trigger_hinge_moment_N_m is not None:
            raise ValueError("one trigger per fault: trigger_deflection_rad or trigger_hinge_moment_N_m")
        return self


class _SensorFault(_Fault):
    """A sensor fault's course in time: from its onset for ``duration_s`` (0: to the end), on for
    ``on_s`` of every ``period_s`` when ``period_s`` is not 0 (an intermittent fault: a loose connector)."""

    duration_s: NonNegativeFloat = Field(0.0, description="how long it lasts [s] (0: to the end of the run)")
    period_s: NonNegativeFloat = Field(0.0, description="intermittent: its period [s] (0: always on)")
    on_s: NonNegativeFloat = Field(0.0, description="intermittent: how long it is on in each period [s]")

    @model_validator(mode="after")
    def _intermittent(self):
        if self.period_s > 0.0 and not 0.0 < self.on_s < self.period_s:
            raise ValueError("an intermittent fault is on for on_s of each period_s: 0 < on_s < period_s")
        if self.period_s == 0.0 and self.on_s != 0.0:
            raise ValueError("on_s needs period_s (an intermittent fault)")
        return self


class Jam(_Fault):
    """The ball screw seizes: the motor shaft stops, the rod is held through k_GB."""

    kind: Literal["jam"]


class Disconnect(_Fault):
    """The rod end breaks: the surface link carries nothing."""

    kind: Literal["disconnect"]


class EcuLoss(_Fault):
    """Its ECU stops driving the motor: windings open (free) or short-circuited through the damping resistor (a damper)."""

    kind: Literal["ecu_loss"]
    windings: Literal["open", "short"] = "short"


class MotorFault(_Fault):
    """The PMSM changes at the onset: flux lost (demagnetisation), windings shorted between turns."""

    kind: Literal["motor"]
    flux_scale: float = Field(1.0, gt=0.0, le=1.0, description="ψ_PM (k_t, back-EMF) times this")
    resistance_scale: float = Field(1.0, gt=0.0, le=2.0, description="R times this (an inter-turn short: below 1)")
    inductance_scale: float = Field(1.0, gt=0.0, le=2.0, description="L times this (an inter-turn short: below 1)")

    @model_validator(mode="after")
    def _sized(self) -> "MotorFault":
        if (self.flux_scale, self.resistance_scale, self.inductance_scale) == (1.0, 1.0, 1.0):
            raise ValueError("a motor fault changes flux_scale, resistance_scale or inductance_scale")
        return self


class LvdtFault(_SensorFault):
    """The LVDT's reading: a bias step, a drift (rate, up to a size), stuck at its last value, or a noise
    burst (white noise of standard deviation ``size_m`` on every rig tick's reading, for ``duration_s``)."""

    kind: Literal["lvdt"]
    mode: Literal["bias", "drift", "stuck", "noise"]
    size_m: float = Field(0.0, ge=-0.05, le=0.05, description=(
        "bias: the step; drift: where it stops (0: never); noise: the standard deviation"))
    rate_m_per_s: float = Field(0.0, ge=-0.01, le=0.01, description="drift: how fast it grows [m/s]")

    @model_validator(mode="after")
    def _sized(self) -> "LvdtFault":
        if self.mode == "bias" and self.size_m == 0.0:
            raise ValueError("a bias needs size_m (not 0)")
        if self.mode == "drift" and self.rate_m_per_s == 0.0:
            raise ValueError("a drift needs rate_m_per_s (not 0)")
        if self.mode == "drift" and self.size_m * self.rate_m_per_s < 0.0:
            raise ValueError("a drift's size_m (where it stops) has the sign of its rate_m_per_s")
        if self.mode == "noise" and self.size_m <= 0.0:
            raise ValueError("a noise burst needs size_m, its standard deviation (above 0)")
        if self.mode == "noise" and self.duration_s == 0.0:
            raise ValueError("a noise burst needs duration_s (above 0)")
        if self.mode == "stuck" and self.size_m != 0.0:
            raise ValueError("size_m does not apply to a stuck LVDT")
        if self.mode != "drift" and self.rate_m_per_s != 0.0:
            raise ValueError(f"rate_m_per_s applies to a drift, not to a {self.mode}")
        return self


class LoadCellFault(_SensorFault):
    """The load cell's sample: a bias, a gain, zero (a broken bridge or cable: it reads 0), or stuck at
    its last value."""

    kind: Literal["load_cell"]
    mode: Literal["bias", "gain", "zero", "stuck"]
    size_N: float = Field(0.0, ge=-1.0e6, le=1.0e6, description="bias: added to the reading [N]")
    gain: float = Field(1.0, ge=-10.0, le=10.0, description="gain: the reading multiplied by it (0: reads zero)")

    @model_validator(mode="after")
    def _sized(self) -> "LoadCellFault":
        if self.mode == "bias" and self.size_N == 0.0:
            raise ValueError("a bias needs size_N (not 0)")
        if self.mode == "gain" and self.gain == 1.0:
            raise ValueError("a gain fault needs gain (not 1)")
        if self.mode != "bias" and self.size_N != 0.0:
            raise ValueError(f"size_N applies to a bias, not to a load cell {self.mode}")
        if self.mode != "gain" and self.gain != 1.0:
            raise ValueError(f"gain applies to a gain fault, not to a load cell {self.mode}")
        return self


class ResolverLoss(_Fault):
    """The resolver's signal is lost: its angle freezes at the onset's and its speed reads 0. The ECU
    goes on commutating on the frozen angle (its voltages act, and it reads the currents, in a frame
    P·(φ − φ_0) off the rotor's) and its speed loop sees a motor at rest; the rig computer reads the
    frozen angle and the zero speed too."""

    kind: Literal["resolver"]


class Wear(_Fault):
    """The rod end's bearing wears: the surface attachment's clearance (its dead band's full width) grows
    by ``rate_m_per_s`` from the onset, up to ``size_m`` beyond the clearance the rig is built with."""

    kind: Literal["wear"]
    rate_m_per_s: PositiveFloat = Field(le=1e-3, description="how fast the clearance grows [m/s]")
    size_m: PositiveFloat = Field(le=5e-3, description="the clearance it adds at most [m]")


Fault = Annotated[Union[Jam, Disconnect, EcuLoss, MotorFault, LvdtFault, LoadCellFault, ResolverLoss, Wear],
                  Field(discriminator="kind")]
FAULT_KINDS = ("jam", "disconnect", "ecu_loss", "motor", "lvdt", "load_cell", "resolver", "wear")


class ForceFightMonitor(Strict):
    """|z_j| (the measured force fight of each force-fight coordinate) above ``threshold_N`` for
    ``confirmation_s``. Its action stops the force-fight compensation: a force fight the compensation
    cannot null is a fault it must not chase (with two EMAs it cannot say which EMA is faulty)."""

    enabled: bool = True
    threshold_N: PositiveFloat = Field(8000.0, description=(
        "about a fifth of the stall force: above the force fight of the shipped scenarios' healthy runs, "
        "uncompensated imperfections included (tests/test_faults.py)"))
    confirmation_s: NonNegativeFloat = Field(0.02, le=10.0)


class TrackingMonitor(Strict):
    """|x_meas − x_model| above ``threshold_m`` for ``confirmation_s``, per EMA: the measured position against
    a first-order model of the closed position loop (pole K_PP·r, the P position loop's) driven by the
    same command. Its action passivates the EMA."""

    enabled: bool = True
    threshold_m: PositiveFloat = Field(5.0e-4, description=(
        "half a millimetre: the loop's lag against the first-order model stays far below it on the shipped "
        "scenarios' healthy runs (tests/test_faults.py)"))
    confirmation_s: NonNegativeFloat = Field(0.02, le=10.0)


class LvdtResolverMonitor(Strict):
    """|d − d_0| above ``threshold_m`` for ``confirmation_s``, per EMA: d = x_LVDT − (r·φ − F_lc/k_GB), the
    LVDT against the rod position the resolver and the gearbox's compliance imply (d_0: at the run's
    first tick, the calibration). Its action passivates the EMA."""

    enabled: bool = True
    threshold_m: PositiveFloat = Field(2.0e-4, description=(
        "0.2 mm: above what the imperfections (gain errors, the compliance the load cells' errors leave) "
        "give on the shipped scenarios' healthy runs (tests/test_faults.py)"))
    confirmation_s: NonNegativeFloat = Field(0.02, le=10.0)


class LoadCellMonitor(Strict):
    """|r| above ``threshold_N`` + ``relative`` × |F_lc| for ``confirmation_s``, per EMA: r the load cell
    against the force the motor's torque 1.5·k_t·I_q implies at the rod through the nominal drivetrain
    model (the rotor's inertia J·ω̇ out, the gear and screw friction inverted: Coulomb drag and the
    driving and back-driving efficiencies), through a first-order low-pass of ``filter_s``. What the
    model leaves is the stiction band at the reversals and the EMAs' own spread of friction and k_t: the
    relative part covers the spread. A gross level catches a large wrong reading at once: the
    unfiltered residual above ``gross_threshold_N`` + ``relative`` × |F_lc| for ``gross_confirmation_s``
    (the force-fight feedback turns a wrong reading into a real force fight of its size within its own
    bandwidth, tens of milliseconds, faster than the filtered level confirms). Its action stops the
    force-fight compensation: a controller must not chase a wrong reading."""

    enabled: bool = True
    threshold_N: PositiveFloat = Field(1500.0, description=(
        "above the low-passed residual of the shipped scenarios' healthy runs with the relative part, the "
        "chirp's fast force-fight reference included (tests/test_faults.py runs them with the monitors on)"))
    relative: NonNegativeFloat = Field(0.1, le=2.0, description="the share of |F_lc| added to the threshold")
    filter_s: PositiveFloat = Field(0.02, le=5.0, description="time constant of the residual's low-pass [s]")
    confirmation_s: NonNegativeFloat = Field(0.01, le=10.0)
    gross_threshold_N: PositiveFloat = Field(3000.0, description=(
        "the unfiltered level's threshold with the relative part: the shipped scenarios' healthy runs stay "
        "below 1.8 kN of it unfiltered (tests/test_faults.py)"))
    gross_confirmation_s: NonNegativeFloat = Field(0.002, le=10.0, description=(
        "the unfiltered level's confirmation time [s]: a few rig ticks, against a single noisy sample"))

    hold_while_confirming: bool = Field(True, description=(
        "while either level is above its threshold and not yet confirmed, the rig computer holds the "
        "corrections at their last value and tells the controllers the compensation is off: the "
        "references do not move on a suspect reading"))

    @model_validator(mode="after")
    def _gross_above(self) -> "LoadCellMonitor":
        if self.gross_threshold_N < self.threshold_N:
            raise ValueError("gross_threshold_N is the level for large residuals: not below threshold_N")
        return self


class CustomMonitor(UserObject):
    """A user's monitor: ``object`` names an importable ``module:object`` factory, called with the rig
    context and ``settings``, that returns a controller which corrects nothing and writes its requests
    (passivate an EMA, stop the compensation) into ``context.requests`` (:mod:`rigsim.blocks.monitors`)."""


class Monitors(Strict):
    """``[monitors]``: the rig computer's monitors and what a confirmed alarm does. ``enabled = false``
    (the default): none run, and nothing of the run changes."""

    enabled: bool = False
    force_fight: ForceFightMonitor = ForceFightMonitor()
    tracking: TrackingMonitor = TrackingMonitor()
    lvdt_resolver: LvdtResolverMonitor = LvdtResolverMonitor()
    load_cell: LoadCellMonitor = LoadCellMonitor()
    custom: list[CustomMonitor] = Field(default_factory=list, description=(
        "user monitors, run with the controllers every rig tick; the rig computer acts on their requests "
        "at its next tick"))
    passivation: Literal["damping", "free"] = Field("damping", description=(
        "a passivated EMA's motor: windings short-circuited (a damper) or open (free)"))
    reduced_set_compensation: bool = Field(True, description=(
        "on a rig of three or four EMAs, once one is passivated the others go on in active/active mode with "
        "the force-fight compensation of their set (false: the compensation stops, as with two)"))
    compensation_fade_s: NonNegativeFloat = Field(0.1, le=10.0, description=(
        "once the compensation stops, its last correction fades out with this time constant [s] (0: at once): "
        "a tenth of a second, twice the position loop's time constant at 5 Hz, so the healthy EMAs' "
        "references move without a step"))

    @model_validator(mode="after")
    def _custom_needs_enabled(self) -> "Monitors":
        if self.custom and not self.enabled:
            raise ValueError("user monitors (monitors.custom) run only with monitors.enabled = true")
        return self
