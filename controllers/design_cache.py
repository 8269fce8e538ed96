"""The feedback design a run needs, kept on disk by its inputs.

A run with the PI feedback needs its gains, the design metrics (margins, predicted bandwidth, warnings)
and the refusal of a loop unstable at the rig's latency. Computing them imports python-control, and with
it scipy.signal and scipy.stats: 2.0 s of imports on a slow 2-core VM (less on a faster one), the
largest part of a short feedback run's fixed cost, where the design itself takes milliseconds (and is
then cached in memory, :func:`rigsim.controllers.feedback.design`). So the outcome is written once as a
small JSON record and read back by later runs of the same design.

The record's name is a digest of everything the outcome depends on: the rig parameters and the
feedback settings (as validated JSON), every source file of rigsim and its controllers (any change
recomputes), and the numpy, scipy and python-control versions. A record that cannot be read is
recomputed; a folder that cannot be written leaves the run uncached. A chirp run's analysis (its
measured frequency response against the loop model) still computes the loop: it needs the model
itself, not figures of it.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
from functools import lru_cache
from pathlib import Path

_PACKAGES = ("numpy", "scipy", "control")


@lru_cache(maxsize=1)
def _sources_digest() -> str:
    from rigsim import loopgen

    h = hashlib.sha256()
    for pkg in (Path(loopgen.__file__).resolve().parent, Path(__file__).resolve().parent):
        for f in sorted(pkg.glob("*.py")):
            h.update(f.name.encode())
            h.update(f.read_bytes())
    for name in _PACKAGES:
        try:
            h.update(f"{name}={importlib.metadata.version(name)}".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{name}=?".encode())
    return h.hexdigest()


def _path(rig, settings) -> Path | None:
    from rigsim import loopgen

    key = hashlib.sha256("\n".join((_sources_digest(), rig.model_dump_json(), settings.model_dump_json()))
                         .encode()).hexdigest()[:24]
    try:
        return loopgen._cache_dir() / "designs" / f"feedback-{key}.json"
    except RuntimeError:  # no writable cache folder
        return None


def _compute(rig, settings) -> dict:
    from .feedback import run_outcome
    from .lq_output import DesignError

    try:
        d, _, metrics = run_outcome(rig, settings)
    except DesignError as exc:
        return {"error": str(exc)}
    return {"error": None, "kp_m_per_N": d.kp_m_per_N, "ki_m_per_N_s": d.ki_m_per_N_s, "metrics": metrics}


def run_design(rig, settings) -> dict:
    """``{kp_m_per_N, ki_m_per_N_s, metrics}`` of the scenario's feedback on ``rig``, from the record
    on disk or computed (and recorded); a :class:`~.lq_output.DesignError` when the design fails or the
    loop is refused (the same message as computed)."""
    path = _path(rig, settings)
    rec = None
    if path is not None:
        try:
            rec = json.loads(path.read_text())  # NaN (a bandwidth not computed) round-trips as NaN
        except (OSError, ValueError):
            rec = None
    if rec is None:
        rec = _compute(rig, settings)
        if path is not None:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(f".tmp-{os.getpid()}")
                tmp.write_text(json.dumps(rec))
                os.replace(tmp, path)  # atomic: sweep workers may write the same record at once
            except OSError:
                pass
    if rec.get("error"):
        from .lq_output import DesignError

        raise DesignError(rec["error"])
    return rec
