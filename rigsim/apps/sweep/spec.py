"""Sweep files: the schema, the points (explicit, grid, random) and loading a sweep (the package's
docstring gives the file format)."""

from __future__ import annotations

import hashlib
import itertools
import json
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal
import difflib

import numpy as np
from pydantic import Field, PositiveInt, ValidationError, model_validator
from pydantic import Strict as StrictType

from rigsim.base.errors import ScenarioError
from rigsim.base.schema import Strict
from rigsim.simulation.scenario import SCENARIO_DIR, Scenario, _format_errors, _overridden, apply_overrides, key_part, read_scenario_dict, resolve_paths, scenario_from_dict
from rigsim.simulation.metrics import METRICS, registered_controller_metrics, metric_catalogue

DEFAULT_METRICS = ("force_fight_rms_N", "force_fight_max_abs_N")


class Distribution(Strict):
    # a TOML array is a list: a pair given as [lo, hi] (strict mode takes no list for a tuple)
    uniform: Annotated[tuple[float, float], StrictType(False)] | None = None
    normal: Annotated[tuple[float, float], StrictType(False)] | None = None

    @model_validator(mode="after")
    def _one(self) -> "Distribution":
        if (self.uniform is None) == (self.normal is None):
            raise ValueError("give exactly one of uniform = [low, high] or normal = [mean, sd]")
        if self.uniform is not None and not self.uniform[0] < self.uniform[1]:
            raise ValueError("uniform: low must be below high")
        if self.normal is not None and not self.normal[1] > 0:
            raise ValueError("normal: the standard deviation must be positive")
        return self

    def ppf(self, u: np.ndarray) -> np.ndarray:
        """Quantile function: maps uniform [0, 1) samples to this distribution."""
        from scipy.special import ndtri  # scipy.stats.norm.ppf's own function, without scipy.stats' slow import

        if self.uniform is not None:
            lo, hi = self.uniform
            return lo + (hi - lo) * u
        mean, sd = self.normal
        return ndtri(np.clip(u, 1e-12, 1 - 1e-12)) * sd + mean


class RandomSection(Strict):
    samples: PositiveInt
    method: Literal["latin_hypercube", "independent"] = "latin_hypercube"
    parameters: dict[str, Distribution] = Field(min_length=1)


ROC_METRICS = ("fault_missed", "false_alarms", "duration_s", "fault_detection_latency_s")


class RocSection(Strict):
    """``[roc]``: a monitor's detection against its false alarms, one point per value of ``threshold`` (a
    varied field) and one curve per value of ``fault`` (a varied field, ``faults`` itself: an empty list is
    the healthy run whose alarms are false): ``roc.png`` and ``roc.csv``."""

    threshold: str
    fault: str = "faults"


class SweepFile(Strict):
    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    description: str = ""
    base: str
    set: dict[str, Any] = Field(default_factory=dict)
    metrics: list[str] = Field(default_factory=lambda: list(DEFAULT_METRICS), min_length=1)
    seeds: Literal["base", "derived"] = "base"
    seed: int = Field(0, ge=0)
    grid: dict[str, list[Any]] = Field(default_factory=dict)
    random: RandomSection | None = None
    points: list[dict[str, Any]] = Field(default_factory=list)
    roc: RocSection | None = None

    @model_validator(mode="after")
    def _has_points(self) -> "SweepFile":
        if not self.grid and self.random is None and not self.points:
            raise ValueError("a sweep needs at least one of [grid], [random] or [[points]]")
        for k, v in self.grid.items():
            if not v:
                raise ValueError(f"grid.{k}: empty list of values")
        if self.roc is not None:
            varied = set(self.grid) | {k for p in self.points for k in p}
            for name in ("threshold", "fault"):
                if getattr(self.roc, name) not in varied:
                    raise ValueError(f"roc.{name}: {getattr(self.roc, name)!r} is not a varied field (grid or points)")
            values = lambda key: self.grid.get(key, []) + [p[key] for p in self.points if key in p]  # noqa: E731
            if not all(isinstance(v, list) for v in values(self.roc.fault)):
                raise ValueError(f"roc.fault: the values of {self.roc.fault!r} must be lists of faults ([] for a "
                                 "healthy run)")
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values(self.roc.threshold)):
                raise ValueError(f"roc.threshold: the values of {self.roc.threshold!r} must be numbers (a threshold)")
            missing = [m for m in ROC_METRICS if m not in self.metrics]
            if missing:
                raise ValueError(f"roc: metrics must include {', '.join(missing)}")
        return self


class Sweep:
    """A loaded sweep: its file, the resolved base, and every point's varied values and scenario."""

    def __init__(self, spec: SweepFile, base_data: dict, source: str):
        self.spec = spec
        self.source = source
        self.base_data = apply_overrides(base_data, [(k.split("."), v) for k, v in spec.set.items()])
        self.base_data.pop("stages", None)  # a sweep point is one run
        self.points: list[dict[str, Any]] = list(spec.points)
        if spec.grid:
            keys = list(spec.grid)
            self.points += [dict(zip(keys, combo)) for combo in itertools.product(*spec.grid.values())]
        if spec.random is not None:
            self.points += _random_points(spec.random, spec.seed)
        self.varied = list(dict.fromkeys(k for p in self.points for k in p))
        n = len(self.points)
        derived = [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(spec.seed).spawn(n)]
        self.scenarios: list[dict] = []
        for i, p in enumerate(self.points):
            data = apply_overrides(self.base_data, [(k.split("."), v) for k, v in p.items()])
            data["name"] = f"{spec.name}-{i:04d}"
            if spec.seeds == "derived":
                data["seed"] = derived[i]
            sc = scenario_from_dict(data, source=f"{source}: point {i} {_short(p)}")
            self.scenarios.append(sc.to_dict())
            _check_metrics(spec.metrics, sc, f"{source}: field 'metrics'" + (f" (point {i} {_short(p)})" if p else ""))

    def resolved_value(self, i: int, key: str):
        """The value of a dotted field at point i, defaults included (rig parameters from the parameter set)."""
        if key.startswith("rig."):
            rig = scenario_from_dict(self.scenarios[i]).rig_parameters().model_dump(mode="json")
            return _get(rig, key[4:])
        return _get(self.scenarios[i], key)

    def __len__(self) -> int:
        return len(self.points)

    def digest(self) -> str:
        """A hash of everything that decides the results: every resolved point and the metrics asked for."""
        return hashlib.sha256(json.dumps([self.scenarios, self.spec.metrics], sort_keys=True).encode()).hexdigest()[:16]

    def point_key(self, i: int) -> str:
        """A hash of the resolved scenario: a finished point is reused only if it is the same run."""
        return hashlib.sha256(json.dumps(self.scenarios[i], sort_keys=True).encode()).hexdigest()[:16]


def _check_metrics(names: list[str], scenario, where: str) -> None:
    """Every metric asked for is one a run of ``scenario`` reports (a name it does not report would be a
    column of NaN); a user controller's metrics cannot be known before it runs, so with one the names
    not otherwise known pass."""
    known = [m.name for m in metric_catalogue(scenario)]
    for name in names:
        if name in known or scenario.controllers.custom:
            continue
        for switch, metrics in registered_controller_metrics():
            if name in {m.name for m in metrics}:
                raise ScenarioError(f"{where}: {name!r} is reported only with {switch} = true")
        near = difflib.get_close_matches(name, list(dict.fromkeys(known + [m.name for m in METRICS])), n=2, cutoff=0.6)
        hint = f" (did you mean {' or '.join(repr(n) for n in near)}?)" if near else " (rigsim metrics lists them)"
        raise ScenarioError(f"{where}: {name!r} is not a metric a run reports{hint}")


def _short(p: dict) -> str:
    return "(" + ", ".join(f"{k}={v}" for k, v in p.items()) + ")"


def latin_hypercube(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    """``n`` points of a scrambled Latin hypercube in [0, 1)^d: each axis cut in n equal strata, one point
    in each, at a uniform place within it. The algorithm and draws of scipy.stats.qmc.LatinHypercube(d,
    seed=parent).random(n), which draws from ``parent.spawn(1)[0]``: given that ``rng``, equal to it bit for
    bit (tested), without importing scipy.stats (a slow import that `rigsim list` and every sweep load
    would pay)."""
    jitter = rng.uniform(size=(n, d))
    perms = np.tile(np.arange(1, n + 1), (d, 1))
    for i in range(d):
        rng.shuffle(perms[i, :])
    return (perms.T - jitter) / n


def _random_points(r: RandomSection, seed: int) -> list[dict[str, Any]]:
    names = list(r.parameters)
    if r.method == "latin_hypercube":
        # the generator scipy's sampler draws from: the points are those of scipy.stats.qmc.LatinHypercube
        u = latin_hypercube(np.random.default_rng(seed).spawn(1)[0], r.samples, len(names))
    else:
        u = np.random.default_rng(seed).random((r.samples, len(names)))
    cols = {n: r.parameters[n].ppf(u[:, k]) for k, n in enumerate(names)}
    return [{n: float(cols[n][i]) for n in names} for i in range(r.samples)]

SWEEP_DIR = SCENARIO_DIR / "sweeps"


def shipped_sweeps() -> list[str]:
    """The names of the shipped sweeps (``rigsim sweep NAME``)."""
    return sorted(p.stem for p in SWEEP_DIR.glob("*.toml"))


def load_sweep(path: str | Path, overrides: list[str] | None = None) -> Sweep:
    path = Path(path)
    if not path.exists():
        cand = SWEEP_DIR / (path.name if path.suffix else f"{path.name}.toml")
        if not cand.exists():
            raise ScenarioError(f"{path}: no such sweep file")
        path = cand
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: not UTF-8 text (TOML is UTF-8): byte {exc.start} is {exc.object[exc.start:exc.start + 1]!r}") from None
    except ValueError as exc:  # not TOML, or TOML that Python cannot hold (an integer of over 4300 digits)
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read: {exc.strerror}") from None
    origins = {"": str(path)}  # each error is said with where its value came from: the file or a --set
    data = _overridden(data, overrides or [], origins)
    try:
        spec = SweepFile.model_validate(data)
    except ValidationError as exc:
        hint = ""
        unknown = [str(e["loc"][0]) for e in exc.errors() if e["type"] == "extra_forbidden" and e["loc"]]
        scenario_fields = [u for u in unknown if u in Scenario.model_fields]
        if scenario_fields:  # a field of the base scenario set at the sweep's top level
            hint = f" ({scenario_fields[0]} is a field of the base scenario: set it under set, --set set.{scenario_fields[0]}=...)"
        raise ScenarioError(_format_errors(exc, origins=origins, model=SweepFile) + hint) from None
    base = Path(spec.base)
    base_path = path.parent / base if (path.parent / base).exists() else base
    origins = {"": str(base_path)}
    base_data = resolve_paths(read_scenario_dict(base_path, origins=origins), origins)
    return Sweep(spec, base_data, str(path))


def _get(data: dict, dotted: str):
    node = data
    for part in dotted.split("."):
        key, index = key_part(part)
        if not isinstance(node, dict) or key not in node:
            return None
        node = node[key]
        if index is not None:
            if not isinstance(node, list) or index >= len(node):
                return None
            node = node[index]
    return node
