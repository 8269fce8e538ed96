"""The ``rigsim`` command: a thin layer over the library (rigsim.run, rigsim.load_scenario, ...).

Exit codes: :data:`rigsim.base.errors.EXIT_CODES` (every command's ``--help`` shows them). The listing
commands print for people in the terminal's width (80 columns when it is not a terminal and ``COLUMNS``
is unset) and, with ``--json``, for scripts: one JSON document with the full texts, of the schema
``rigsim/data/schemas/<command>.schema.json``.
"""

from __future__ import annotations

import datetime as _dt
import errno
import re
import select
import sys
import tempfile
import textwrap
import time
import traceback
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional
import json
import os

import typer
import typer.core
import typer.exceptions
from rich import box
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.markup import escape
from rich.table import Table
import numpy as np

from rigsim.base import errors
from rigsim.base.plugins import DESIGN_GROUP, entry_point
from rigsim.outputs.export import FORMATS, export
from rigsim.outputs.figure_output import FIGURE_FORMATS, set_output
from rigsim import __version__
from rigsim.apps.compare import load_measured, parse_map, write
from rigsim.apps import examples
from rigsim.apps.sweep import LocalExecutor, RayExecutor, SweepRunner, load_sweep, shipped_sweeps
from rigsim.blocks import beam
from rigsim.outputs import runfolder
from rigsim.simulation.metrics import metric_catalogue, metrics_schema, warnings_of
from rigsim.simulation.fault_metrics import fault_summary
from rigsim.simulation.registry import summary_clauses
from rigsim.simulation.scenario import default_scenario, load_scenario, scenario_from_dict, shipped_scenarios

HELP_WIDTH = 80  # the exit codes' epilog is wrapped for it (click wraps the rest of the help itself)


def exit_codes_epilog(width: int = HELP_WIDTH) -> str:
    """The exit codes of :data:`rigsim.base.errors.EXIT_CODES` as a ``--help`` epilog (``\\b``: click keeps
    its lines as they are)."""
    lines = ["\b", "Exit codes:"]
    for code, meaning in errors.EXIT_CODES.items():
        lines += textwrap.wrap(meaning, width - 2, initial_indent=f"  {code:<4d} ", subsequent_indent=" " * 7,
                               break_on_hyphens=False, break_long_words=False)
    return "\n".join(lines)


def _output_closed() -> bool:
    """The reader of this process's stdout (or stderr) has gone (``rigsim signals | head``): its pipe says so."""
    try:
        poll = select.poll()
        for stream in (sys.stdout, sys.stderr):
            poll.register(stream.fileno(), select.POLLOUT)
        return any(events & select.POLLERR for _, events in poll.poll(0))
    except (AttributeError, OSError, ValueError):  # not a file (a test's runner), or no poll (Windows)
        return False


class Commands(typer.core.TyperGroup):
    """rigsim's commands: the exit codes in every command's ``--help``, a closed output pipe ends a
    command with exit 0 (:data:`rigsim.base.errors.EXIT_OK`), not click's exit 1, and an exception no
    command has a message for is two lines and a file (:func:`_internal_error`, exit 70), not a traceback."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        epilog = exit_codes_epilog()
        todo = [self]
        while todo:  # the subcommands' subcommands too (rigsim examples copy)
            cmd = todo.pop()
            cmd.epilog = cmd.epilog or epilog
            todo += list(getattr(cmd, "commands", {}).values())

    def invoke(self, ctx):
        try:
            try:
                return super().invoke(ctx)
            finally:
                sys.stdout.flush()  # what is left in the buffer meets a closed pipe here, not at the exit
        except OSError as exc:
            if exc.errno != errno.EPIPE or not _output_closed():
                _internal_error(exc)
            devnull = os.open(os.devnull, os.O_WRONLY)  # the rest of the output, and the flush at the exit
            for stream in (sys.stdout, sys.stderr):
                try:
                    os.dup2(devnull, stream.fileno())
                except (OSError, ValueError):
                    pass
            raise typer.Exit(errors.EXIT_OK) from None
        except _COMMAND_LINE_EXITS:  # the command line's own: usage errors, exits, aborts
            raise
        except Exception as exc:  # the one barrier: what rigsim did not foresee is a bug, said in two lines
            _internal_error(exc)


# typer's own (its click is vendored): exits, aborts, usage errors and bad parameters
_COMMAND_LINE_EXITS = (typer.Exit, typer.Abort, typer.exceptions.TyperException)


def _internal_error(exc: BaseException):
    """Report an exception rigsim has no message for: its type and text, and the file its traceback is
    written to; exit :data:`rigsim.base.errors.EXIT_BUG`."""
    where = "(the traceback could not be written)"
    try:
        fd, path = tempfile.mkstemp(prefix="rigsim-crash-", suffix=".txt")
        with os.fdopen(fd, "w") as f:
            f.write(f"rigsim {__version__}, {' '.join(sys.argv)}\n\n")
            f.write("".join(traceback.format_exception(exc)))
        where = f"the traceback is in {path}"
    except OSError:
        pass
    text = " ".join(str(exc).split())
    if len(text) > 300:
        text = text[:300] + " ..."
    console.print(escape(f"rigsim: internal error, {type(exc).__name__}: {text}\n{where} (please report it with "
                         "that file)"), soft_wrap=True)
    raise typer.Exit(errors.EXIT_BUG) from None


class Out(Console):
    """A rich console whose closed pipe is the command's to handle (:class:`Commands`: exit 0), not rich's
    exit 1."""

    def on_broken_pipe(self) -> None:
        self.quiet = True
        raise BrokenPipeError(errno.EPIPE, "the output's reader has gone")


app = typer.Typer(cls=Commands, add_completion=True, no_args_is_help=True,
                  rich_markup_mode=None,  # help texts hold [[tables]], [s]
                  context_settings={"help_option_names": ["-h", "--help"]},  # -h on every command
                  help="rigsim: simulator of an EMA force-fight test rig (two EMAs on an aileron, or up to four).")
console = Out(stderr=True)
DESIGN = "feedback"  # what ``rigsim design`` runs: the design registered under this name, on that controller table


class Engine(str, Enum):
    """Where a sweep's points run."""

    local = "local"
    ray = "ray"


def out_console() -> Out:
    """The console of a command's human output, made when it prints: its width is the terminal's, or
    ``COLUMNS``, or 80 (rich's rules), as they are then."""
    return Out()


def width() -> int:
    """The columns a command's human output fits in: :func:`out_console`'s."""
    return out_console().width


MIN_TEXT = 30  # a table's text column beside the others needs at least this many columns, else it goes below


def table_lines(header: list[str], rows: list[list[str]], columns: int, right: tuple[int, ...] = ()) -> list[str]:
    """Rows of short columns and a last column of text, in ``columns`` columns: the text beside the others,
    wrapped, when at least :data:`MIN_TEXT` columns are left for it, else below its row, indented and
    wrapped. The short columns are never cut (a name stays whole and greppable); ``right``: the columns
    aligned right."""
    n = len(header) - 1
    widths = [max(len(r[i]) for r in (header, *rows)) for i in range(n)]

    def fixed(r):
        return "  ".join(r[i].rjust(widths[i]) if i in right else r[i].ljust(widths[i]) for i in range(n)) + "  "

    beside = columns - (sum(widths) + 2 * n)
    out = []
    for r in (header, *rows):
        if beside >= MIN_TEXT:
            text = textwrap.wrap(r[-1], beside, break_on_hyphens=False, break_long_words=False) or [""]
            out.append((fixed(r) + text[0]).rstrip())
            out += [" " * (columns - beside) + t for t in text[1:]]
        else:
            out.append(fixed(r).rstrip())
            out += textwrap.wrap(r[-1], columns, initial_indent="    ", subsequent_indent="    ",
                                 break_on_hyphens=False, break_long_words=False)
    return out


def wrapped(line: str, columns: int, indent: str = "  ", first: str = "") -> list[str]:
    """A line of prose in ``columns`` columns, begun with ``first`` and continued with ``indent``; a word
    longer than a line (a path) is kept whole."""
    return textwrap.wrap(line, columns, initial_indent=first, subsequent_indent=indent,
                         break_on_hyphens=False, break_long_words=False) or [first.rstrip()]


def echo_json(document) -> None:
    """A ``--json`` answer: one JSON document (the schema of the command's, rigsim/data/schemas)."""
    typer.echo(json.dumps(document, indent=1))


JsonOpt = Annotated[bool, typer.Option("--json", help="print one JSON document for scripts, with the full texts "
                                                      "(its schema: rigsim/data/schemas/COMMAND.schema.json)")]


def _version(value: bool) -> None:
    if value:
        typer.echo(f"rigsim {__version__}")
        raise typer.Exit()


@app.callback()
def _main(version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                                help="print the version and exit")] = False) -> None:
    """rigsim: simulator of an EMA force-fight test rig (two EMAs on an aileron, or up to four)."""


ControllerPath = Annotated[Optional[list[Path]], typer.Option(
    "--controller-path", help="a folder to import user controllers ([[controllers.custom]] object = 'module:object') from")]


FigureFormat = Enum("FigureFormat", {f: f for f in FIGURE_FORMATS}, type=str)  # shown in --help
FigureFormatOpt = Annotated[FigureFormat, typer.Option("--figure-format", help="figures as PNG (raster, --figure-dpi), "
                                                                               "SVG or PDF (vector)")]
FigureDpiOpt = Annotated[int, typer.Option("--figure-dpi", min=50, max=1200, help="PNG resolution [dots per inch]")]


def _figure_output(fmt, dpi: int) -> None:
    """Every figure this command writes in that format (rigsim.outputs.figure_output.set_output; the figure children
    of a staged run inherit it)."""
    set_output(fmt.value, dpi)


def _add_controller_path(paths) -> None:
    """Folders a scenario's user controllers import from: first on sys.path, and on PYTHONPATH for the
    sweep workers started after this."""
    for p in reversed([str(Path(p).resolve()) for p in paths or []]):
        if not Path(p).is_dir():
            _fail(errors.ScenarioError(f"--controller-path {p}: not a folder"))
        sys.path.insert(0, p)
        os.environ["PYTHONPATH"] = os.pathsep.join([p] + [x for x in [os.environ.get("PYTHONPATH")] if x])


def _notice(message: str) -> None:
    console.print(f"[yellow]note[/]: {message}", highlight=False)


def _fail(exc: errors.RigsimError) -> None:
    typer.echo(f"error: {exc}", err=True)  # not wrapped: messages carry file names and fields
    raise typer.Exit(exc.exit_code)


def _complete_scenarios(incomplete: str) -> list[str]:
    """Shell completion: the shipped scenarios (a path completes as a file: the script's -o default)."""
    return [n for n in shipped_scenarios() if n.startswith(incomplete)]


def _complete_sweeps(incomplete: str) -> list[str]:
    return [n for n in shipped_sweeps() if n.startswith(incomplete)]


@app.command("run")
def run_cmd(
    scenario: Annotated[str, typer.Argument(help="scenario file, or the name of a shipped scenario",
                                            autocompletion=_complete_scenarios)],
    out: Annotated[Optional[Path], typer.Option("--out", help="run folder (default runs/NAME-TIMESTAMP)")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="override a field: key=value (dotted keys)")] = None,
    force: Annotated[bool, typer.Option("--force", help="overwrite an existing run folder")] = False,
    figures: Annotated[bool, typer.Option("--figures/--no-figures", help="write figures (--figure-format)")] = True,
    rerun: Annotated[bool, typer.Option("--rerun", help="stream live into a spawned Rerun viewer")] = False,
    rerun_addr: Annotated[Optional[str], typer.Option("--rerun-addr", help="stream live into a running viewer (rerun+http://HOST:9876/proxy)")] = None,
    rerun_save: Annotated[Optional[Path], typer.Option("--rerun-save", help="stream into a Rerun recording file (.rrd), headless")] = None,
    rerun_bind: Annotated[str, typer.Option("--rerun-bind", help="address the spawned viewer listens on (0.0.0.0: every interface)")] = "127.0.0.1",
    figure_format: FigureFormatOpt = FigureFormat["png"],
    figure_dpi: FigureDpiOpt = 200,
    controller_path: ControllerPath = None,
) -> None:
    """Run a scenario and write one run folder (scenario, parameters, MJCF, log.mcap, signals, metrics, figures)."""
    _add_controller_path(controller_path)
    _figure_output(figure_format, figure_dpi)
    try:
        sc = load_scenario(scenario, set_ or [])
        if rerun:  # a spawned viewer without a display: refused now, not after the model build
            from rigsim.outputs.viewer import require_display, spawns_viewer  # MuJoCo: loaded only where needed

            if spawns_viewer(rerun_save, rerun_addr, rerun):
                require_display()
        # the simulator (MuJoCo, numba: the slow imports) only once the scenario is valid: bad input is
        # refused without paying for them
        from rigsim.simulation.simulator import Simulator  # MuJoCo, numba, scipy: loaded only where needed

        if out is None:
            # the scenario's name, made a safe folder name (it may hold '/', '..')
            safe = re.sub(r"[^A-Za-z0-9_.-]", "_", sc.name).lstrip(".") or "run"
            out = Path("runs") / f"{safe}-{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}"
        if sc.stages:
            lines = _run_stages(sc, out, force, figures, rerun, rerun_addr, rerun_save, rerun_bind)
        else:
            sim = Simulator(sc)
            _duration_notice(sim)
            result = _run_single(sim, out, force, figures, rerun, rerun_addr, rerun_save, rerun_bind)
            lines = [_summary(sc.name, result.metrics, len(sc.faults))]
            if result.status == "interrupted":
                for line in lines:
                    typer.echo(line)
                console.print(f"[yellow]interrupted at t = {result.metrics['duration_s']:.3f} s[/]: run folder "
                              f"{out} kept, status 'interrupted' in metrics.json and log.mcap")
                raise typer.Exit(errors.EXIT_INTERRUPTED)
    except errors.RigsimError as exc:
        _fail(exc)
    except OSError as exc:  # a full disk, a read-only folder: said; nothing half-written is left
        _fail(errors.OutputError.from_os_error(exc, f"the run folder {out}"))
    except KeyboardInterrupt:
        console.print("[yellow]interrupted[/]")
        raise typer.Exit(errors.EXIT_INTERRUPTED)
    for line in lines:
        typer.echo(line)
    typer.echo(f"-> {out}")


def _run_single(sim, out: Path, force: bool, figures: bool, rerun, rerun_addr, rerun_save, rerun_bind):
    """One scenario into one run folder (:func:`rigsim.outputs.runfolder.lifecycle`); a diverged run is
    kept up to the divergence, marked "diverged"."""
    sc = sim.scenario
    with runfolder.lifecycle(out, force, notify=_notice) as folder:
        sinks = _sinks(sim, folder.path / "log.mcap", rerun, rerun_addr, rerun_save, sc.name, rerun_bind)
        try:
            with _progress(sc, sim) as bar:
                task = bar.add_task(sc.name, total=sc.duration_s)
                result = sim.run(progress=lambda t, w: bar.update(task, completed=min(t, sc.duration_s)), sinks=sinks)
        except errors.DivergenceError as exc:
            if getattr(exc, "result", None) is not None:
                try:  # keep what ran, clearly marked: the log and signals up to the divergence, status "diverged"
                    runfolder.write(exc.result, folder.path, figures=figures)
                    folder.keep()
                    console.print(f"[red]diverged[/]: run folder {out} kept up to the divergence, status 'diverged' "
                                  "in metrics.json and log.mcap")
                except OSError as write_error:  # say why nothing is kept, then the divergence itself
                    console.print(f"[red]diverged[/]: the run folder {out} could not be written "
                                  f"({write_error.strerror or write_error}); nothing kept")
            raise
        runfolder.write(result, folder.path, figures=figures)
    return result


def _duration_notice(sim, what: str = "") -> None:
    """Say before a long run (or stage) how long it will take, at an assumed 4-7 µs a physics step with the
    drivetrain friction on (bench/step_cost.py measures a machine's own cost; README Performance)."""
    lo, hi = sim.n_steps * 4e-6 / 60, sim.n_steps * 7e-6 / 60
    if lo > 10:
        _notice(f"{what}{sim.n_steps:.3g} physics steps of {sim.dt:g} s: about {lo:.0f}-{hi:.0f} min of wall time "
                f"(Ctrl-C stops it and keeps what ran)")


def _compile_notice(scenario, sim=None) -> None:
    """Said before a run whose compiled loop is not on disk; ``sim``: the built run, which also knows
    user controllers' kernels (a scenario alone does not)."""
    from rigsim.simulation.simulator import loop_cached  # MuJoCo, numba, scipy: loaded only where needed

    if not (sim.loop_cached() if sim is not None else loop_cached(scenario)):
        from rigsim.engine.kernel_cache import why_not_used  # numba, scipy: loaded only where needed

        why = why_not_used() or "it holds the shipped controller sets only"
        console.print(f"compiling the rig loop (numba; once per controller set and change of its code: a few seconds"
                      f"; the compiled loop shipped with rigsim is not used: {why})")


def _progress(scenario, sim=None) -> Progress:
    _compile_notice(scenario, sim)
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                    TextColumn("sim {task.completed:.2f}/{task.total:.2f} s"), TextColumn("wall"),
                    TimeElapsedColumn(), console=console, transient=False)


def _summary(name: str, m: dict, n_faults: int = 0) -> str:
    """A run's result in a few lines of the terminal's width: one clause a line when they do not fit in one."""
    clauses = [f"{name}: force fight RMS {m['force_fight_rms_N']:.1f} N, peak {m['force_fight_max_abs_N']:.1f} N",
               f"{m['duration_s']:.2f} s simulated in {m['wall_time_s']:.2f} s ({m['real_time_factor']:.1f}x real time)",
               *summary_clauses(m), *fault_summary(m, n_faults)]
    columns = width()
    one = ", ".join(clauses[:2]) + "".join(f"; {c}" for c in clauses[2:])
    lines = [one] if len(one) <= columns else wrapped(clauses[0], columns)
    if len(one) > columns:
        for c in clauses[1:]:
            lines += wrapped(c, columns, "    ", first="  ")
    for w in warnings_of(m):  # an unsafe design is said where the result is
        lines += wrapped(f"warning: {w}", columns, "    ", first="  ")
    return "\n".join(lines)


def _sinks(sim, log_path: Path, rerun: bool, rerun_addr, rerun_save, rec_name: str, bind: str = "127.0.0.1") -> list:
    from rigsim.outputs.mcaplog import open_run_log  # mcap: loaded only where needed

    sinks = [open_run_log(log_path, sim)]
    if rerun or rerun_addr or rerun_save:
        from rigsim.outputs.viewer import open_recording, sink_for_simulator  # MuJoCo: loaded only where needed

        rec = open_recording(rec_name, save=str(rerun_save) if rerun_save else None, addr=rerun_addr, spawn=rerun,
                             bind=bind)
        sinks.append(sink_for_simulator(sim, rec))
    return sinks


def _run_stages(sc, out: Path, force: bool, figures: bool, rerun=False, rerun_addr=None, rerun_save=None,
                rerun_bind="127.0.0.1") -> list[str]:
    """A staged scenario: every stage in one run folder (written to a temporary name, renamed at the end).
    Each stage has its own log.mcap and, when asked, its own Rerun recording (FILE-STAGE.rrd)."""
    from rigsim.simulation.stages import run_stages  # MuJoCo, numba, scipy: loaded only where needed

    writer = None  # closed before a discarded folder goes: no figure child left drawing into it
    with runfolder.lifecycle(out, force, notify=_notice, on_error=lambda: writer and writer.close()) as folder:
        tmp = folder.path

        def sinks_for(i, name, sim):
            _duration_notice(sim, f"stage {name}: ")
            (tmp / name).mkdir(exist_ok=True)
            save = rerun_save.with_name(f"{rerun_save.stem}-{name}{rerun_save.suffix}") if rerun_save else None
            return _sinks(sim, tmp / name / "log.mcap", rerun, rerun_addr, save, f"{sc.name}/{name}", rerun_bind)

        # each stage's data files as it ends, its figures drawn while the next stage simulates
        writer = runfolder.StageWriter(sc, tmp, figures=figures)
        try:
            with _progress(sc.stage_scenario(0)) as bar:
                tasks = [bar.add_task(f"{sc.name}/{st.name}", total=sc.stage_scenario(i).duration_s)
                         for i, st in enumerate(sc.stages)]
                results = run_stages(sc, progress=lambda i, n, t, w: bar.update(tasks[i], completed=t),
                                     sinks_for=sinks_for, on_stage=writer.stage_done)
        except errors.DivergenceError as exc:
            # keep what ran, clearly marked: the stages before, the diverged stage up to the divergence
            kept = getattr(exc, "stage_results", None)
            try:
                if not kept:
                    raise OSError("no stage ran")
                writer.finish(kept)
                folder.keep()
                console.print(f"[red]diverged[/] in stage {exc.stage}: run folder {out} kept with the stages run so "
                              "far, status 'diverged' in metrics.json and the stage's log.mcap")
            except OSError as write_error:
                console.print(f"[red]diverged[/]: the run folder {out} could not be written "
                              f"({write_error.strerror or write_error}); nothing kept")
            raise
        writer.finish(results)
    lines = [_summary(r.scenario.name, r.metrics, len(r.scenario.faults)) for _, r in results]
    if results and results[-1][1].status == "interrupted":
        for line in lines:
            typer.echo(line)
        done = len(results)
        console.print(f"[yellow]interrupted[/] in stage {done} of {len(sc.stages)} ({results[-1][0]}): run folder "
                      f"{out} kept with the stages run so far, status 'interrupted' in metrics.json")
        raise typer.Exit(errors.EXIT_INTERRUPTED)
    return lines


@app.command("sweep")
def sweep_cmd(
    sweep: Annotated[str, typer.Argument(help="sweep file, or the name of a shipped one (scenarios/sweeps)",
                                         autocompletion=_complete_sweeps)],
    out: Annotated[Path, typer.Option("--out", help="sweep folder; re-running into it resumes")],
    workers: Annotated[Optional[int], typer.Option("--workers", min=1, help="parallel points (default: one per core)")] = None,
    engine: Annotated[Engine, typer.Option("--engine", help="local (worker processes) or ray")] = Engine.local,
    address: Annotated[Optional[str], typer.Option("--address", help="Ray cluster address (default: a local Ray runtime)")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="override a field of the sweep file: key=value")] = None,
    figures: Annotated[bool, typer.Option("--figures/--no-figures", help="summary figures of the table")] = True,
    figure_format: FigureFormatOpt = FigureFormat["png"],
    figure_dpi: FigureDpiOpt = 200,
    controller_path: ControllerPath = None,
) -> None:
    """Run every point of a sweep headless and write one table (results.csv, results.parquet)."""
    _add_controller_path(controller_path)
    _figure_output(figure_format, figure_dpi)
    try:
        sw = load_sweep(sweep, set_ or [])
        runner = SweepRunner(sw, out)
        executor = LocalExecutor(workers) if engine is Engine.local else RayExecutor(address, workers)
        if len(sw):  # the workers' server (or each Ray worker) compiles before the first point

            _compile_notice(scenario_from_dict(sw.scenarios[0]))
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"),
                      TimeElapsedColumn(), console=console) as bar:
            task = bar.add_task(sw.spec.name, total=len(sw), info="")

            def progress(st):
                elapsed = time.perf_counter() - st["t0"]
                ran = st["done"] - st["skipped"]
                eta = elapsed / ran * st["remaining"] if ran else float("nan")
                bar.update(task, completed=st["done"], info=f"done {st['done']}, failed {st['failed']}, "
                           f"remaining {st['remaining']}, ~{eta:.0f} s left")

            bar.update(task, completed=0)
            rows = runner.run(executor, progress=progress)
        if figures:
            runner.write_figures(rows)
    except errors.RigsimError as exc:
        _fail(exc)
    except OSError as exc:  # every file of a sweep is written whole or not at all: the finished points stay
        _fail(errors.OutputError(f"cannot write the sweep folder {out}: {errors.OutputError.reason(exc)}; the "
                                 "finished points are kept: run the same command to resume once it is fixed"))
    except KeyboardInterrupt:
        console.print(f"[yellow]interrupted[/]: finished points are kept in {out}; run the same command to resume")
        raise typer.Exit(errors.EXIT_INTERRUPTED)
    failed = [r for r in rows if r["status"] != "completed"]
    retried = [r for r in rows if r.get("retried")]
    columns = width()
    for line in wrapped(f"{sw.spec.name}: {len(rows)} points, {len(failed)} failed"
                        + (f", {len(retried)} run again after a worker process died (column 'retried')" if retried else "")
                        + f" -> {out / 'results.csv'}", columns):
        typer.echo(line)
    for r in failed:
        for line in wrapped(f"point {r['point']}: {r['status']}: {r['error']}", columns, "    ", first="  "):
            typer.echo(line)


@app.command("replay")
def replay_cmd(
    log: Annotated[Path, typer.Argument(help="a run's log.mcap (finished, or recovered from a killed run)")],
    save: Annotated[Optional[Path], typer.Option("--save", help="write a Rerun recording (.rrd) instead of opening a viewer")] = None,
    addr: Annotated[Optional[str], typer.Option("--addr", help="send to a running viewer (rerun+http://HOST:9876/proxy)")] = None,
    exaggeration: Annotated[float, typer.Option("--exaggeration", help="factor on the housings' micrometre motions in 3D")] = 1000.0,
    bind: Annotated[str, typer.Option("--bind", help="address the spawned viewer listens on (0.0.0.0: every interface)")] = "127.0.0.1",
) -> None:
    """Replay a logged run into the Rerun viewer (3D rig, time series, GRNN weights and surface)."""
    from rigsim.outputs.viewer import replay, require_display, spawns_viewer  # MuJoCo: loaded only where needed

    if not log.exists():
        _fail(errors.ScenarioError(f"{log}: no such file"))
    try:
        spawn = spawns_viewer(save, addr, True)
        if spawn:  # refused now, not after reading the log and building the model
            require_display()
        counts = replay(log, save=str(save) if save else None, addr=addr, spawn=spawn,
                        exaggeration=exaggeration, bind=bind)
    except ValueError as exc:
        _fail(errors.ScenarioError(str(exc)))
    n = max(counts.values()) if counts else 0
    typer.echo(f"replayed {len(counts)} series, {n} samples each" + (f" -> {save}" if save else ""))


@app.command("inspect")
def inspect_cmd(log: Annotated[Path, typer.Argument(help="a log.mcap, finished or cut short (killed run)")],
                json_: JsonOpt = False) -> None:
    """Read a log.mcap (recovering a killed run's up to its last flush): status, channels, sample counts."""
    from rigsim.outputs.mcaplog import read_log  # mcap: loaded only where needed

    if not log.exists():
        _fail(errors.ScenarioError(f"{log}: no such file"))
    try:
        d = read_log(log)
    except errors.RigsimError as exc:
        _fail(exc)
    run_status = d["metadata"].get("run_status", {}).get("status")
    channels = []
    for topic, cols in d["topics"].items():
        t = cols["log_time_ns"] * 1e-9
        channels.append({"topic": topic, "messages": len(t), "first_s": float(t[0]) if len(t) else None,
                         "last_s": float(t[-1]) if len(t) else None,
                         "fields": [c for c in cols if c != "log_time_ns"], "schema": None})
    for topic, o in d["other_topics"].items():  # the Foxglove scene: whole messages of a well-known schema
        t = [v * 1e-9 for v in o["log_time_ns"]]
        channels.append({"topic": topic, "messages": len(t), "first_s": t[0] if t else None,
                         "last_s": t[-1] if t else None, "fields": None, "schema": o["schema"]})
    if json_:
        echo_json({"log": str(log), "complete": bool(d["complete"]), "corrupted": d.get("corrupted") or None,
                   "status": run_status, "metadata": d["metadata"], "channels": channels,
                   "attachments": list(d["attachments"])})
        if d.get("corrupted"):
            raise typer.Exit(errors.EXIT_BAD_INPUT)
        return
    columns = width()
    if d.get("corrupted"):
        typer.echo(f"{log}: CORRUPTED ({d['corrupted']}); read up to the damaged chunk", err=True)
    status = run_status or "no status record: the run did not finish"
    for line in wrapped(f"{log}: {'complete' if d['complete'] else 'INCOMPLETE (read up to the last flushed chunk)'}; "
                        f"status: {status}", columns, "  "):
        typer.echo(line)
    meta = d["metadata"].get("rigsim", {})
    if meta:
        typer.echo(f"  rigsim {meta.get('version')} (git {meta.get('git_revision', '?')[:12]}), seed {meta.get('seed')}")
    table = Table("channel", "messages", escape("first [s]"), escape("last [s]"), "fields or schema")
    for c in channels:
        table.add_row(c["topic"], str(c["messages"]), "-" if c["first_s"] is None else f"{c['first_s']:.4f}",
                      "-" if c["last_s"] is None else f"{c['last_s']:.4f}",
                      str(len(c["fields"])) if c["fields"] is not None else c["schema"])
    out_console().print(table)
    if d["attachments"]:
        for line in wrapped("attachments: " + ", ".join(d["attachments"]), columns, "    ", first="  "):
            typer.echo(line)
    if d.get("corrupted"):  # what could be read is shown; the file itself is bad input
        raise typer.Exit(errors.EXIT_BAD_INPUT)


ExportFormat = Enum("ExportFormat", {f: f for f in FORMATS}, type=str)  # rigsim.outputs.export.FORMATS, shown in --help


@app.command("export")
def export_cmd(
    run: Annotated[Path, typer.Argument(help="a run folder (a staged run: one file per stage)")],
    format_: Annotated[ExportFormat, typer.Option("--format", help="mat (MATLAB), h5 (HDF5), csv or parquet")] = ExportFormat["mat"],
    out: Annotated[Optional[Path], typer.Option("--out", help="the file (one run) or a folder for the files; "
                                                              "default: run.<format> in each run folder")] = None,
    force: Annotated[bool, typer.Option("--force", help="replace files that exist")] = False,
) -> None:
    """A run's signals with their units and descriptions, its series, scenario, rig and metrics, as a
    MATLAB .mat, HDF5, CSV or Parquet file."""
    try:
        for path in export(run, format_.value, out, force=force):
            typer.echo(f"-> {path}")
    except errors.RigsimError as exc:
        _fail(exc)


@app.command("compare")
def compare_cmd(
    run: Annotated[Path, typer.Argument(help="a run folder (one run, or one stage of a staged run)")],
    measured: Annotated[Path, typer.Argument(help="measured rig data: CSV with a header row, or MAT")],
    map_: Annotated[Optional[list[str]], typer.Option("--map", help="SIGNAL=COLUMN: which column is which rigsim "
                                                                     "signal (time_s=t for the time); repeat")] = None,
    fit: Annotated[str, typer.Option("--fit", help="the attachment whose stiffness scale a chirp's response is "
                                                   "fitted with: surface or structure")] = "surface",
    out: Annotated[Optional[Path], typer.Option("--out", help="folder for comparison.json and figures "
                                                              "(default: RUN-vs-MEASURED beside the run)")] = None,
    figures: Annotated[bool, typer.Option("--figures/--no-figures", help="write figures")] = True,
    figure_format: FigureFormatOpt = FigureFormat["png"],
    figure_dpi: FigureDpiOpt = 200,
    force: Annotated[bool, typer.Option("--force", help="overwrite an existing folder")] = False,
) -> None:
    """Compare a run with measured rig data: align in time, overlay, differences; for a chirp the measured
    frequency response beside the simulated one and the model, and the attachment stiffness it implies."""
    _figure_output(figure_format, figure_dpi)
    try:
        if not (run / "signals.npz").is_file():
            raise errors.ScenarioError(f"{run}: not a run folder with signals.npz (for a staged run, give one "
                                       "stage's folder)")

        with np.load(run / "signals.npz") as z:
            known = tuple(z.files)
        data = load_measured(measured, parse_map(map_ or []), known)
        dest = out or run.parent / f"{run.name}-vs-{measured.stem}"
        res = write(run, data, dest, attachment=fit, figures=figures, force=force, notify=_notice)
    except errors.RigsimError as exc:
        _fail(exc)
    except OSError as exc:
        _fail(errors.OutputError.from_os_error(exc, "the comparison folder"))
    lines = []
    lines.append(f"aligned on {res['aligned_on']}: measured lags the run by {res['lag_s'] * 1e3:.2f} ms")
    for name, r in res["signals"].items():
        lines.append(f"  {name}: RMS difference {r['rms_difference']:.4g} {r['unit']} "
                     f"({100 * r['rms_difference_relative']:.1f} % of the simulated RMS), correlation {r['correlation']:.4f}")
    fr = res.get("frequency_response")
    if fr:
        lines.append(f"  frequency response {fr['output']}/ΔF*: -3 dB bandwidth measured {fr['bandwidth_3db_measured_Hz']:.2f} Hz, "
                     f"simulated {fr['bandwidth_3db_simulated_Hz']:.2f} Hz, model {fr['bandwidth_3db_model_Hz']:.2f} Hz; "
                     f"max deviation from the simulated {fr['max_deviation_measured_vs_simulated_dB']:.2f} dB")
        lines.append(f"  the measured response implies the {fr['fit']['parameter']} × {fr['fit']['scale']:.4f} "
                     f"({fr['fit']['stiffness_N_per_m']:.4g} N/m)")
    for line in lines:
        for part in wrapped(line, width(), " " * (len(line) - len(line.lstrip()) + 2)):
            typer.echo(part)
    typer.echo(f"-> {dest}")


@app.command("fmu")
def fmu_cmd(
    scenario: Annotated[str, typer.Argument(help="the scenario the FMU simulates (file or shipped name)",
                                            autocompletion=_complete_scenarios)] = "uncompensated",
    out: Annotated[Path, typer.Option("--out", help="the FMU file (.fmu)")] = Path("rig.fmu"),
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="override a scenario field: key=value")] = None,
    force: Annotated[bool, typer.Option("--force", help="overwrite an existing file")] = False,
) -> None:
    """Export the rig of a scenario as an FMI 2.0 co-simulation FMU (pythonfmu): per-EMA position-reference
    corrections in; load cells, positions and force fight out."""
    from rigsim.apps.fmu import build  # pythonfmu, an optional extra: loaded only for this command

    try:
        if out.exists() and not force:
            raise errors.ScenarioError(f"{out} exists: choose another --out or add --force")
        sc = load_scenario(scenario, set_ or [])
        path = build(sc, out)
    except errors.RigsimError as exc:
        _fail(exc)
    except OSError as exc:
        _fail(errors.OutputError.from_os_error(exc, f"the FMU {out}"))
    typer.echo(f"-> {path}")


@app.command("design")
def design_cmd(
    scenario: Annotated[Optional[str], typer.Argument(help="take rig and feedback weights from this scenario (default rig and weights if omitted)")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="override a scenario field: key=value")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="folder for design.txt, design.json and the figures")] = None,
    force: Annotated[bool, typer.Option("--force", help="overwrite an existing folder")] = False,
    figure_format: FigureFormatOpt = FigureFormat["png"],
    figure_dpi: FigureDpiOpt = 200,
) -> None:
    """Design the force-fight PI (LQ output regulator, Eq. 11-14); print gains, poles, bandwidth, margins."""
    _figure_output(figure_format, figure_dpi)

    try:
        if scenario:
            sc = load_scenario(scenario, set_ or [])
        elif set_:
            raise errors.ScenarioError("--set needs a scenario to override")
        else:
            sc = default_scenario()
        # the design registered as DESIGN, of the controller table of the same name
        design = entry_point(DESIGN_GROUP, DESIGN)(sc.rig_parameters(), sc.controllers.tables()[DESIGN])
        typer.echo(design.text())
        design.check()
        if out is not None:
            with runfolder.lifecycle(out, force, notify=_notice) as folder:
                design.write(folder.path)
            typer.echo(f"-> {out}")
    except errors.RigsimError as exc:
        _fail(exc)


@app.command("list")
def list_cmd(json_: JsonOpt = False) -> None:
    """List the shipped scenarios and sweeps (run them by name: rigsim run NAME, rigsim sweep NAME)."""
    entries = []
    for name in shipped_scenarios():
        entry = {"name": name, "kind": "scenario", "simulated_s": None, "stages": None, "points": None,
                 "description": None, "error": None}
        try:
            sc = load_scenario(name)
            entry.update(kind="staged" if sc.stages else "scenario", description=sc.description)
            if sc.stages:
                entry.update(stages=len(sc.stages),
                             simulated_s=sum(sc.stage_scenario(i).duration_s for i in range(len(sc.stages))))
            else:
                entry.update(simulated_s=sc.duration_s)
        except errors.RigsimError as exc:
            entry["error"] = str(exc)
        entries.append(entry)
    for name in shipped_sweeps():
        entry = {"name": name, "kind": "sweep", "simulated_s": None, "stages": None, "points": None,
                 "description": None, "error": None}
        try:
            sw = load_sweep(name)
            entry.update(points=len(sw), description=sw.spec.description,
                         simulated_s=sw.scenarios[0]["duration_s"] if len(sw) else None)
        except errors.RigsimError as exc:
            entry["error"] = str(exc)
        entries.append(entry)
    if json_:
        echo_json({"entries": entries})
        return
    # the name and size columns never wrap; the description takes what is left of the terminal
    table = Table("name", "kind", escape("simulated [s]"), "description", box=box.SIMPLE_HEAD, pad_edge=False)
    table.columns[0].no_wrap = table.columns[1].no_wrap = table.columns[2].no_wrap = True
    for e in entries:
        if e["error"] is not None:
            size = "-"
        elif e["kind"] == "sweep":  # points x the simulated time of each
            size = f"{e['points']} x {e['simulated_s']:g}" if e["points"] else "0"
        else:
            size = f"{e['simulated_s']:g}" + (f" in {e['stages']}" if e["stages"] else "")
        text = f"[red]invalid: {escape(e['error'])}[/]" if e["error"] is not None else escape(e["description"])
        table.add_row(e["name"], e["kind"], size, text)
    out_console().print(table)


@app.command("signals")
def signals_cmd(
    scenario: Annotated[str, typer.Argument(help="the scenario whose run to describe (its EMAs and controllers)",
                                            autocompletion=_complete_scenarios)] = "uncompensated",
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="override a scenario field: key=value")] = None,
    controller_path: ControllerPath = None,
    json_: JsonOpt = False,
) -> None:
    """The signal catalogue of a run, from the one signal table: name, unit, rate, block, description."""
    from rigsim.simulation.simulator import Simulator  # MuJoCo, numba, scipy: loaded only where needed

    _add_controller_path(controller_path)
    try:
        sc = load_scenario(scenario, set_ or [])
        if sc.stages:
            sc = sc.stage_scenario(len(sc.stages) - 1)
        rows = Simulator(sc).signal_catalogue()
    except errors.RigsimError as exc:
        _fail(exc)
    if json_:
        echo_json({"scenario": sc.name, "signals": [{k: r[k] for k in ("name", "unit", "rate_Hz", "block",
                                                                        "description")} for r in rows]})
        return
    # one line a signal (the description beside it or below it): greppable, and names are never cut
    for line in table_lines(["signal", "unit", "rate", "block", "description"],
                            [[r["name"], r["unit"], f"{r['rate_Hz']:g} Hz", r["block"], r["description"]]
                             for r in rows], width(), right=(2,)):
        typer.echo(line)


@app.command("metrics")
def metrics_cmd(
    scenario: Annotated[str, typer.Argument(help="the scenario whose metrics.json to describe",
                                            autocompletion=_complete_scenarios)] = "uncompensated",
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="override a scenario field: key=value")] = None,
    json_schema: Annotated[bool, typer.Option("--json-schema", help="print the JSON Schema of its metrics.json "
                                                                    "(each run folder holds it: metrics.schema.json)")] = False,
    json_: JsonOpt = False,
) -> None:
    """The metrics a run of the scenario writes to metrics.json: name, unit, who computes it, description."""
    try:
        sc = load_scenario(scenario, set_ or [])
        if json_schema:
            typer.echo(json.dumps(metrics_schema(sc), indent=1))
            return
        rows = [m for i in range(max(1, len(sc.stages))) for m in
                metric_catalogue(sc.stage_scenario(i) if sc.stages else sc)]
    except errors.RigsimError as exc:
        _fail(exc)
    rows = list({m.name: m for m in rows}.values())
    if json_:
        echo_json({"scenario": sc.name, "metrics": [{"name": m.name, "unit": m.unit, "block": m.block,
                                                      "description": m.description} for m in rows]})
        return
    for line in table_lines(["metric", "unit", "from", "description"],
                            [[m.name, m.unit or "-", m.block, m.description] for m in rows], width()):
        typer.echo(line)


def derived_quantities(rig) -> list[dict]:
    """What ``rigsim params`` derives from a rig: name, value, unit (SI, as written), how it is derived."""
    from rigsim.model.tuning import design_gains  # numba, scipy: loaded only where needed

    g, ema = design_gains(rig), rig.ema

    def q(name, value, unit, how):
        return {"name": name, "value": float(value), "unit": unit, "description": how}

    out = [q("series_stiffness", rig.series_stiffness_N_per_m, "N/m", "series attachment stiffness "
             "k_s*k_h/(k_s+k_h) (Eq. 10)")]
    for side in ("structure_attachment", "surface_attachment"):
        k = getattr(rig, side).stiffness
        out.append(q(f"{side}.beam_depth", beam.beam_depth_for_stiffness_m(k, beam.STEEL_YOUNGS_MODULUS_PA, 0.3, 0.1),
                     "m", f"{side}: steel beam 300 x 100 mm depth for k (Eq. 16)"))
    out += [q("torque_constant", ema.motor.torque_constant_V_s_per_rad, "V*s/rad", "torque constant k_t = P*psi_PM"),
            q("peak_torque", ema.motor.torque_per_amp_N_m_per_A * ema.motor.current_max_A, "N*m",
              "peak torque 1.5*k_t*I_max"),
            q("ratio", ema.drivetrain.ratio_m_per_rad, "m/rad", "rod travel per motor rad r"),
            q("stall_force", ema.stall_force_N, "N", "ideal stall force"),
            q("motor_speed_max", ema.motor_speed_max_rad_s, "rad/s", "motor speed limit"),
            q("voltage_max", ema.motor.voltage_max_V, "V", "voltage limit V_dc/sqrt(3)"),
            q("electrical_time_constant", ema.motor.electrical_time_constant_s, "s", "electrical time constant L/R"),
            q("K_PC", g.current_p_V_per_A, "V/A", "current loop proportional gain K_PC"),
            q("K_IC", g.current_i_V_per_A_s, "V/(A*s)", "current loop integral gain K_IC"),
            q("K_PS", g.speed_p_A_s_per_rad, "A*s/rad", "speed loop proportional gain K_PS"),
            q("K_IS", g.speed_i_A_per_rad, "A/rad", "speed loop integral gain K_IS"),
            q("K_PP", g.position_p_rad_per_m_s, "(rad/s)/m", "position loop proportional gain K_PP")]
    return out


@app.command("params")
def params_cmd(
    scenario: Annotated[Optional[str], typer.Argument(help="resolve the rig of this scenario (default rig if omitted)",
                                                      autocompletion=_complete_scenarios)] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="override a scenario field: key=value")] = None,
    json_: JsonOpt = False,
) -> None:
    """Print the resolved rig parameter set with units and derived quantities."""
    try:
        if scenario:
            rig = load_scenario(scenario, set_ or []).rig_parameters()
        else:  # the default rig, with the --set of rig.* fields (nothing else means anything here)

            others = [s for s in set_ or [] if not s.strip().startswith("rig.")]
            if others:
                raise errors.ScenarioError(f"--set {others[0]}: without a scenario only rig.* fields can be set")
            rig = default_scenario(set_ or []).rig_parameters()
    except errors.RigsimError as exc:
        _fail(exc)
    derived = derived_quantities(rig)
    if json_:
        echo_json({"scenario": scenario, "parameters": rig.model_dump(mode="json"), "derived": derived})
        return
    out = out_console()
    table = Table("parameter", "value")
    for section, values in rig.model_dump().items():
        _rows(table, section, values)
    out.print(table)
    d = Table("derived quantity", "value")
    for x in derived:
        d.add_row(x["description"], f"{x['value']:.4g} {x['unit']}")
    out.print(d)


examples_app = typer.Typer(help="The shipped examples of user controllers and monitors: list them, copy one into "
                                "a folder of your own to start from (rigsim run ... --controller-path FOLDER).",
                           invoke_without_command=True)
app.add_typer(examples_app, name="examples")


def _complete_examples(incomplete: str) -> list[str]:
    return [n for n in examples.shipped() if n.startswith(incomplete)]


@examples_app.callback()
def examples_cmd(ctx: typer.Context, json_: JsonOpt = False) -> None:
    """List the shipped examples (rigsim examples copy NAME [DEST] copies one)."""
    if ctx.invoked_subcommand is not None:
        return
    found = examples.shipped()
    if json_:
        echo_json({"folder": str(examples.folder()),
                   "examples": [{"name": n, "description": d} for n, d in found.items()]})
        return
    for line in table_lines(["example", "description"], [[n, d] for n, d in found.items()], width()):
        typer.echo(line)
    for line in wrapped("copy one into a folder of yours: rigsim examples copy NAME [DEST]; run it with "
                        "rigsim run SCENARIO --controller-path DEST (its docstring shows the scenario's table)",
                        width()):
        typer.echo(line)


@examples_app.command("copy")
def examples_copy_cmd(
    name: Annotated[str, typer.Argument(help="the example (rigsim examples lists them)",
                                        autocompletion=_complete_examples)],
    dest: Annotated[Path, typer.Argument(help="the folder to copy it into, as NAME.py (made if missing)")] = Path("."),
    force: Annotated[bool, typer.Option("--force", help="overwrite an existing NAME.py there")] = False,
) -> None:
    """Copy a shipped example into a folder of yours, to run it (--controller-path DEST) and change it."""
    try:
        target = examples.copy(name, dest, force)
    except errors.RigsimError as exc:
        _fail(exc)
    except OSError as exc:
        _fail(errors.OutputError.from_os_error(exc, f"the example {dest / (name + '.py')}"))
    typer.echo(f"-> {target}")


def _rows(table: Table, prefix: str, values) -> None:
    if isinstance(values, dict):
        for k, v in values.items():
            if v is not None:
                _rows(table, f"{prefix}.{k}", v)
    else:
        table.add_row(prefix, f"{values:.6g}" if isinstance(values, float) else str(values))


def main() -> None:  # console-script entry point (and python -m rigsim / rigsim.apps.cli)
    try:
        # one program name however it is started: the help's usage line and the completion variable
        # (_RIGSIM_COMPLETE) are the command's
        app(prog_name="rigsim")
    except errors.RigsimError as exc:  # pragma: no cover - commands catch their own
        typer.echo(f"error: {exc}", err=True)
        sys.exit(exc.exit_code)


if __name__ == "__main__":
    main()
