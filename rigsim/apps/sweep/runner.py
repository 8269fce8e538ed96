"""The sweep runner: records each point's result as it ends, retries a point whose worker died once,
resumes an interrupted sweep, and assembles the table."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Callable
import csv

from rigsim.base.errors import ScenarioError
from rigsim.base.files import atomic_write, whole
from rigsim.apps.sweep.spec import Sweep
from rigsim.outputs.runfolder import MARKER, to_toml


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
        atomic_write(marker, json.dumps(ident) + "\n")
        atomic_write(self.out / "sweep.toml", to_toml(self.sweep.spec.model_dump(mode="json")))
        todo = []
        for i, sc in enumerate(self.sweep.scenarios):
            d = self._point_dir(i)
            d.mkdir(parents=True, exist_ok=True)
            atomic_write(d / "scenario.toml", to_toml(sc))
            if not self.finished(i):
                todo.append(i)
        return todo

    def _record(self, i: int, res: dict) -> None:
        res = dict(res, key=self.sweep.point_key(i))
        atomic_write(self._point_dir(i) / "result.json", json.dumps(res, indent=1, sort_keys=True, default=str) + "\n")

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
            # a controller's loop stable or not (``*_stable``, null when it is off): the figures mark unstable points
            row.update({k: v for k, v in res.get("metrics", {}).items() if k.endswith("_stable")})
            row["wall_time_s"] = res.get("wall_time_s", math.nan)
            row["error"] = res.get("error", "")
            row["retried"] = res.get("retried", "")
            rows.append(row)
        return rows

    def write_table(self) -> list[dict]:
        rows = self.rows()
        cols = list(rows[0]) if rows else []
        with whole(self.out / "results.csv") as tmp, open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=cols)
            w.writeheader()
            w.writerows(rows)
        import pyarrow as pa  # pyarrow: loaded only where needed
        import pyarrow.parquet as pq  # pyarrow: loaded only where needed

        with whole(self.out / "results.parquet") as tmp:
            pq.write_table(pa.Table.from_pylist(rows), tmp)
        return rows

    def write_figures(self, rows: list[dict]) -> list[Path]:
        from rigsim.outputs.figures import sweep_figures  # MuJoCo, matplotlib: loaded only where needed

        fault = getattr(self.sweep.spec.roc, "fault", None)  # a list of faults: the ROC's curves, not an axis
        paths = sweep_figures(rows, [k for k in self.sweep.varied if k != fault], self.sweep.spec.metrics,
                              {k: v for k, v in self.sweep.spec.grid.items() if k != fault}, self.out,
                              name=self.sweep.spec.name)
        if self.sweep.spec.roc is not None:
            from rigsim.outputs.figures import roc_figure  # MuJoCo, matplotlib: loaded only where needed

            paths.append(roc_figure(rows, self.sweep.spec.roc.threshold, self.sweep.spec.roc.fault, self.out,
                                    name=self.sweep.spec.name))
        return paths
