"""The CLI's output for people and for scripts: every listing command's ``--json`` against the schema
shipped with it, the human output in 80 columns for every shipped scenario, a closed output pipe
(``rigsim signals | head``), the exit codes in every command's help, and the shipped examples (copied
from an installed wheel in the slow tier)."""

from __future__ import annotations

import json
import os
import re
import select
import shlex
import shutil
import subprocess
import sys
from importlib import resources
from pathlib import Path

import jsonschema
import pytest
import typer.main
from conftest import REPO, run_cli

from rigsim.base import errors
from rigsim.simulation.metrics import metric_catalogue
from rigsim.simulation.scenario import load_scenario, shipped_scenarios

SCENARIOS = shipped_scenarios()
COLUMNS = 80


def schema(command: str) -> dict:
    """The schema shipped in the package for ``rigsim COMMAND --json``."""
    text = (resources.files("rigsim") / "data" / "schemas" / f"{command}.schema.json").read_text(encoding="utf-8")
    doc = json.loads(text)
    jsonschema.Draft202012Validator.check_schema(doc)
    return doc


def answer(cli, command: str, *args: str) -> dict:
    """``rigsim COMMAND ARGS --json``, parsed and checked against its schema."""
    res = cli(command, *args, "--json")
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    jsonschema.validate(doc, schema(command))
    return doc


@pytest.fixture(params=["unset", "80"])
def columns(request, monkeypatch):
    """Output that is not a terminal (a pipe, a file), with COLUMNS unset or 80."""
    def no_terminal(*args):
        raise OSError("not a terminal")

    monkeypatch.setattr(os, "get_terminal_size", no_terminal)
    if request.param == "unset":
        monkeypatch.delenv("COLUMNS", raising=False)
    else:
        monkeypatch.setenv("COLUMNS", request.param)
    return request.param


def fits(text: str) -> list[str]:
    """The lines of ``text`` wider than 80 columns."""
    return [ln for ln in text.splitlines() if len(ln) > COLUMNS]


def flat(text: str) -> str:
    return " ".join(text.split())


# ------------------------------------------------------------------------------------------- --json
def test_every_json_answer_has_a_shipped_schema_that_is_strict():
    """One schema a command (rigsim/data/schemas, in the wheel's package data); each refuses a
    document that is not the command's: a missing key, a key of another shape."""
    commands = {p.name.removesuffix(".schema.json") for p in (REPO / "rigsim" / "data" / "schemas").glob("*.json")}
    assert commands == {"list", "signals", "metrics", "params", "inspect", "examples"}
    for bad, command in (({"entries": [{"name": "x", "kind": "movie"}]}, "list"),
                         ({"scenario": "x", "signals": [{"name": "a", "unit": "m", "rate_Hz": "1000",
                                                         "block": "b", "description": "d"}]}, "signals"),
                         ({"scenario": "x"}, "metrics"),
                         ({"scenario": None, "parameters": {"a": {"b": 1.0}}, "derived": [{"name": "k"}]}, "params"),
                         ({"log": "x", "complete": "yes"}, "inspect")):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, schema(command))


def test_list_json_holds_every_shipped_scenario_and_sweep(cli):
    from rigsim.apps.sweep import shipped_sweeps

    doc = answer(cli, "list")
    kinds = {e["name"]: e["kind"] for e in doc["entries"]}
    assert list(kinds) == SCENARIOS + shipped_sweeps()
    assert kinds["learning_trajectory"] == "staged" and kinds["tolerances"] == "sweep"
    entry = next(e for e in doc["entries"] if e["name"] == "uncompensated")
    assert entry["simulated_s"] == load_scenario("uncompensated").duration_s and entry["error"] is None
    assert entry["description"] == load_scenario("uncompensated").description  # whole, not wrapped


@pytest.mark.parametrize("name", SCENARIOS)
def test_signals_metrics_params_of_every_shipped_scenario_in_80_columns_and_as_json(name, cli, columns):
    """The human output of every shipped scenario fits 80 columns (a pipe, COLUMNS unset or 80), holds
    every description whole (wrapped, not cut), and --json holds the same rows."""
    res = cli("signals", name)
    assert res.returncode == 0, res.stderr
    assert not fits(res.stdout), fits(res.stdout)
    doc = answer(cli, "signals", name)
    names = [r["name"] for r in doc["signals"]]
    assert len(names) == len(set(names)) > 10
    human = flat(res.stdout)
    missing = [r["name"] for r in doc["signals"] if f"{r['name']} " not in res.stdout
               or flat(r["description"]) not in human]
    assert not missing, missing

    res = cli("metrics", name)
    assert res.returncode == 0, res.stderr
    assert not fits(res.stdout), fits(res.stdout)
    doc = answer(cli, "metrics", name)
    sc = load_scenario(name)
    expected = {m.name for i in range(max(1, len(sc.stages)))
                for m in metric_catalogue(sc.stage_scenario(i) if sc.stages else sc)}
    assert {m["name"] for m in doc["metrics"]} == expected
    human = flat(res.stdout)
    assert not [m["name"] for m in doc["metrics"] if flat(m["description"]) not in human]

    res = cli("params", name)
    assert res.returncode == 0, res.stderr
    assert not fits(res.stdout), fits(res.stdout)
    doc = answer(cli, "params", name)
    rig = sc.rig_parameters()
    assert doc["scenario"] == name and doc["parameters"] == rig.model_dump(mode="json")
    derived = {d["name"]: d for d in doc["derived"]}
    assert derived["series_stiffness"]["value"] == rig.series_stiffness_N_per_m
    assert derived["series_stiffness"]["unit"] == "N/m"
    for d in doc["derived"]:  # each derived quantity's row: its value as the table shows it
        assert f"{d['value']:.4g} {d['unit']}" in res.stdout, d


def test_list_examples_design_and_the_default_rig_in_80_columns(cli, columns):
    for args in (["list"], ["params"], ["examples"], ["design"], ["--help"], ["run", "--help"],
                 ["examples", "copy", "--help"]):
        res = cli(*args)
        assert res.returncode == 0, res.stderr
        assert not fits(res.stdout), (args, fits(res.stdout))
    doc = answer(cli, "params")
    assert doc["scenario"] is None and doc["parameters"]["ema_count"] == 2


def test_a_wide_terminal_gets_the_descriptions_beside_the_names(cli, monkeypatch):
    monkeypatch.setenv("COLUMNS", "250")
    lines = cli("signals").stdout.splitlines()
    row = next(ln for ln in lines if ln.startswith("surface/deflection_rad "))
    assert row.split()[-1] == "δ" and "aileron deflection" in row  # one line a signal, as grep sees it


def test_the_run_summary_fits_80_columns_and_keeps_every_clause(monkeypatch):
    from rigsim.apps import cli as cli_module

    monkeypatch.setenv("COLUMNS", "80")
    m = {"force_fight_rms_N": 2730.66, "force_fight_max_abs_N": 3001.2, "duration_s": 10.0, "wall_time_s": 4.1,
         "real_time_factor": 2.44, "feedback_warnings": ["phase margin 22.3 deg is below the minimum of 30 deg "
                                                         "the design asks for (controllers.feedback)"]}
    monkeypatch.setattr(cli_module, "summary_clauses", lambda m: ["feedback: K_P 1.2e-07 m/N, K_I 3.4e-05 m/(N*s)",
                                                                   "x" * 20 + " and a clause of many words " * 4])
    text = cli_module._summary("imperfections_compensated/playback_and_readapt", m)
    assert not fits(text), text
    for part in ("force fight RMS 2730.7 N, peak 3001.2 N", "10.00 s simulated in 4.10 s (2.4x real time)",
                 "warning: phase margin 22.3 deg is below the minimum", "feedback: K_P 1.2e-07 m/N"):
        assert part in flat(text), part
    monkeypatch.setenv("COLUMNS", "400")  # a wide terminal: one line, the clauses after ';'
    assert cli_module._summary("u", m).splitlines()[0].count("; ") == 2


def test_run_inspect_and_compare_in_80_columns_and_inspect_as_json(cli, tmp_path, columns):
    """(Paths relative to the working folder: a path is printed whole, however long.)"""
    out = tmp_path / "run"
    res = cli("run", "uncompensated", "--out", "run", "--no-figures", "--set", "duration_s=0.05", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert not fits(res.stdout), fits(res.stdout)
    res = cli("inspect", "run/log.mcap", cwd=tmp_path)
    assert res.returncode == 0 and not fits(res.stdout), fits(res.stdout)
    doc = answer(cli, "inspect", str(out / "log.mcap"))
    assert doc["complete"] and doc["status"] == "completed" and doc["corrupted"] is None
    from rigsim.outputs.mcaplog import read_log

    d = read_log(out / "log.mcap")
    assert {c["topic"] for c in doc["channels"]} == set(d["topics"]) | set(d["other_topics"])
    own = next(c for c in doc["channels"] if c["fields"])
    assert own["messages"] == len(d["topics"][own["topic"]]["log_time_ns"]) > 0
    assert own["last_s"] == pytest.approx(d["topics"][own["topic"]]["log_time_ns"][-1] * 1e-9)
    # rigsim compare's report, against the run's own export, in 80 columns too
    assert cli("export", "run", "--format", "csv", "--out", "m.csv", cwd=tmp_path).returncode == 0
    res = cli("compare", "run", "m.csv", "--no-figures", "--out", "cmp", cwd=tmp_path)
    assert res.returncode == 0 and "RMS difference" in res.stdout, res.stderr
    assert not fits(res.stdout), fits(res.stdout)
    # a damaged log (a chunk's bytes flipped): what could be read, in JSON too, and exit 2
    from mcap.reader import make_reader

    with open(out / "log.mcap", "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    chunk = chunks[len(chunks) // 2]
    data = bytearray((out / "log.mcap").read_bytes())
    mid = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[mid:mid + 64] = bytes(b ^ 0xFF for b in data[mid:mid + 64])
    (tmp_path / "damaged.mcap").write_bytes(bytes(data))
    res = cli("inspect", str(tmp_path / "damaged.mcap"), "--json")
    assert res.returncode == errors.EXIT_BAD_INPUT, res.stderr
    doc = json.loads(res.stdout)
    jsonschema.validate(doc, schema("inspect"))
    assert doc["corrupted"] and not doc["complete"]


# ---------------------------------------------------------------------------------- a closed pipe
def _first_line_then_close(args: list[str]) -> tuple[subprocess.Popen, bytes, str, int]:
    """Run ``rigsim ARGS`` with its stdout a pipe of one page, read its first line and close the pipe
    (``| head -1``), in a session of its own; returns the process, the line, stderr and its process group."""
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    p = subprocess.Popen([sys.executable, "-m", "rigsim.apps.cli", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, cwd=REPO, env=env,
                         start_new_session=True)
    fd = p.stdout.fileno()
    try:
        import fcntl

        fcntl.fcntl(fd, 1031, 4096)  # F_SETPIPE_SZ: one page, so the command is still writing when it closes
    except (ImportError, OSError):
        pass
    line = b""
    while not line.endswith(b"\n"):
        select.select([fd], [], [], 120)
        chunk = os.read(fd, 1)
        if not chunk:
            break
        line += chunk
    p.stdout.close()
    stderr = p.stderr.read().decode()
    p.wait(timeout=120)
    return p, line, stderr, p.pid


@pytest.mark.parametrize("args", [["signals", "triplex"], ["metrics", "learning_trajectory"], ["params"]],
                         ids=lambda a: a[0])
def test_a_closed_output_pipe_is_exit_0_without_a_traceback(args, cli):
    full = cli(*args).stdout.encode()
    assert len(full) > 4096 + 1024  # more than the pipe holds: the command meets the closed pipe
    p, line, stderr, group = _first_line_then_close(args)
    assert line and full.startswith(line)
    assert p.returncode == errors.EXIT_OK, stderr
    assert "Traceback" not in stderr and "Exception ignored" not in stderr and "Error" not in stderr, stderr
    with pytest.raises(ProcessLookupError):  # nothing of it left running
        os.killpg(group, 0)


def test_the_exit_codes_document_a_closed_pipe():
    assert "| head" in errors.EXIT_CODES[errors.EXIT_OK]


# ---------------------------------------------------------------------------------------- exit codes
def _commands():
    from rigsim.apps.cli import app

    group = typer.main.get_command(app)
    todo, out = [((), group)], []
    while todo:
        path, cmd = todo.pop(0)
        out.append((path, cmd))
        todo += [((*path, n), c) for n, c in getattr(cmd, "commands", {}).items()]
    return out


def test_every_commands_help_ends_with_the_exit_codes(cli):
    commands = _commands()
    assert {p for p, _ in commands} >= {("run",), ("signals",), ("metrics",), ("params",), ("list",), ("inspect",),
                                        ("examples",), ("examples", "copy")}
    for path, _ in commands:
        res = cli(*path, "--help")
        assert res.returncode == 0, (path, res.stderr)
        tail = flat(res.stdout.split("Exit codes:")[-1])
        for code, meaning in errors.EXIT_CODES.items():
            assert f"{code} {flat(meaning)}" in tail, (path, code)


def test_the_readme_and_the_cli_reference_show_the_exit_codes_of_the_code():
    readme = (REPO / "README.md").read_text(encoding="utf-8").split("## Exit codes", 1)[1].split("\n## ", 1)[0]
    rows = {int(m[1]): m[2].strip() for m in re.finditer(r"^\| (\d+) \| (.*) \|$", readme, re.M)}
    assert rows == {code: meaning.replace("|", "\\|") for code, meaning in errors.EXIT_CODES.items()}
    import importlib.util

    spec = importlib.util.spec_from_file_location("rigsim_docs_hooks", REPO / "docs" / "hooks.py")
    hooks = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hooks)
    page = hooks.cli_markdown()
    for code, meaning in errors.EXIT_CODES.items():
        assert f"| {code} | {hooks._cell(meaning)} |" in page, code
    assert "## rigsim examples copy" in page


def test_signals_metrics_params_complete_scenario_names():
    def complete(words: str, cword: int) -> list[str]:
        res = run_cli(env_extra={"COMP_WORDS": words, "COMP_CWORD": str(cword), "_RIGSIM_COMPLETE": "complete_bash"})
        assert res.returncode == 0, res.stderr
        return res.stdout.split()

    for command in ("signals", "metrics", "params"):
        assert complete(f"rigsim {command} imp", 2) == ["imperfections", "imperfections_compensated"], command
    assert complete("rigsim examples copy no", 3) == ["notch_pi"]


# ------------------------------------------------------------------------------------------ examples
def test_examples_lists_and_copies_without_overwriting(cli, tmp_path):
    shipped = sorted(p.stem for p in (REPO / "examples").glob("*.py") if not p.stem.startswith("_"))
    doc = answer(cli, "examples")
    assert [e["name"] for e in doc["examples"]] == shipped and all(e["description"] for e in doc["examples"])
    assert Path(doc["folder"]).resolve() == (REPO / "examples").resolve()  # the one copy: the repository's
    dest = tmp_path / "mine"
    res = cli("examples", "copy", "notch_pi", str(dest))
    assert res.returncode == 0, res.stderr
    assert (dest / "notch_pi.py").read_text() == (REPO / "examples" / "notch_pi.py").read_text()
    (dest / "notch_pi.py").write_text("# my changes\n")
    res = cli("examples", "copy", "notch_pi", str(dest))
    assert res.returncode == errors.EXIT_BAD_INPUT and "--force" in res.stderr
    assert (dest / "notch_pi.py").read_text() == "# my changes\n"  # kept
    res = cli("examples", "copy", "notch_pi", str(dest), "--force")
    assert res.returncode == 0 and (dest / "notch_pi.py").read_text() == (REPO / "examples" / "notch_pi.py").read_text()
    res = cli("examples", "copy", "no_such_example", str(dest))
    assert res.returncode == errors.EXIT_BAD_INPUT and "notch_pi" in res.stderr
    res = cli("examples", "copy", "python_pi", cwd=dest)  # default: the working folder
    assert res.returncode == 0 and (dest / "python_pi.py").is_file(), res.stderr


@pytest.mark.slow  # a wheel build, a fresh venv and a compile of the loop with the example (about 2 min)
def test_an_example_copied_from_an_installed_wheel_runs(tmp_path):
    """The README's custom-controller commands, as it writes them, for a wheel user: outside the
    repository, with rigsim installed from its wheel (the dependencies from this environment), copy the
    notch PI and run it."""
    wheels, outside, src = tmp_path / "wheels", tmp_path / "outside", tmp_path / "src"
    outside.mkdir()
    # built from a copy of the tree: setuptools' build/ is not left in the repository
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "dist", "runs", "site",
                                                              "*.egg-info", "__pycache__", ".pytest_cache"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(wheels), str(src)],
                   check=True, timeout=600, cwd=tmp_path)
    wheel = next(wheels.glob("rigsim-*.whl"))
    subprocess.run([sys.executable, "-m", "venv", str(outside / "venv")], check=True, timeout=300)
    py = outside / "venv" / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    deps = [p for p in sys.path if p.endswith("site-packages")]
    # this environment's packages after the venv's own (rigsim itself from the wheel: its editable
    # install's finder is not run from a path listed here)
    Path(site, "deps.pth").write_text("\n".join(deps) + "\n")
    subprocess.run([str(py), "-m", "pip", "install", "--quiet", "--no-deps", "--no-index", str(wheel)],
                   check=True, timeout=300)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "RIGSIM_", "NUMBA_"))}
    env["RIGSIM_CACHE_DIR"] = str(tmp_path / "cache")
    rigsim = outside / "venv" / "bin" / "rigsim"

    def run(*args):
        res = subprocess.run([str(rigsim), *args], capture_output=True, text=True, cwd=outside, env=env, timeout=900)
        assert res.returncode == 0, (args, res.stdout, res.stderr[-3000:])
        return res

    # the README's commands, as written there (its code block that copies an example)
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    block = next(b for b in re.findall(r"```bash\n(.*?)```", readme, re.S) if "rigsim examples copy" in b)
    commands = [shlex.split(c, comments=True) for c in block.replace("\\\n", " ").splitlines() if c.strip()]
    assert [c[:2] for c in commands] == [["rigsim", "examples"], ["rigsim", "run"]], commands
    where = subprocess.run([str(py), "-c", "import rigsim, rigsim.examples; print(rigsim.examples.__file__)"],
                           capture_output=True, text=True, cwd=outside, env=env, check=True).stdout
    assert str(outside / "venv") in where  # the wheel's, not the repository's
    assert "notch_pi" in run("examples").stdout
    run(*commands[0][1:])
    assert (outside / "my_controllers" / "notch_pi.py").is_file()
    assert "--controller-path" in commands[1] and "my_controllers" in commands[1]
    res = run(*commands[1][1:], "--set", "duration_s=0.05", "--no-figures", "--out", str(outside / "run"))
    metrics = json.loads((outside / "run" / "metrics.json").read_text())
    assert metrics["status"] == "completed"
    signals = json.loads((outside / "run" / "signals.json").read_text())
    assert any(s["name"].startswith("notch_pi/") for s in signals), res.stdout  # the copied controller ran
