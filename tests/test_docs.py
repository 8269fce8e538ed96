"""The README and the documentation site: written for a user in the present tense, short, linked, and
stating the program's results only where a test checks them or the site generates them.

No simulation runs here: the pages are read as text, the generated ones made by the site's own hook
(``docs/hooks.py``) from the files they come from."""

from __future__ import annotations

import importlib.util
import math
import re
import tomllib
from pathlib import Path

import pytest

from history_words import HISTORY_PATTERNS

REPO = Path(__file__).resolve().parent.parent
DOCS = REPO / "docs"
README = REPO / "README.md"
README_MAX_LINES = 260

HISTORY = [re.compile(p, re.IGNORECASE) for p in HISTORY_PATTERNS]

# result numbers stated in prose: they belong in a checked table or a generated page
UNCHECKED_RESULT = re.compile(r"\d[\d.,]*\s*k?N RMS|\d[\d.,]*\s*µs a (?:physics )?step|\d+ tests\b|"
                              r"\d[\d.,]*\s*s warm|\d[\d.,]*\s*x real time", re.IGNORECASE)
GOLDEN_KEY = re.compile(r"`(default|slow):([A-Za-z0-9_]+):([A-Za-z0-9_.]+)`")


def _hooks():
    spec = importlib.util.spec_from_file_location("rigsim_docs_hooks", DOCS / "hooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


HOOKS = _hooks()


def _written_pages() -> list[Path]:
    """The hand-written Markdown: the README and every page under docs/ but the generated ones."""
    generated = {DOCS / g for g in HOOKS.GENERATED}
    return [README] + sorted(p for p in DOCS.rglob("*.md") if p not in generated)


def _generated_pages() -> dict[str, str]:
    """The generated pages as the site's hook makes them (from the CLI, the default rig, the golden file)."""
    return {"reference/cli.md": HOOKS.cli_markdown(), "reference/results.md": HOOKS.results_markdown(),
            "reference/parameters.md": HOOKS.parameters_markdown()}


def _name(path: Path) -> str:
    return str(path.relative_to(REPO))


def test_the_generated_pages_are_the_hooks_list():
    assert set(_generated_pages()) == set(HOOKS.GENERATED)


@pytest.mark.parametrize("page", _written_pages(), ids=_name)
def test_no_history_wording(page):
    bad = [f"{_name(page)}:{n}: {m.group(0)!r} in: {line.strip()}"
           for n, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1)
           for rx in HISTORY if (m := rx.search(line))]
    assert not bad, "history wording (CHANGELOG.md is the place for it):\n" + "\n".join(bad)


@pytest.mark.parametrize("name", list(HOOKS.GENERATED))
def test_no_history_wording_in_the_generated_pages(name):
    text = _generated_pages()[name]
    bad = [f"docs/{name}:{n}: {m.group(0)!r} in: {line.strip()}"
           for n, line in enumerate(text.splitlines(), 1) for rx in HISTORY if (m := rx.search(line))]
    assert not bad, "history wording in a generated page (fix it where it comes from):\n" + "\n".join(bad)


def test_the_readme_is_short():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines (at most {README_MAX_LINES}: the rest goes in docs/)"


def _without_code(text: str) -> str:
    """The text with fenced code blocks and code spans blanked (their brackets are not links)."""
    text = re.sub(r"^```.*?^```", lambda m: "\n" * m.group(0).count("\n"), text, flags=re.S | re.M)
    return re.sub(r"`[^`\n]*`", "``", text)


LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


@pytest.mark.parametrize("page", _written_pages(), ids=_name)
def test_relative_links_point_to_existing_files(page):
    generated = {DOCS / g for g in HOOKS.GENERATED}
    bad = []
    for n, line in enumerate(_without_code(page.read_text(encoding="utf-8")).splitlines(), 1):
        for target in LINK.findall(line):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
                continue  # a URL, or an anchor in the same page
            path = (page.parent / target.split("#", 1)[0]).resolve()
            if not (path.exists() or path in generated):
                bad.append(f"{_name(page)}:{n}: {target}")
    assert not bad, "links to missing files:\n" + "\n".join(bad)


def _golden() -> dict:
    return tomllib.loads((REPO / "tests" / "golden" / "metrics.toml").read_text(encoding="utf-8"))


def _readme_results() -> list[tuple[str, str, str, str]]:
    """(tier, case, metric, value cell) of every README table row naming a golden key."""
    rows = []
    for line in README.read_text(encoding="utf-8").splitlines():
        if line.startswith("|") and (m := GOLDEN_KEY.search(line)):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            rows.append((m[1], m[2], m[3], cells[-1]))
    return rows


def test_the_readme_results_table_equals_the_golden_metrics():
    golden, rows = _golden(), _readme_results()
    assert len(rows) >= 3, "the README's reference results table is missing"
    bad = []
    for tier, case, metric, cell in rows:
        entry = golden.get(tier, {}).get(case, {}).get(metric)
        if entry is None:
            bad.append(f"{tier}:{case}:{metric}: not in tests/golden/metrics.toml")
            continue
        number = re.match(r"-?\d+(?:\.(\d+))?", cell)
        assert number, f"{tier}:{case}:{metric}: no number in {cell!r}"
        shown, decimals = float(number[0]), len(number[1] or "")
        allowed = max(entry["rel"] * abs(entry["value"]), 0.5 * 10.0 ** -decimals)
        if not math.isclose(shown, entry["value"], abs_tol=allowed, rel_tol=0.0):
            bad.append(f"{tier}:{case}:{metric}: README shows {cell!r}, golden {entry['value']:.6g}")
    assert not bad, "README.md's result table against tests/golden/metrics.toml:\n" + "\n".join(bad)


@pytest.mark.parametrize("page", _written_pages(), ids=_name)
def test_no_unchecked_result_numbers_in_prose(page):
    """Result numbers (a force fight RMS, a step cost, a test count, a real-time factor) only in the
    README's checked table or in generated pages (reference results, the performance table)."""
    bad = []
    for n, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1):
        if page == README and GOLDEN_KEY.search(line):
            continue  # a row of the checked table
        if m := UNCHECKED_RESULT.search(line):
            bad.append(f"{_name(page)}:{n}: {m.group(0)!r}")
    assert not bad, ("result numbers in prose (state them in a checked table or a generated page):\n"
                     + "\n".join(bad))


def test_the_performance_table_is_generated_from_a_stamped_bench_output():
    page = (DOCS / "performance.md").read_text(encoding="utf-8")
    assert HOOKS.BENCH_MARKER in page
    text = HOOKS.BENCH_OUTPUT.read_text(encoding="utf-8")
    header = dict(line[2:].split(":", 1) for line in text.splitlines() if line.startswith("# ") and ":" in line)
    assert {"command", "date", "machine"} <= set(header), header
    assert header["command"].strip().startswith("python bench/step_cost.py")
    table = HOOKS.bench_markdown(text)
    assert "| `plant` |" in table and "?" not in table.split("\n", 2)[2], table
