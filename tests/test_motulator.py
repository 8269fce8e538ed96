"""The PMSM against a peer: the open-source drive simulator motulator's ``SynchronousMachine``.

motulator models the machine by its stator flux linkage in rotor coordinates,
dψ/dt = u − R·i − j·P·ω·ψ, i = (ψ_d − ψ_f)/L_d + j·ψ_q/L_q, T = 3/2·P·Im(i·conj(ψ)) — written
independently of rigsim's complex-exponential step (rigsim.blocks.motor.pmsm_step). Here its right-hand side
is integrated by scipy (DOP853, rtol 1e-11) on rigsim's motor parameters with the same held inputs, and
compared at every physics step: locked rotor and spinning rotor voltage steps, a free rotor on its
inertia, and a current-controlled torque step under the ECU's d,q current loops at speed.
Tolerances: 1e-6 A where both are exact for held inputs; the free rotor 5e-4 of its no-load speed
(rigsim holds the speed at the step's mid-point, second order: 0.02 % for the q axis alone).
"""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

motulator_model = pytest.importorskip("motulator.drive.model")
from motulator.drive.utils import SynchronousMachinePars  # noqa: E402

from rigsim.blocks.cascade import CASCADE_PARAMETERS, CASCADE_STATE, cascade_parameters, current_tick  # noqa: E402
from rigsim.model.tuning import design_gains  # noqa: E402
from rigsim.blocks.motor import PmsmElectrical  # noqa: E402
from rigsim.model.params import load_rig  # noqa: E402

pytestmark = pytest.mark.blocks  # the block tier: kernels and models against closed forms, no simulation

RIG = load_rig()
MOT = RIG.ema.motor
DT = 1e-4


def _peer():
    par = SynchronousMachinePars(n_p=MOT.pole_pairs, R_s=MOT.resistance_ohm, L_d=MOT.inductance_q_H,
                                 L_q=MOT.inductance_q_H, psi_f=MOT.pm_flux_Wb)
    return motulator_model.SynchronousMachine(par)


def _peer_step(machine, u_dq: complex, w_rad_s: float, dt: float, with_inertia: bool = False):
    """Advance motulator's machine over dt with u (rotor coordinates) held and, without inertia, the speed
    held; with inertia the speed is a state, J dω/dt = T − b ω. Returns the speed at the end."""
    J, b = MOT.rotor_inertia_kg_m2, MOT.viscous_friction_N_m_s_per_rad

    def f(t, y):
        machine.state.psi_s, machine.state.exp_j_theta_m = y[0], y[1]
        w = y[2].real if with_inertia else w_rad_s
        machine.inp.u_ss = u_dq * y[1]  # motulator takes the voltage in stator coordinates
        machine.inp.w_M = w
        machine.set_outputs(t)
        d_psi, d_theta = machine.rhs()
        d_w = (machine.out.tau_M - b * w) / J if with_inertia else 0.0
        return [d_psi, d_theta, d_w, machine.out.tau_M]

    y0 = np.array([machine.state.psi_s, machine.state.exp_j_theta_m, complex(w_rad_s), 0j], complex)
    sol = solve_ivp(f, (0.0, dt), y0, method="DOP853", rtol=1e-11, atol=1e-13)
    machine.state.psi_s, machine.state.exp_j_theta_m = sol.y[0, -1], sol.y[1, -1]
    machine.set_outputs(0.0)
    machine.mean_torque_N_m = sol.y[3, -1].real / dt  # motulator's torque, averaged over the step
    return sol.y[2, -1].real


def current_loops_on_both(p, speed_rad_s: float, demand_A, ticks: int, current_integral_A_s: float = 0.0):
    """The ECU's d,q current loops (``current_tick`` with the cascade parameters ``p``) at a held speed, once on
    rigsim's PMSM and once on motulator's machine, both from zero current (the magnet's flux alone) and the
    q integral ``current_integral_A_s``; the q demand ``demand_A(k)`` at tick k. Yields, after each tick,
    (k, rigsim's PMSM, rigsim's cascade state, motulator's machine)."""
    st_rig, st_peer = CASCADE_STATE.zeros()[0], CASCADE_STATE.zeros()[0]
    st_rig.current_integral_A_s = st_peer.current_integral_A_s = current_integral_A_s
    rig_m = PmsmElectrical(MOT.resistance_ohm, MOT.inductance_q_H, MOT.torque_constant_V_s_per_rad, DT,
                           pole_pairs=MOT.pole_pairs, d_axis=True)
    peer = _peer()
    peer.state.psi_s = complex(MOT.pm_flux_Wb, 0.0)
    for k in range(ticks):
        ref = demand_A(k)
        current_tick(st_rig, p, ref, rig_m.current_q_A, rig_m.current_d_A)
        rig_m.step(st_rig.voltage_q_V, speed_rad_s, voltage_d_V=st_rig.voltage_d_V)
        i = peer.out.i_s if k else 0j
        current_tick(st_peer, p, ref, i.imag, i.real)
        _peer_step(peer, complex(st_peer.voltage_d_V, st_peer.voltage_q_V), speed_rad_s, DT)
        yield k, rig_m, st_rig, peer


@pytest.mark.parametrize("speed_rad_s", [0.0, 300.0])
def test_voltage_steps_locked_and_spinning_match_motulator(speed_rad_s):
    """v_q = 20 V and v_d = −15 V steps held over 60 physics steps at a held speed (locked: 0; spinning:
    300 rad/s, ω_e = 1200 rad/s, the cross-coupling ω_e·L = 1.8 Ω against R = 0.4 Ω): i_d, i_q alike."""
    rig_m = PmsmElectrical(MOT.resistance_ohm, MOT.inductance_q_H, MOT.torque_constant_V_s_per_rad, DT,
                           pole_pairs=MOT.pole_pairs, d_axis=True)
    peer = _peer()
    worst = worst_torque = 0.0
    for k in range(60):
        v_d, v_q = (-15.0, 20.0) if k >= 5 else (0.0, 0.0)
        torque = rig_m.step(v_q, speed_rad_s, voltage_d_V=v_d)
        _peer_step(peer, complex(v_d, v_q), speed_rad_s, DT)
        i = peer.out.i_s
        worst = max(worst, abs(rig_m.current_d_A - i.real), abs(rig_m.current_q_A - i.imag))
        worst_torque = max(worst_torque, abs(torque - peer.mean_torque_N_m))  # the step's mean torque
    assert worst < 1e-6  # A
    assert worst_torque < 1e-6  # N·m
    assert abs(rig_m.current_d_A) > 1.0 and abs(rig_m.current_q_A) > 1.0  # both axes carry current


def test_free_rotor_matches_motulator_with_the_inertia():
    """v_q = 10 V on the free rotor (J, viscous drag), 0.1 s: rigsim's PMSM with the rotor integrated as
    the rig loop does it (the mid-point speed; here semi-implicit Euler, MuJoCo's integrator on a lone
    hinge) against motulator's machine with J dω/dt = T − b ω integrated with it."""
    from rigsim.blocks.motor import back_emf_speed

    J, b = MOT.rotor_inertia_kg_m2, MOT.viscous_friction_N_m_s_per_rad
    rig_m = PmsmElectrical(MOT.resistance_ohm, MOT.inductance_q_H, MOT.torque_constant_V_s_per_rad, DT,
                           pole_pairs=MOT.pole_pairs, d_axis=True)
    peer = _peer()
    w = w_prev = w_peer = 0.0
    V, worst = 10.0, 0.0
    for _ in range(1000):
        torque = rig_m.step(V, back_emf_speed(w, w_prev))
        w_prev = w
        w = w + DT * (torque - b * w) / J
        w_peer = _peer_step(peer, complex(0.0, V), w_peer, DT, with_inertia=True)
        worst = max(worst, abs(w - w_peer))
    no_load = V / MOT.torque_constant_V_s_per_rad
    assert w_peer > 0.9 * no_load  # it ran up
    assert worst < 5e-4 * no_load


def test_current_controlled_torque_step_at_speed_matches_motulator():
    """The ECU's d,q current loops (rigsim.blocks.cascade.current_tick, I_d* = 0, voltage circle) stepping the
    q current to 20 A at 400 rad/s, once on rigsim's machine and once on motulator's: the same current
    samples, and the d-axis loop holding off the 1600 rad/s · L · i_q = 48 V cross-coupling."""
    g = design_gains(RIG)
    T = 1.0 / RIG.rates.ecu_rate_Hz
    assert T == DT
    p = CASCADE_PARAMETERS.pack(**cascade_parameters(gains=g, ecu_period_s=T, speed_max_rad_s=1e3, current_max_A=1e3,
                                                      voltage_max_V=MOT.voltage_max_V, d_axis=True))[0]
    w = 400.0
    # start both at the steady state of zero current at this speed (v_q = back-EMF)
    integral = w * MOT.torque_constant_V_s_per_rad / g.current_i_V_per_A_s
    worst, i_d_peak = 0.0, 0.0
    for k, rig_m, st_rig, peer in current_loops_on_both(p, w, lambda k: 20.0 if k >= 10 else 0.0, 200,
                                                         current_integral_A_s=integral):
        i = peer.out.i_s
        worst = max(worst, abs(rig_m.current_d_A - i.real), abs(rig_m.current_q_A - i.imag))
        i_d_peak = max(i_d_peak, abs(i.real))
    assert worst < 1e-6
    assert rig_m.current_q_A == pytest.approx(20.0, rel=1e-2)  # the torque step is made
    print(f"I_d end {rig_m.current_d_A:.4f} A, peak {i_d_peak:.4f} A")
    assert abs(rig_m.current_d_A) < 0.1 * i_d_peak  # I_d held near 0 against the coupling
    assert st_rig.voltage_d_V == pytest.approx(-MOT.pole_pairs * w * MOT.inductance_q_H * 20.0, rel=1e-2)
