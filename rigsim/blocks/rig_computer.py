"""The rig computer: what the force-fight controllers see each rig tick, and how their corrections reach the EMAs.

Every rig tick (``rig.rates.rig_rate_Hz``) the rig computer samples the sensors (:mod:`rigsim.blocks.sensors`)
into two records the controllers read, :data:`RIG_INPUTS` (time, tick, the references) and
:data:`EMA_INPUTS` (one row per EMA: LVDT, the position its loop measures, its load cell through the
bus latency, motor speed and current), runs the controllers, and commands each EMA

    x*_i = x*_ref,i + Σ_j D_ij·u_j + c_i

where u are corrections in the **force-fight coordinates** and c per-EMA corrections (both summed over
the controllers, and the stepping API's external correction in c).

Force-fight coordinates of N EMAs (:func:`force_fight_coordinates`): z_j = F_j − mean of the other
EMAs' forces, j = 1 … N−1, i.e. z = S·F with S_j = N/(N−1)·(e_j − 1/N); for N = 2, z = F_1 − F_2, the
paper's ΔF. D is the right inverse with zero column sums (D_j = (N−1)/N·(e_j − e_N), the least-norm
one), so a correction u changes z by G·u and leaves Σ x* — hence the surface — alone. For identical
EMAs with the surface held, z_j = G(s)·u_j for every j with the same 9-state G of Eq. 9: the loops
decouple and a design for N = 2 holds for any N. ``split_ema1`` (N = 2 only) shares ΔF's correction
unevenly, D = [s, −(1 − s)].
"""

from __future__ import annotations

import numpy as np

from rigsim.base.jit import kernel
from rigsim.base.records import Record

RIG_INPUTS = Record("rig computer inputs", {
    "tick": "rig tick number k (t = k·T_rig)",
    "time_s": "time of the tick",
    "force_fight_ref_N": "ΔF*: the force fight demanded in coordinate 1 (F_1 - F_2 for two EMAs)",
    "hinge_moment_ref_N_m": "T_h demanded of the load control",
    "compensation_on": "1 while the force-fight compensation is applied; 0 once the monitors stopped it",
    "reconfigured": "1 at the first tick of a reduced set's coordinates (S, D and the map T just changed)",
    "force_fight_alarm": "1 while the force-fight monitor's alarm holds (a reconfiguration re-arms it)",
}, integers=("tick", "compensation_on", "reconfigured", "force_fight_alarm"))
EMA_INPUTS = Record("EMA inputs of the rig computer", {
    "position_ref_m": "x*_ref: the EMA's position reference before any correction",
    "lvdt_position_m": "LVDT reading",
    "position_meas_m": "the position the EMA's loop measures (LVDT, or r x resolver angle)",
    "load_cell_force_N": "load cell at the actuator output as the rig computer sees it (through the bus latency)",
    "motor_speed_rad_s": "resolver speed",
    "motor_current_q_A": "motor q-axis current",
    "passivated": "1 once the rig computer has passivated this EMA (rigsim.blocks.monitors)",
    "motor_mode": "how its motor is driven: 0 by its ECU, 1 windings open, 2 shorted (rigsim.blocks.faults)",
    "alarms": "its monitors' latched alarms: 1 tracking, 2 LVDT/resolver, 4 load cell (rigsim.blocks.monitors)",
}, integers=("passivated", "motor_mode", "alarms"))


@kernel
def measured_coordinate_N(S, j, ema_inputs):
    """z_j = Σ_i S_ji·F_i [N]: force-fight coordinate j from the load cells the rig computer sees."""
    z = 0.0
    for i in range(S.shape[1]):
        z += S[j, i] * ema_inputs[i].load_cell_force_N
    return z


def force_fight_coordinates(n_ema: int, split_ema1: float = 0.5,
                            driven: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(S, D): S (N−1 × N) maps the EMA forces to the force-fight coordinates, D (N × N−1) maps
    corrections in those coordinates to the EMAs (S·D = I; see the module docstring). Exact for N = 2.
    ``driven`` (N booleans): the coordinates of that set only, M − 1 of them first, the other rows of S
    and columns of D zero (fewer than two driven: all zero)."""
    n = n_ema
    if n < 2:
        return np.zeros((0, n)), np.zeros((n, 0))
    S = np.zeros((n - 1, n))
    D = np.zeros((n, n - 1))
    members = list(range(n)) if driven is None else [i for i in range(n) if driven[i]]
    m = len(members)
    if m < 2:
        return S, D
    for j in range(m - 1):
        S[j, members] = -1.0 / (m - 1)
        S[j, members[j]] = 1.0
        D[members[j], j] = (m - 1) / m
        D[members[-1], j] = -(m - 1) / m
    if n == 2:
        D[:, 0] = [split_ema1, -(1.0 - split_ema1)]
    return S, D


def reduced_coordinates(n_ema: int, split_ema1: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(S_sets, D_sets): (S, D) of :func:`force_fight_coordinates` for every set of driven EMAs, indexed
    by the bit mask of the passivated ones (bit i: EMA i + 1; 2^N of them, 16 at most)."""
    n = max(n_ema, 1)
    S_sets, D_sets = np.zeros((2 ** n, n - 1, n)), np.zeros((2 ** n, n, n - 1))
    for mask in range(2 ** n):
        S_sets[mask], D_sets[mask] = force_fight_coordinates(
            n, split_ema1, driven=np.array([not (mask >> i) & 1 for i in range(n)]))
    return S_sets, D_sets


@kernel
def reconfigure(mask, S, D, S_sets, D_sets, T, compose):
    """Switch to the coordinates of the set without the EMAs in ``mask`` (bit i: EMA i + 1 passivated):
    T = S_new·D_old, then S, D = the set's (in place: the controllers hold the same arrays). ``compose``:
    a switch earlier in the same tick, T = S_new·D_old·T (the controllers map once: S_new·D_mid·S_mid·D_0
    = S_new·D_0, the new set being within the middle one)."""
    n_c, n = S.shape
    M = np.zeros((n_c, n_c))
    for a in range(n_c):
        for b in range(n_c):
            for i in range(n):
                M[a, b] += S_sets[mask, a, i] * D[i, b]
    if compose:
        MT = np.zeros((n_c, n_c))
        for a in range(n_c):
            for b in range(n_c):
                for c in range(n_c):
                    MT[a, b] += M[a, c] * T[c, b]
        M = MT
    for a in range(n_c):
        for b in range(n_c):
            T[a, b] = M[a, b]
    for a in range(n_c):
        for i in range(n):
            S[a, i] = S_sets[mask, a, i]
            D[i, a] = D_sets[mask, i, a]


@kernel
def map_coordinates(T, values, scratch):
    """values ← T·values in place (one value per force-fight coordinate; ``values`` may be a strided
    view, ``scratch`` a work array of its length)."""
    n = values.shape[0]
    for a in range(n):
        acc = 0.0
        for b in range(n):
            acc += T[a, b] * values[b]
        scratch[a] = acc
    for a in range(n):
        values[a] = scratch[a]
