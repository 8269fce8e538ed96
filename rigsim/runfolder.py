"""One folder per run: resolved scenario and parameters, MJCF used, signals, metrics, figures.

The folder is written under a temporary name beside the target and renamed when complete, so a
failed or interrupted run never leaves a folder that looks complete.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import tomli_w

from .errors import ScenarioError
from .sim import RunResult


def _clean(obj):
    """Drop None values (TOML has no null)."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, list):
        return [_clean(v) for v in obj]
    return obj


def strict_json_values(obj):
    """``obj`` with every non-finite float (a metric that could not be computed: no samples, no
    force-sign change, an unstable loop's bandwidth) as None: strict JSON has no NaN or Infinity."""
    if isinstance(obj, dict):
        return {k: strict_json_values(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json_values(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def metrics_json(metrics: dict) -> str:
    """metrics.json: strict JSON; ``not_computed`` lists the metrics that are null."""
    out = strict_json_values(metrics)
    nulls = sorted(k for k, v in out.items() if v is None and metrics.get(k) is not None)
    if nulls:
        out["not_computed"] = nulls
    return json.dumps(out, indent=2, sort_keys=True, allow_nan=False) + "\n"


def to_toml(obj: dict) -> str:
    """TOML text of a plain dict (a scenario, a parameter set, a sweep), None values left out."""
    return tomli_w.dumps(_clean(obj))


def prepare(out: Path, force: bool) -> Path:
    """Check the target and return the temporary folder to write into."""
    out = Path(out)
    if out.exists() and not force:
        raise ScenarioError(f"--out {out}: exists already (use --force to overwrite)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    return tmp


def write(result: RunResult, tmp: Path, figures: bool = True) -> None:
    (tmp / "scenario.toml").write_text(to_toml(result.scenario.to_dict()))
    (tmp / "rig.toml").write_text(to_toml(result.rig.model_dump(mode="json")))
    (tmp / "model.xml").write_text(result.mjcf_xml)
    arrays = {k.replace("/", "."): v for k, v in {**result.signals, **result.arrays}.items()}
    np.savez_compressed(tmp / "signals.npz", **arrays)
    if result.grnn is not None:
        result.grnn.save(tmp / "grnn_weights.json")
    if figures:
        from . import figures as fig

        fig.write_all(result, tmp)
    # metrics last: its presence marks a complete folder content
    (tmp / "metrics.json").write_text(metrics_json(result.metrics))


def commit(tmp: Path, out: Path) -> Path:
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    return out


def discard(tmp: Path) -> None:
    shutil.rmtree(tmp, ignore_errors=True)


def write_stages(scenario, results, tmp: Path, figures: bool = True) -> dict:
    """A staged run: one complete run folder per stage, then the top-level scenario, figures, metrics."""
    from .stages import stage_metrics

    for name, r in results:
        sub = tmp / name
        sub.mkdir(exist_ok=True)  # may hold the stage's log.mcap already
        write(r, sub, figures=figures)
    (tmp / "scenario.toml").write_text(to_toml(scenario.to_dict()))
    if figures:
        from rigsim.controllers.learning import stages_figure

        stages_figure(results, tmp / "stages_identified.png")
    metrics = stage_metrics(results)
    (tmp / "metrics.json").write_text(json.dumps(strict_json_values(metrics), indent=2, sort_keys=True,
                                                 allow_nan=False) + "\n")
    return metrics
