"""Names of the MJCF elements, in one place. Ids are resolved once at start-up (rigsim.model.mjcf)."""

from __future__ import annotations

EMAS = ("ema1", "ema2")  # the MJCF template's EMAs (the default rig)
LOADS = ("load1", "load2")


def emas(n: int) -> tuple[str, ...]:
    """The names of ``n`` EMAs: ema1 .. emaN."""
    return tuple(f"ema{i + 1}" for i in range(n))


def ema_number(name: str) -> int | None:
    """N of an EMA's name ``emaN`` (1-based), else None (``surface``, ``feedback``)."""
    return int(name[3:]) if name.startswith("ema") and name[3:].isdigit() else None

SURFACE_BODY = "surface"
SURFACE_HINGE = "surface_hinge"


def housing_body(ema: str) -> str:
    return f"{ema}_housing"


def rotor_body(ema: str) -> str:
    return f"{ema}_rotor"


def rod_body(ema: str) -> str:
    return f"{ema}_rod"


def housing_slide(ema: str) -> str:
    return f"{ema}_housing_slide"


def motor_joint(ema: str) -> str:
    return f"{ema}_motor"


def rod_slide(ema: str) -> str:
    return f"{ema}_rod_slide"


def structure_spring(ema: str) -> str:
    return f"{ema}_structure_spring"


def gearbox(ema: str) -> str:
    return f"{ema}_gearbox"


def surface_link(ema: str) -> str:
    return f"{ema}_surface_link"


def motor_actuator(ema: str) -> str:
    return f"{ema}_motor_torque"


def horn_pin(ema: str) -> str:
    return f"{ema}_horn_pin"


def rod_end(ema: str) -> str:
    return f"{ema}_rod_end"


def load_actuator(load: str) -> str:
    return f"{load}_cylinder"


def crank_pin(load: str) -> str:
    return f"{load}_crank_pin"


def cylinder_base(load: str) -> str:
    return f"{load}_cylinder_base"
