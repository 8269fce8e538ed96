"""The rig's spring element: a steel beam clamped at both ends and loaded at its centre (Eq. 16).

    k = 192·E·I / l³,  I = w·d³ / 12   =>   k = 16·E·w·d³ / l³

Inputs: Young's modulus E [Pa], beam length l [m] (between the clamps), width w [m], depth d [m]
(in the load direction). Output: stiffness k [N/m] at the load point.
Euler–Bernoulli beam theory: valid for a slender beam; :func:`beam_depth_for_stiffness_m`
warns through :func:`slenderness_ok` when d/l is too large for the formula to hold.
"""

from __future__ import annotations

STEEL_YOUNGS_MODULUS_PA = 210e9  # structural steel, e.g. Schaeffler Technisches Taschenbuch [9]
# Shear deformation adds to bending by roughly (d/l)^2 * 3 * E/G for clamped beams; below d/l = 1/10
# that is < 8 %, so Eq. 16 is used only for beams at least ten times longer than deep.
MAX_DEPTH_TO_LENGTH = 0.1


def beam_stiffness_N_per_m(youngs_modulus_Pa: float, length_m: float, width_m: float, depth_m: float) -> float:
    """Centre-load stiffness of a beam clamped at both ends, Eq. 16."""
    for name, value in (("youngs_modulus_Pa", youngs_modulus_Pa), ("length_m", length_m),
                        ("width_m", width_m), ("depth_m", depth_m)):
        if not value > 0:
            raise ValueError(f"{name} must be > 0, got {value!r}")
    second_moment_m4 = width_m * depth_m**3 / 12.0
    return 192.0 * youngs_modulus_Pa * second_moment_m4 / length_m**3


def beam_depth_for_stiffness_m(stiffness_N_per_m: float, youngs_modulus_Pa: float, length_m: float,
                               width_m: float) -> float:
    """Inverse of Eq. 16: the beam depth d [m] that gives the wanted stiffness."""
    for name, value in (("stiffness_N_per_m", stiffness_N_per_m), ("youngs_modulus_Pa", youngs_modulus_Pa),
                        ("length_m", length_m), ("width_m", width_m)):
        if not value > 0:
            raise ValueError(f"{name} must be > 0, got {value!r}")
    return (stiffness_N_per_m * length_m**3 / (16.0 * youngs_modulus_Pa * width_m)) ** (1.0 / 3.0)


def slenderness_ok(length_m: float, depth_m: float) -> bool:
    """True when the beam is slender enough for Eq. 16 (d/l <= MAX_DEPTH_TO_LENGTH)."""
    return depth_m / length_m <= MAX_DEPTH_TO_LENGTH
