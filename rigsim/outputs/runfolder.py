"""One folder per run: resolved scenario and parameters, MJCF used, signals, metrics, figures.

The folder is written under a temporary name beside the target and renamed when complete, so a
failed or interrupted run never leaves a folder that looks complete.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Iterator
import copy
import multiprocessing as mp
import sys
import traceback

import numpy as np
import tomli_w

from rigsim.base.errors import ScenarioError
from rigsim.base.processes import die_with_parent
from rigsim.simulation.metrics import metrics_schema
from rigsim.simulation.scenario import path_field_slots

if TYPE_CHECKING:  # annotations only: importing runfolder (the design command, sweeps) loads no simulator
    from rigsim.simulation.result import RunResult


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


MARKER = ".rigsim-run"  # written into every folder rigsim makes: --force replaces only those


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _lock_path(out: Path) -> Path:
    return out.parent / f".{out.name}.lock"


def _lock(out: Path) -> None:
    """Take ``out`` for this process (an exclusive lock file holding the PID); a live holder is an error,
    a dead one's lock is taken over. The file appears with its PID in it (hard link of a written file),
    so another process never reads an empty lock and takes it for a stale one."""
    lock = _lock_path(out)
    mine = out.parent / f".{out.name}.lock-{os.getpid()}"
    mine.write_text(f"{os.getpid()}\n")
    try:
        for _ in range(2):
            try:
                os.link(mine, lock)
                return
            except FileExistsError:
                try:
                    pid = int(lock.read_text().strip())
                except (OSError, ValueError):
                    pid = 0
                if pid and pid != os.getpid() and _alive(pid):
                    raise ScenarioError(f"--out {out}: another rigsim process ({pid}) is writing it now") from None
                lock.unlink(missing_ok=True)  # stale: its process is gone
        raise ScenarioError(f"--out {out}: cannot take its lock {lock}")
    finally:
        mine.unlink(missing_ok=True)


def _unlock(out: Path) -> None:
    lock = _lock_path(out)
    try:
        if int(lock.read_text().strip() or 0) == os.getpid():
            lock.unlink()
    except (OSError, ValueError):
        pass


def _clean_stale_partials(out: Path, notify) -> None:
    """Partial folders of runs into ``out`` whose process died (SIGKILL, a crash): their log is kept
    beside ``out`` (``rigsim inspect`` reads it up to its last flush), the rest removed."""
    for p in out.parent.glob(f".{out.name}.partial-*"):
        try:
            pid = int(p.name.rsplit("-", 1)[1])
        except ValueError:
            continue
        if pid == os.getpid() or _alive(pid):
            continue
        kept = ""
        if (p / "log.mcap").exists():
            dest = out.parent / f"{out.name}.recovered-{pid}.mcap"
            shutil.move(str(p / "log.mcap"), dest)
            kept = f"; its log is kept as {dest} (rigsim inspect reads it)"
        shutil.rmtree(p, ignore_errors=True)
        notify(f"removed the partial folder {p} of a run that did not finish (process {pid} is gone){kept}")


def prepare(out: Path, force: bool, notify=lambda msg: None) -> Path:
    """Check the target, take it for this process, and return the temporary folder to write into."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    _lock(out)
    try:  # checked under the lock: a run that just finished into it has made it
        if out.exists():
            if not force:
                raise ScenarioError(f"--out {out}: exists already (use --force to overwrite)")
            if not out.is_dir() or not (out / MARKER).exists():
                what = "a folder" if out.is_dir() else "a file"
                raise ScenarioError(f"--out {out}: {what} rigsim did not make (no {MARKER} in it): --force "
                                    "replaces only rigsim's run folders; not touched")
    except ScenarioError:
        _unlock(out)
        raise
    _clean_stale_partials(out, notify)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    (tmp / MARKER).write_text("a rigsim run folder: rigsim run --force may replace it\n")
    return tmp


def self_contained(scenario_dict: dict, folder: Path) -> dict:
    """The scenario as the run folder's ``scenario.toml`` holds it: every file it names (the path fields
    of the controllers' tables, :func:`~rigsim.simulation.scenario.path_fields`: GRNN initial weights)
    copied into the folder and named relative to it, so the folder reproduces the run from anywhere
    (``rigsim run FOLDER/scenario.toml``). A copy is named after its field (``initial_weights.json``),
    prefixed by its table when two fields share a name."""
    data = copy.deepcopy(scenario_dict)
    taken: set[str] = set()
    for dotted, node, last in path_field_slots(data):
        src = node[last]
        if not src:
            continue
        name = last + Path(src).suffix
        if name in taken:
            name = f"{dotted.split('.')[-2]}_{name}"
        taken.add(name)
        shutil.copyfile(src, folder / name)
        node[last] = name
    return data


def write(result: RunResult, tmp: Path, figures: bool = True) -> None:
    """A run's folder content: data files, figures, then metrics (its presence marks a complete folder)."""
    write_data(result, tmp)
    if figures:
        write_figures(result, tmp)
    write_metrics(result, tmp)


def write_data(result: RunResult, tmp: Path) -> None:
    """Scenario, parameters, MJCF, signals, catalogue, series, what the controllers learnt (GRNN weights):
    all but figures and metrics."""
    (tmp / "scenario.toml").write_text(to_toml(self_contained(result.scenario.to_dict(), tmp)))
    (tmp / "rig.toml").write_text(to_toml(result.rig.model_dump(mode="json")))
    (tmp / "model.xml").write_text(result.mjcf_xml)
    # one name per signal, as everywhere (``ema1/rod/position_m``); every column at the log rate, so that
    # ``pandas.DataFrame(dict(np.load(...)))`` works; the controllers' series on their own time bases apart
    # uncompressed: float signals with noise compress only a little, for many times the write time
    # (bench/end_to_end.py: "data files" measures it)
    np.savez(tmp / "signals.npz", **result.signals)
    # what every column is (unit, description, block, rate): the exports' attributes, tools reading the npz
    from rigsim.simulation.result import signal_catalogue  # MuJoCo: loaded only where needed

    (tmp / "signals.json").write_text(json.dumps(
        signal_catalogue(list(result.builds), result.controllers, result.scenario.log_rate_Hz,
                         health="monitor/compensation_on" in result.signals), indent=1) + "\n")
    if result.arrays:
        np.savez(tmp / "series.npz", **result.arrays)
    for ctl in result.controllers:
        ctl.save(tmp)


def write_figures(result: RunResult, tmp: Path, parallel: bool = True) -> None:
    """Every figure of a run, drawn by two processes at once on Linux (fork; two cores: about half
    the wait): the controllers' (or, without controllers, every other rig figure) in a forked child, the
    rest here. ``parallel`` false: all here (a stage's figure child)."""
    from rigsim.outputs import figures as fig  # MuJoCo, matplotlib: loaded only where needed

    rig = list(fig.ALL.items())
    if result.controllers:  # (".": the controllers' figures take the folder, not a file name)
        mine, theirs = rig, [(".", fig.controller_figures)]
    else:
        mine, theirs = rig[0::2], rig[1::2]
    if not (parallel and _fork_context() is not None):
        mine, theirs = mine + theirs, []
    child = _start_figures_child(result, tmp, theirs, "rigsim-figures") if theirs else None
    try:
        _draw(result, tmp, mine)
    finally:
        failed = _joined([(child, "the figures drawn in a child")] if child is not None else [])
    if failed:
        raise OSError(f"{failed[0]} failed (its traceback above)")


def _draw(result: RunResult, folder: Path, jobs) -> None:
    for name, fn in jobs:
        fn(result, folder / name)


def _start_figures_child(result: RunResult, folder: Path, jobs, name: str):
    proc = _fork_context().Process(target=_figures_child, args=(result, folder, jobs), name=name, daemon=True)
    proc.start()
    return proc


def _joined(children) -> list[str]:
    """Wait for every (process, what) and say which failed, with their exit codes."""
    failed = []
    for proc, what in children:
        proc.join()
        if proc.exitcode != 0:
            failed.append(f"{what} (exit code {proc.exitcode})")
    return failed


def _fork_context():
    """Linux's fork (copy-on-write: the result is not pickled); elsewhere None, figures drawn in line
    (macOS offers fork, but its system frameworks are not fork-safe)."""
    return mp.get_context("fork") if sys.platform.startswith("linux") else None


def write_metrics(result: RunResult, tmp: Path) -> None:
    """Last: its presence marks a complete folder content; its JSON Schema before it."""
    _write_schema(result.scenario, tmp)
    (tmp / "metrics.json").write_text(metrics_json(result.metrics))


def _write_schema(scenario, folder: Path) -> None:
    (folder / "metrics.schema.json").write_text(json.dumps(metrics_schema(scenario), indent=1) + "\n")


def commit(tmp: Path, out: Path) -> Path:
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)  # a rigsim folder (prepare checked it)
    tmp.rename(out)
    _unlock(out)
    return out


class RunFolder:
    """A run folder being written: ``path`` (the temporary folder beside the target) and ``out`` (the
    target). :meth:`keep` marks a partial result worth committing although the run ends in an error (a
    diverged run, up to the divergence)."""

    def __init__(self, path: Path, out: Path):
        self.path, self.out, self.kept = path, Path(out), False

    def keep(self) -> None:
        self.kept = True


@contextmanager
def lifecycle(out: Path, force: bool, notify=lambda msg: None, on_error=lambda: None) -> Iterator[RunFolder]:
    """The one life of a run folder: prepared (:func:`prepare`), written by the body, committed (renamed
    into place) when the body ends, or when it ends in an exception after :meth:`RunFolder.keep`;
    discarded on any other exception, Ctrl-C included (``on_error`` first: stop whatever still writes
    into it). The exception goes on to the caller."""
    folder = RunFolder(prepare(out, force, notify=notify), out)
    try:
        yield folder
    except BaseException:
        if not folder.kept:
            on_error()
            discard(folder.path)
            raise
        _commit_or_discard(folder, on_error)
        raise
    _commit_or_discard(folder, on_error)


def _commit_or_discard(folder: RunFolder, on_error) -> None:
    """Rename the folder into place; if that fails, leave nothing (``on_error`` first) and say why."""
    try:
        commit(folder.path, folder.out)
    except BaseException:
        on_error()
        discard(folder.path)
        raise


def _out_of(tmp: Path) -> Path:
    return tmp.parent / tmp.name[1:].rsplit(".partial-", 1)[0]


def discard(tmp: Path) -> None:
    shutil.rmtree(tmp, ignore_errors=True)
    _unlock(_out_of(tmp))


def _figures_child(result: RunResult, folder: Path, jobs=None) -> None:
    """A forked child drawing figures (``jobs``: (file name, function) pairs; None: a stage's all): it
    dies with the run (no orphan), and says what failed."""
    die_with_parent()
    try:
        if jobs is None:  # a stage's: all of them, here (a child of a child would be one process too many)
            write_figures(result, folder, parallel=False)
        else:
            _draw(result, folder, jobs)
    except BaseException:  # noqa: BLE001 - the parent reports the exit code, the child the reason
        traceback.print_exc()
        os._exit(1)
    os._exit(0)


class StageWriter:
    """A staged run's folder, written stage by stage: each stage's data files as it ends, its figures in
    a forked child process while the next stages simulate (a thread would share the GIL and slow the
    next stage's simulation markedly), then, in :meth:`finish`, the top-level figures while the
    children finish, each stage's metrics (after its figures: the marker of a complete stage folder) and
    the top level. Off Linux the figures are drawn in line."""

    def __init__(self, scenario, tmp: Path, figures: bool = True):
        self.scenario, self.tmp, self.figures = scenario, Path(tmp), figures
        self._children = []  # (process, stage name)

    def stage_done(self, name: str, result: RunResult) -> None:
        sub = self.tmp / name
        sub.mkdir(exist_ok=True)  # may hold the stage's log.mcap already
        write_data(result, sub)
        if not self.figures:
            return
        if _fork_context() is None:
            write_figures(result, sub)
            return
        # not waiting for the previous stage's child: a stage shorter than its figures would otherwise
        # wait for them; the simulation keeps its core either way
        self._children.append((_start_figures_child(result, sub, None, f"rigsim-figures-{name}"), name))

    def _wait(self) -> None:
        children, self._children = self._children, []
        failed = _joined(children)
        if failed:
            raise OSError(f"the figures of stage {', '.join(failed)} failed (the traceback above)")

    def finish(self, results) -> dict:
        from rigsim.simulation.stages import stage_metrics  # MuJoCo, numba, scipy: loaded only where needed

        try:
            if self.figures:  # drawn here while the last stages' children finish
                from rigsim.outputs.figures import stages_force_fight  # MuJoCo, matplotlib: loaded only where needed

                classes = {type(c): None for _, r in results for c in r.controllers}
                for cls in classes:
                    cls.stage_figures(results, self.tmp)
                stages_force_fight(results, self.tmp / "stages_force_fight.png")
            self._wait()
        finally:
            self.close()
        for name, r in results:
            write_metrics(r, self.tmp / name)
        (self.tmp / "scenario.toml").write_text(to_toml(self_contained(self.scenario.to_dict(), self.tmp)))
        metrics = stage_metrics(results)
        _write_schema(self.scenario, self.tmp)
        (self.tmp / "metrics.json").write_text(json.dumps(strict_json_values(metrics), indent=2, sort_keys=True,
                                                          allow_nan=False) + "\n")
        return metrics

    def close(self) -> None:
        """Stop the figure children still drawing (the run is abandoned, or it is done)."""
        while self._children:
            proc, _ = self._children.pop()
            if proc.is_alive():
                proc.terminate()
            proc.join()


def write_stages(scenario, results, tmp: Path, figures: bool = True) -> dict:
    """A staged run: one complete run folder per stage, then the top-level scenario, figures, metrics."""
    w = StageWriter(scenario, tmp, figures)
    for name, r in results:
        w.stage_done(name, r)
    return w.finish(results)
