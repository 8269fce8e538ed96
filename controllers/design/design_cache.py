"""The designs a run needs, kept on disk by their inputs.

A run with the PI feedback needs its gains, the design metrics (margins, predicted bandwidth, warnings)
and the refusal of a loop unstable at the rig's latency; a run with the GRNN feedforward needs its
error model (the Luenberger observer and the error transfer function's static gain, Eq. 15). Computing
either imports python-control, and with it scipy.signal and scipy.stats: seconds of imports, the
largest part of a short controlled run's fixed cost, where the designs themselves take
milliseconds (and are then cached in memory). So each outcome is written once as a small JSON record
and read back by later runs of the same design.

A record's name is its kind and a digest of everything the outcome depends on: the inputs the caller
names (the rig parameters and the settings, as validated JSON), every source file of rigsim and its
controllers (any change recomputes), and the numpy, scipy and python-control versions. A record that
cannot be read is recomputed; a folder that cannot be written leaves the run uncached. Floats are
written by their shortest round-trip representation, so a record reads back bit for bit. A chirp
run's analysis (its measured frequency response against the loop model) still computes the loop: it
needs the model itself, not figures of it.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
from functools import lru_cache
from pathlib import Path
from typing import Callable

from rigsim.base.files import atomic_write

_PACKAGES = ("numpy", "scipy", "control")


@lru_cache(maxsize=1)
def _sources_digest() -> str:
    from rigsim.base import jit  # numba, scipy: loaded only where needed

    controllers = Path(__file__).resolve().parents[1]
    h = hashlib.sha256(jit.sources_digest(f for pkg in (jit.PACKAGE_DIR, controllers)
                                          for f in sorted(pkg.rglob("*.py")) if "__pycache__" not in f.parts).encode())
    for name in _PACKAGES:
        try:
            h.update(f"{name}={importlib.metadata.version(name)}".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{name}=?".encode())
    return h.hexdigest()


def record_path(kind: str, inputs: tuple[str, ...]) -> Path | None:
    """Where the record of ``kind`` for ``inputs`` lives (None: no writable cache folder)."""
    from rigsim.engine.kernel_cache import cache_dir  # numba, scipy: loaded only where needed

    key = hashlib.sha256("\n".join((_sources_digest(), *inputs)).encode()).hexdigest()[:24]
    try:
        return cache_dir() / "designs" / f"{kind}-{key}.json"
    except RuntimeError:  # no writable cache folder
        return None


def record(kind: str, inputs: tuple[str, ...], compute: Callable[[], dict]) -> dict:
    """What ``compute()`` returns (a JSON-able dict) for ``inputs``, from its record on disk or computed
    now and recorded."""
    path = record_path(kind, inputs)
    rec = None
    if path is not None:
        try:
            rec = json.loads(path.read_text())  # NaN (a bandwidth not computed) round-trips as NaN
        except (OSError, ValueError):
            rec = None
    if rec is None:
        rec = compute()
        if path is not None:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                atomic_write(path, json.dumps(rec))  # sweep workers may write the same record at once
            except OSError:
                pass
    return rec


def feedback_path(rig, settings) -> Path | None:
    """Where the feedback design of ``settings`` on ``rig`` is recorded."""
    return record_path("feedback", _feedback_inputs(rig, settings))


def _feedback_inputs(rig, settings) -> tuple[str, str]:
    return rig.model_dump_json(), settings.model_dump_json()


def _compute(rig, settings) -> dict:
    from rigsim.controllers.design.feedback import run_outcome  # MuJoCo, numba, matplotlib, python-control, scipy: loaded only where needed
    from rigsim.controllers.design.lq_output import DesignError  # scipy: loaded only where needed

    try:
        d, _, metrics = run_outcome(rig, settings)
    except DesignError as exc:
        return {"error": str(exc)}
    return {"error": None, "kp_m_per_N": d.kp_m_per_N, "ki_m_per_N_s": d.ki_m_per_N_s, "metrics": metrics}


def run_design(rig, settings) -> dict:
    """``{kp_m_per_N, ki_m_per_N_s, metrics}`` of the scenario's feedback on ``rig``, from the record
    on disk or computed (and recorded); a :class:`~.lq_output.DesignError` when the design fails or the
    loop is refused (the same message as computed)."""
    rec = record("feedback", _feedback_inputs(rig, settings), lambda: _compute(rig, settings))
    if rec.get("error"):
        from rigsim.controllers.design.lq_output import DesignError  # scipy: loaded only where needed

        raise DesignError(rec["error"])
    return rec
