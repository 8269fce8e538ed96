"""Headless batch sweeps: a sweep file names a base scenario and the parameters to vary.

Sweep file (TOML, validated; unknown keys are errors naming the field)::

    name = "backlash_delay"
    base = "uncompensated"            # shipped scenario name, or a path relative to the sweep file
    set = { duration_s = 4.0 }        # overrides of the base for every point (dotted keys)
    metrics = ["force_fight_rms_N", "force_fight_max_abs_N"]
    seeds = "base"                    # "base": every point uses the base's seed (common random
                                      # numbers: differences between points are the parameters');
                                      # "derived": point i gets SeedSequence(seed).spawn(n)[i]
    seed = 0                          # master seed of "derived" seeds and of the random samples

    [grid]                            # Cartesian product of the value lists
    "imperfections.ema1.surface_clearance_m" = [0.0, 50e-6, 100e-6]
    "rig.rates.bus_latency_s" = [0.5e-3, 1e-3, 2e-3]

    [random]                          # seeded random samples
    samples = 50
    method = "latin_hypercube"        # or "independent"
    [random.parameters]
    "imperfections.ema1.lvdt_offset_m" = { normal = [0.0, 10e-6] }
    "imperfections.ema2.lvdt_gain_error" = { uniform = [-5e-4, 5e-4] }

    [[points]]                        # explicit points
    "rig.rates.bus_latency_s" = 4e-3

Points are the explicit ones, then the grid's, then the random ones (a sweep has at least one).
Each point is the base scenario with the sweep's ``set`` and the point's values; it is resolved and
validated before anything runs, so a bad value is reported at once with its point and field.

One runner, two executors: :class:`LocalExecutor` (worker processes, one per core by default) and
:class:`RayExecutor` (a Ray cluster, or a local Ray runtime). Both run :func:`run_point` on the
resolved scenario of a point; the runner records results, retries a point whose worker died once,
writes each point's result when it finishes (so an interrupted sweep resumes where it stopped) and
assembles the table.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import time
import tomllib
from contextlib import contextmanager
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Annotated, Any, Callable, Literal

import numpy as np
from pydantic import Field, PositiveInt, ValidationError, model_validator
from pydantic import Strict as StrictType

from rigsim.base.errors import ScenarioError
from rigsim.base.processes import die_with_parent
from rigsim.base.schema import Strict
from rigsim.simulation.scenario import REPO_ROOT, SCENARIO_DIR, _format_errors, apply_overrides, read_scenario_dict, resolve_paths, scenario_from_dict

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
        from scipy.special import ndtri  # scipy.stats.norm.ppf's own function, without scipy.stats' 0.75 s import

        if self.uniform is not None:
            lo, hi = self.uniform
            return lo + (hi - lo) * u
        mean, sd = self.normal
        return ndtri(np.clip(u, 1e-12, 1 - 1e-12)) * sd + mean


class RandomSection(Strict):
    samples: PositiveInt
    method: Literal["latin_hypercube", "independent"] = "latin_hypercube"
    parameters: dict[str, Distribution] = Field(min_length=1)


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

    @model_validator(mode="after")
    def _has_points(self) -> "SweepFile":
        if not self.grid and self.random is None and not self.points:
            raise ValueError("a sweep needs at least one of [grid], [random] or [[points]]")
        for k, v in self.grid.items():
            if not v:
                raise ValueError(f"grid.{k}: empty list of values")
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


@contextmanager
def _whole(path: Path):
    """The temporary path to write ``path`` through: renamed onto it when the block ends, removed when it
    fails. A full disk leaves no truncated file that looks complete (it left 0-byte scenario.toml files)."""
    tmp = path.with_name(path.name + ".partial")
    try:
        yield tmp
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _write_whole(path: Path, text: str) -> None:
    with _whole(path) as tmp:
        tmp.write_text(text)


def _check_metrics(names: list[str], scenario, where: str) -> None:
    """Every metric asked for is one a run of ``scenario`` reports (a name it does not report would be a
    column of NaN); a user controller's metrics cannot be known before it runs, so with one the names
    not otherwise known pass."""
    import difflib

    from rigsim.simulation.metrics import METRICS, builtin_controller_metrics, metric_catalogue

    known = [m.name for m in metric_catalogue(scenario)]
    for name in names:
        if name in known or scenario.controllers.custom:
            continue
        for switch, metrics in builtin_controller_metrics():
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
    bit (tested), without importing scipy.stats (0.75 s here: `rigsim list` and every sweep load paid it)."""
    jitter = rng.uniform(size=(n, d))
    perms = np.tile(np.arange(1, n + 1), (d, 1))
    for i in range(d):
        rng.shuffle(perms[i, :])
    return (perms.T - jitter) / n


def _random_points(r: RandomSection, seed: int) -> list[dict[str, Any]]:
    names = list(r.parameters)
    if r.method == "latin_hypercube":
        # the generator scipy's sampler drew from when rigsim used it: the sweeps' points did not move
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
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    data = apply_overrides(data, overrides or [])
    try:
        spec = SweepFile.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(f"{path}: {_format_errors(exc)}") from None
    base = Path(spec.base)
    base_path = path.parent / base if (path.parent / base).exists() else base
    origins = {"": str(base_path)}
    base_data = resolve_paths(read_scenario_dict(base_path, origins=origins), origins)
    return Sweep(spec, base_data, str(path))


# ---------------------------------------------------------------- one point (runs in a worker)

def run_point(scenario: dict) -> dict:
    """Run one resolved scenario headless; never raises for a simulation failure (it is a result)."""
    from rigsim.base.errors import DivergenceError, RigsimError
    from rigsim.simulation.simulator import run

    t0 = time.perf_counter()
    try:
        result = run(scenario_from_dict(scenario, source=scenario.get("name", "point")))
        return {"status": result.status, "error": "", "metrics": _jsonable(result.metrics),
                "wall_time_s": time.perf_counter() - t0}
    except DivergenceError as exc:
        return {"status": "diverged", "error": str(exc), "metrics": {}, "wall_time_s": time.perf_counter() - t0}
    except RigsimError as exc:
        return {"status": "failed", "error": str(exc), "metrics": {}, "wall_time_s": time.perf_counter() - t0}
    except Exception as exc:  # a bug in a point is recorded, the sweep goes on
        return {"status": "failed", "error": f"{type(exc).__name__}: {exc}", "metrics": {},
                "wall_time_s": time.perf_counter() - t0}


def _jsonable(m: dict) -> dict:
    out = {}
    for k, v in m.items():
        if isinstance(v, (np.floating, np.integer)):
            v = v.item()
        out[k] = v
    return out


# ---------------------------------------------------------------- executors

class LocalExecutor:
    """Worker processes on this machine (default: one per core). A dead worker breaks the pool; the
    pool is rebuilt and the points it was running are handed back to the runner for a retry."""

    def __init__(self, workers: int | None = None, point: Callable[[dict], dict] = run_point):
        """``point``: what a worker runs for a point (a picklable, module-level function; the tests of
        worker death pass one that dies)."""
        self.workers = workers or os.cpu_count() or 1
        self.point = point
        self._pool = None

    def __enter__(self):
        self._pool = self._new_pool()
        return self

    def __exit__(self, *exc):
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)

    def _new_pool(self):
        import multiprocessing as mp

        # forkserver: workers fork from a clean server process that has imported the simulator and
        # loaded its compiled loop once (fast start, no threads inherited from the CLI's progress
        # bar); spawn where there is no fork
        if "forkserver" in mp.get_all_start_methods():
            ctx = mp.get_context("forkserver")
            ctx.set_forkserver_preload(["rigsim.simulation.simulator", "rigsim.apps.sweep", "rigsim.apps.preload"])
        else:  # pragma: no cover - Windows, macOS default
            ctx = mp.get_context("spawn")
        return ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx, initializer=die_with_parent)

    def map_unordered(self, items: list[tuple[int, dict]], on_result: Callable, on_crash: Callable) -> None:
        """Run the points; ``on_result(i, result)``, or ``on_crash(i, error)`` for a point whose worker died
        twice. When a worker dies, every point it may have been running is retried alone (one at a
        time in a fresh pool), so the retry tells the guilty point from the innocent ones."""
        pending = list(items)
        running: dict = {}
        suspects: list[tuple[int, dict]] = []
        while pending or running:
            while pending and len(running) < 2 * self.workers:
                try:
                    fut = self._pool.submit(self.point, pending[0][1])
                except BrokenProcessPool:  # a worker died since the last wait: its futures fail below
                    break
                running[fut] = pending.pop(0)
            if not running:  # broken with nothing running (the submit above failed): a fresh pool
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = self._new_pool()
                continue
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            broken = False
            for fut in done:
                item = running.pop(fut)
                try:
                    on_result(item[0], fut.result())
                except BrokenProcessPool:
                    broken = True
                    suspects.append(item)
            if broken:
                suspects += list(running.values())
                running.clear()
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = self._new_pool()
        for i, sc in sorted(suspects):
            try:
                res = self._pool.submit(self.point, sc).result()
                # said, not hidden: a worker died while this point may have been running on it
                on_result(i, dict(res, retried="a worker process died while this point may have been running; "
                                              "run again alone, it " + ("completed" if res["status"] == "completed"
                                                                        else res["status"])))
            except BrokenProcessPool:
                on_crash(i, "worker process died (after a retry)")
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = self._new_pool()


RAY_PROBE_TIMEOUT_S = 5.0


def probe_cluster_address(address: str, timeout_s: float = RAY_PROBE_TIMEOUT_S) -> None:
    """Refuse a Ray address where nothing answers before handing it to Ray: ``ray.init`` retries a closed
    port for longer than a user waits (killed after 10 min here). ``auto``/``local`` are Ray's to resolve."""
    import socket

    if address in ("auto", "local"):
        return
    host, _, port = address.split("://", 1)[-1].rstrip("/").rpartition(":")
    host = host.strip("[]")  # an IPv6 literal
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ScenarioError(f"--address {address!r}: expected HOST:PORT (the head node's GCS port, 6379 by "
                            "default) or ray://HOST:PORT (Ray Client, 10001)")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s) as conn:
            if os.environ.get("RAY_USE_TLS", "0").lower() in ("1", "true"):
                return  # a TLS handshake is Ray's to make
            # Ray's head (GCS) and its Ray Client server speak gRPC, i.e. HTTP/2: its server answers the
            # client preface with a SETTINGS frame (RFC 9113 §3.4). Anything else (a web server, a database)
            # would keep ray.init retrying as a closed port does.
            conn.sendall(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0]))
            head = conn.recv(9)
    except OSError as exc:
        why = "no answer within %g s" % timeout_s if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        raise ScenarioError(f"cannot connect to the Ray cluster at --address {address}: nothing answers at "
                            f"{host}:{port} ({why}); start one there (`ray start --head`) or check the address") from None
    if len(head) < 4 or head[3] != 4:
        raise ScenarioError(f"cannot connect to the Ray cluster at --address {address}: {host}:{port} answers, but "
                            "not as a Ray head node (no gRPC there); the head's address is printed by `ray start --head`")


class RayExecutor:
    """The same points on a Ray cluster (``address``), or on a local Ray runtime when none is given."""

    def __init__(self, address: str | None = None, workers: int | None = None):
        self.address = address
        self.workers = workers

    def __enter__(self):
        if self.address:
            probe_cluster_address(self.address)
        try:
            import ray
        except ImportError:
            raise ScenarioError("--engine ray needs the cluster extra: pip install -e '.[cluster]'") from None
        self.ray = ray
        kw = {"address": self.address} if self.address else {"num_cpus": self.workers or os.cpu_count()}
        repo = str(REPO_ROOT)
        try:
            ray.init(ignore_reinit_error=True, include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": {"PYTHONPATH": repo}} if not self.address else None, **kw)
        except (ConnectionError, RuntimeError, ValueError) as exc:  # no cluster there, or it would not start
            where = f"the Ray cluster at --address {self.address}" if self.address else "a local Ray runtime"
            raise ScenarioError(f"cannot connect to {where}: {exc}") from None
        # a worker that dies is retried once by Ray itself (max_retries=1)
        self._remote = ray.remote(num_cpus=1, max_retries=1)(run_point)
        return self

    def __exit__(self, *exc):
        if not self.address:
            self.ray.shutdown()

    def map_unordered(self, items: list[tuple[int, dict]], on_result: Callable, on_crash: Callable) -> None:
        ray = self.ray
        refs = {self._remote.remote(sc): i for i, sc in items}
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                i = refs.pop(ref)
                try:
                    on_result(i, ray.get(ref))
                except (ray.exceptions.WorkerCrashedError, ray.exceptions.RayTaskError,
                        ray.exceptions.NodeDiedError) as exc:
                    on_crash(i, f"worker process died (after a retry): {type(exc).__name__}")


# ---------------------------------------------------------------- the runner

class SweepRunner:
    """Runs a sweep into a folder: ``points/NNNN/{scenario.toml, result.json}``, ``results.csv``,
    ``results.parquet`` (pyarrow), ``summary_*.png``, ``sweep.toml``."""

    def __init__(self, sweep: Sweep, out: Path):
        self.sweep = sweep
        self.out = Path(out)

    def _point_dir(self, i: int) -> Path:
        return self.out / "points" / f"{i:04d}"

    def finished(self, i: int) -> bool:
        f = self._point_dir(i) / "result.json"
        if not f.exists():
            return False
        try:
            res = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError):
            return False
        # a point cut short by Ctrl-C is run again on resume
        return res.get("key") == self.sweep.point_key(i) and res.get("status") != "interrupted"

    def prepare(self) -> list[int]:
        """Create the folder (or check that it holds this same sweep); returns the points still to run."""

        from rigsim.outputs.runfolder import MARKER, to_toml

        marker = self.out / "sweep.json"
        ident = {"name": self.sweep.spec.name, "points": len(self.sweep), "digest": self.sweep.digest()}
        if self.out.exists() and not marker.exists():
            if (self.out / MARKER).exists():
                raise ScenarioError(f"--out {self.out}: is a run folder, not a sweep's; use a new folder")
            if self.out.is_dir() and any(self.out.iterdir()):
                raise ScenarioError(f"--out {self.out}: is not empty and holds no sweep; use a new folder")
        if marker.exists():
            try:
                old = json.loads(marker.read_text())
            except (OSError, json.JSONDecodeError):
                old = {}
            if old != ident:
                what = (f"{old.get('name')}, {old.get('points')} points" if old.get("name") != ident["name"]
                        or old.get("points") != ident["points"] else "the same name and size, other settings")
                raise ScenarioError(f"--out {self.out}: holds another sweep ({what}): resuming into it would mix "
                                    "its results with this one's; use a new folder")
        self.out.mkdir(parents=True, exist_ok=True)
        _write_whole(marker, json.dumps(ident) + "\n")
        _write_whole(self.out / "sweep.toml", to_toml(self.sweep.spec.model_dump(mode="json")))
        todo = []
        for i, sc in enumerate(self.sweep.scenarios):
            d = self._point_dir(i)
            d.mkdir(parents=True, exist_ok=True)
            _write_whole(d / "scenario.toml", to_toml(sc))
            if not self.finished(i):
                todo.append(i)
        return todo

    def _record(self, i: int, res: dict) -> None:
        res = dict(res, key=self.sweep.point_key(i))
        _write_whole(self._point_dir(i) / "result.json", json.dumps(res, indent=1, sort_keys=True, default=str) + "\n")

    def run(self, executor, progress: Callable[[dict], None] | None = None) -> list[dict]:
        # the engine first (a cluster that cannot be reached leaves no folder behind), then the folder
        with executor as ex:
            return self._run(ex, progress)

    def _run(self, ex, progress: Callable[[dict], None] | None = None) -> list[dict]:
        todo = self.prepare()
        stats = {"total": len(self.sweep), "done": len(self.sweep) - len(todo), "failed": 0, "skipped": len(self.sweep) - len(todo),
                 "remaining": len(todo), "t0": time.perf_counter()}

        def on_result(i, res):
            self._record(i, res)
            stats["done"] += 1
            stats["remaining"] -= 1
            stats["failed"] += res["status"] != "completed"
            if progress:
                progress(stats)

        def on_crash(i, error):  # the executor already retried the point once
            on_result(i, {"status": "failed", "error": error, "metrics": {}, "wall_time_s": math.nan})

        if todo:
            ex.map_unordered([(i, self.sweep.scenarios[i]) for i in todo], on_result, on_crash)
        return self.write_table()

    def rows(self) -> list[dict]:
        rows = []
        for i, p in enumerate(self.sweep.points):
            f = self._point_dir(i) / "result.json"
            res = json.loads(f.read_text()) if f.exists() else {"status": "not run", "error": "", "metrics": {}}
            row = {"point": i}
            for k in self.sweep.varied:
                row[k] = p[k] if k in p else self.sweep.resolved_value(i, k)
            row["seed"] = self.sweep.scenarios[i]["seed"]
            row["status"] = res["status"]
            for m in self.sweep.spec.metrics:
                row[m] = res.get("metrics", {}).get(m, math.nan)
            # marks a design unstable at the rig's latency in the figures (null: the feedback is off)
            row["feedback_stable"] = res.get("metrics", {}).get("feedback_stable")
            row["wall_time_s"] = res.get("wall_time_s", math.nan)
            row["error"] = res.get("error", "")
            row["retried"] = res.get("retried", "")
            rows.append(row)
        return rows

    def write_table(self) -> list[dict]:
        import csv

        rows = self.rows()
        cols = list(rows[0]) if rows else []
        with _whole(self.out / "results.csv") as tmp, open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=cols)
            w.writeheader()
            w.writerows(rows)
        import pyarrow as pa
        import pyarrow.parquet as pq

        with _whole(self.out / "results.parquet") as tmp:
            pq.write_table(pa.Table.from_pylist(rows), tmp)
        return rows

    def write_figures(self, rows: list[dict]) -> list[Path]:
        from rigsim.outputs.figures import sweep_figures

        return sweep_figures(rows, self.sweep.varied, self.sweep.spec.metrics, self.sweep.spec.grid, self.out,
                             name=self.sweep.spec.name)


def _get(data: dict, dotted: str):
    node = data
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node

