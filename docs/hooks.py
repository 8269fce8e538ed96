"""mkdocs hooks: the pages that are generated, never hand-written.

- ``reference/cli.md``: the command-line reference, walked from the typer app ``rigsim.apps.cli:app``
  (every command's usage, help text, arguments and options with their defaults);
- ``reference/results.md``: the golden metrics of the shipped scenarios, from ``tests/golden/metrics.toml``
  (the values the regression tests hold the simulator to) and the cases of ``tests/golden.py``;
- the performance table in ``performance.md``: rendered at build time from the saved output of
  ``python bench/step_cost.py`` (``docs/bench/step_cost.txt``, stamped with its command, date and machine).

The generated files are written before mkdocs collects the pages (``on_pre_build``), only when their
content changes (so ``mkdocs serve`` does not rebuild in a loop), and are listed in ``.gitignore``.
Their content depends only on the sources they are made from: the same tree gives the same files.
"""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
# pages this hook writes (relative to docs/): the link check of tests/test_docs.py counts them as present
GENERATED = ("reference/cli.md", "reference/results.md", "reference/parameters.md")
BENCH_OUTPUT = DOCS / "bench" / "step_cost.txt"
BENCH_MARKER = "<!-- generated: bench/step_cost -->"


def _write_if_changed(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists() or path.read_text(encoding="utf-8") != text:
        path.write_text(text, encoding="utf-8")


def _cell(text: str) -> str:
    """Text safe inside a Markdown table cell."""
    text = " ".join(str(text).split())
    for a, b in (("\\", "\\\\"), ("|", "\\|"), ("[", "\\["), ("]", "\\]"), ("*", "\\*"), ("_", "\\_"),
                 ("<", "&lt;"), (">", "&gt;")):
        text = text.replace(a, b)
    return text


def _code(text: str) -> str:
    """Text as a code span inside a Markdown table cell (pipes inside code spans are not cell borders)."""
    return "`" + " ".join(str(text).split()) + "`"


_METAVARS = {"str": "TEXT", "list[str]": "TEXT", "path": "PATH", "list[Path]": "PATH", "int": "INTEGER",
             "int range": "INTEGER", "float": "FLOAT"}


def _metavar(names: str) -> str:
    """click's option names with typer's metavar (``--out <path>``) in click's usual spelling (``--out PATH``)."""
    def one(m: re.Match) -> str:
        inner = m[1]
        return _METAVARS.get(inner, f"[{inner}]" if "|" in inner else inner.upper())

    return re.sub(r"<([^<>]+)>", one, names)


def _help_paragraphs(text: str | None) -> str:
    if not text:
        return ""
    lines = [line for line in text.replace("\b", "").splitlines()]
    return "\n".join(line.rstrip() for line in lines).strip()


# ---------------------------------------------------------------------------------------------- CLI
def cli_markdown() -> str:
    import click
    import typer.main

    from rigsim.apps.cli import app

    group = typer.main.get_command(app)
    root = click.Context(group, info_name="rigsim")
    out = ["# Command-line reference", "",
           "Generated from the typer app `rigsim.apps.cli:app` when the site is built (`docs/hooks.py`); "
           "`rigsim COMMAND --help` (or `-h`) prints the same on a terminal.", "",
           "```text", "rigsim [OPTIONS] COMMAND [ARGS]...", "```", "",
           _help_paragraphs(group.help), "", "Global options:", "",
           "| option | meaning |", "|---|---|"]
    for p in group.params:
        rec = p.get_help_record(root)
        if rec:
            out.append(f"| {_code(rec[0])} | {_cell(rec[1])} |")
    commands, todo = [], [((n,), c) for n, c in group.commands.items()]
    while todo:  # a command group's commands after it (rigsim examples copy)
        path, cmd = todo.pop(0)
        commands.append((path, cmd))
        todo[:0] = [((*path, n), c) for n, c in getattr(cmd, "commands", {}).items()]
    out += ["", "Commands: " + ", ".join(f"[`{' '.join(p)}`](#rigsim-{'-'.join(p)})" for p, _ in commands), ""]
    for path, cmd in commands:
        name = " ".join(path)
        ctx = click.Context(cmd, info_name=name, parent=root)
        args = [p for p in cmd.params if p.param_type_name == "argument"]
        opts = [p for p in cmd.params if p.param_type_name != "argument"]
        usage = " ".join(["rigsim", name, "[OPTIONS]"]
                         + [(a.name.upper() if a.required else f"[{a.name.upper()}]") + ("..." if a.nargs == -1 else "")
                            for a in args] + (["[COMMAND]"] if getattr(cmd, "commands", None) else []))
        out += [f"## rigsim {name}", "", "```text", usage, "```", "", _help_paragraphs(cmd.help), ""]
        if args:
            out += ["| argument | meaning |", "|---|---|"]
            for a in args:
                rec = a.get_help_record(ctx)
                out.append(f"| `{a.name.upper()}` | {_cell(rec[1] if rec else '')} |")
            out.append("")
        out += ["| option | meaning |", "|---|---|"]
        for p in opts:
            rec = p.get_help_record(ctx)
            if rec is None:
                continue
            names, text = rec
            if getattr(p, "multiple", False):
                text += "  [repeatable]"
            out.append(f"| {_code(_metavar(names))} | {_cell(text)} |")
        out.append("| `-h`, `--help` | show the command's help and exit |")
        out.append("")
    # every command's --help ends with them: rigsim.base.errors.EXIT_CODES
    from rigsim.base.errors import EXIT_CODES

    out += ["## Exit codes", "", "Every command's `--help` ends with them (`rigsim.base.errors.EXIT_CODES`).", "",
            "| code | meaning |", "|---|---|"] + [f"| {code} | {_cell(text)} |" for code, text in EXIT_CODES.items()]
    return "\n".join(out).rstrip() + "\n"


# ------------------------------------------------------------------------------------------ results
def results_markdown() -> str:
    sys.path.insert(0, str(ROOT / "tests"))
    try:
        import golden
    finally:
        sys.path.pop(0)
    values = tomllib.loads((ROOT / "tests" / "golden" / "metrics.toml").read_text(encoding="utf-8"))
    out = ["# Reference results", "",
           "The golden metrics of the shipped scenarios: the values the regression tests "
           "(`tests/test_regression.py`) hold every run of the simulator to, each within its relative "
           "tolerance. Generated from `tests/golden/metrics.toml` and the cases of `tests/golden.py` when "
           "the site is built; see [Testing](../testing.md) for how they are regenerated.", ""]
    titles = {"default": "Short versions (default test tier)",
              "slow": "Full-length scenarios (slow test tier)"}
    for tier, cases in golden.TIERS.items():
        out += [f"## {titles.get(tier, tier)}", "", "| case | runs | metric | value | tolerance |",
                "|---|---|---|---|---|"]
        for name, case in cases.items():
            runs = _code(case.scenario) + (" with " + ", ".join(_code(s) for s in case.sets) if case.sets else "")
            for key, entry in values.get(tier, {}).get(name, {}).items():
                out.append(f"| {name} | {runs} | `{key}` | {entry['value']:.6g} | {entry['rel']:g} |")
        out.append("")
    return "\n".join(out).rstrip() + "\n"


# ---------------------------------------------------------------------------------------- parameters
def parameters_markdown() -> str:
    """Every parameter of the default rig with the comment the file gives it (its source or reasoning):
    a comment block and the keys that follow it are one row."""
    path = ROOT / "rigsim" / "data" / "default_rig.toml"
    text = path.read_text(encoding="utf-8")
    values = tomllib.loads(text)
    out = ["# Parameter reference", "",
           "Every parameter of the default rig, `rigsim/data/default_rig.toml`, with the comment the file "
           "gives it: its source or the reasoning behind it. Generated from the file when the site is built. "
           "Override any of them from a scenario's `[rig]` table (`--set rig.ema.motor.resistance_ohm=0.5`); "
           "`rigsim params` prints the resolved set with the derived quantities.", ""]
    table, comment, group = "", [], []

    def flush():
        if group:
            keys = "<br>".join(f"`{k}`" for k, _ in group)
            vals = "<br>".join(f"`{v}`" for _, v in group)
            out.append(f"| {keys} | {vals} | {_cell(' '.join(comment))} |")

    def value_of(dotted: str):
        node = values
        for part in dotted.split("."):
            node = node[part]
        return node

    out += ["## top level", "", "| parameter | default | source / reasoning |", "|---|---|---|"]
    for raw in text.splitlines():
        line = raw.strip()
        if not line:  # a blank line ends a comment block (the file's own header is the page's)
            flush()
            group, comment = [], []
        elif line.startswith("[") and line.endswith("]"):
            flush()
            group, comment = [], []
            table = line.strip("[]")
            out += ["", f"## `[{table}]`", "", "| parameter | default | source / reasoning |", "|---|---|---|"]
        elif line.startswith("#"):
            if group:
                flush()
                group, comment = [], []
            comment.append(line.lstrip("#").strip())
        elif "=" in line:
            key, _, rest = line.partition("=")
            key = key.strip()
            dotted = f"{table}.{key}" if table else key
            value_of(dotted)  # the key is in the parsed file
            group.append((dotted, rest.split(" #")[0].strip()))
    flush()
    return "\n".join(out).rstrip() + "\n"


# -------------------------------------------------------------------------------------- performance
_CONFIG = re.compile(r"^\[(\w+)\] scenario (\S+), (\d+) physics steps of (\d+) us, fastest of (\d+)(.*)$")
_VALUE = re.compile(r"^\s+(bare mj_step \(Python loop\)|bare mj_step \(nstep, C\)|closed loop|"
                    r"ratio closed / bare|real-time factor):\s+([\d.]+)")


def bench_markdown(text: str) -> str:
    header = {}
    rows = []
    for line in text.splitlines():
        if line.startswith("# ") and ":" in line:
            key, _, value = line[2:].partition(":")
            header[key.strip()] = value.strip()
        elif m := _CONFIG.match(line):
            rows.append({"name": m[1], "scenario": m[2], "steps": m[3], "log": "MCAP log" in m[6]})
        elif (m := _VALUE.match(line)) and rows:
            rows[-1][m[1]] = m[2]
    out = [f"Measured with `{header.get('command', '?')}` on {header.get('date', '?')}; machine: "
           f"{header.get('machine', '?')}; {header.get('python', '')}; rigsim {header.get('rigsim', '?')}.", "",
           "| configuration | scenario | bare `mj_step` [µs] (Python loop / C loop) | closed loop [µs a step] "
           "| ratio to bare `mj_step` (Python loop) | real-time factor |", "|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| `{r['name']}` | `{r['scenario']}`{' + MCAP log' if r['log'] else ''} | "
                   f"{r.get('bare mj_step (Python loop)', '?')} / {r.get('bare mj_step (nstep, C)', '?')} | "
                   f"{r.get('closed loop', '?')} | {r.get('ratio closed / bare', '?')} | "
                   f"{r.get('real-time factor', '?')} |")
    return "\n".join(out)


# ------------------------------------------------------------------------------------------- hooks
def on_pre_build(config, **kwargs) -> None:
    _write_if_changed(DOCS / "reference" / "cli.md", cli_markdown())
    _write_if_changed(DOCS / "reference" / "results.md", results_markdown())
    _write_if_changed(DOCS / "reference" / "parameters.md", parameters_markdown())


def on_page_markdown(markdown: str, page, config, files, **kwargs) -> str:
    if BENCH_MARKER in markdown:
        markdown = markdown.replace(BENCH_MARKER, bench_markdown(BENCH_OUTPUT.read_text(encoding="utf-8")))
    return markdown


# ------------------------------------------------------------------------ docstrings (griffe extension)
# rigsim's docstrings cross-reference in Sphinx's roles (:mod:`rigsim.engine.core`, :class:`~x.Y`); the API
# pages render them as code, so they read as names instead of raw roles. mkdocs.yml loads this class as a
# griffe extension of the mkdocstrings handler (docs/hooks.py:SphinxRoles).
_ROLE = re.compile(r":(?:py:)?(?:mod|class|func|meth|attr|data|obj|exc|const|ref):`~?([^`]+)`")

try:
    import griffe
except ImportError:  # pragma: no cover - mkdocstrings brings griffe
    griffe = None

if griffe is not None:
    class SphinxRoles(griffe.Extension):
        """Sphinx roles in docstrings as Markdown code spans."""

        def on_instance(self, *, obj, **kwargs) -> None:
            if obj.docstring is not None:
                obj.docstring.value = _ROLE.sub(lambda m: f"`{m[1]}`", obj.docstring.value)
