"""Comments and docstrings of rigsim and its controllers say what is true now, for a user: no history
of how the code got there ("was", "no longer", "issue 15", "this session", ...). Read from the source
files (tokenize for comments, ast for docstrings), without importing rigsim."""

import ast
import io
import re
import tokenize
from pathlib import Path

from history_words import HISTORY_PATTERNS

REPO = Path(__file__).resolve().parent.parent
ROOTS = ("rigsim", "controllers")
HISTORY = re.compile("|".join(HISTORY_PATTERNS), re.IGNORECASE)


def _sources() -> list[Path]:
    return sorted(p for root in ROOTS for p in (REPO / root).rglob("*.py") if "__pycache__" not in p.parts)


def history_lines(source: str) -> list[tuple[int, str]]:
    """(line, text) of every comment and docstring line (module, class, function) of ``source`` that
    tells history, in line order."""
    lines = source.splitlines()
    hits = [n for n, line in enumerate(lines, 1) if HISTORY.search(line)]
    if not hits:  # the words nowhere in the file: in no comment or docstring either (the common case, fast)
        return []
    found = set()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.start[0] > hits[-1]:
            break
        if tok.type == tokenize.COMMENT and HISTORY.search(tok.string):
            found.add((tok.start[0], tok.string.strip()))
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            doc = node.body[0]
            if isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant) and isinstance(doc.value.value, str):
                for n in range(doc.lineno, doc.end_lineno + 1):
                    if HISTORY.search(lines[n - 1]):
                        found.add((n, lines[n - 1].strip()))
    return sorted(found)


def test_the_scan_finds_history_in_comments_and_docstrings_only():
    source = ('"""Module: it was slow."""\n'
              'x = "the stream was not delivered"  # a message, not history\n'
              'def f():\n'
              '    """Present tense."""\n'
              '    return 1  # measured this session\n'
              'class C:\n'
              '    """Fine,\n'
              '    but no longer here (issue #12)."""\n')
    assert [n for n, _ in history_lines(source)] == [1, 5, 8]


def test_comments_and_docstrings_tell_no_history():
    files = _sources()
    assert len(files) > 20, files  # the trees were found
    bad = [f"{p.relative_to(REPO).as_posix()}:{n}: {text}" for p in files for n, text in history_lines(p.read_text())]
    assert not bad, "comments or docstrings that tell history (say what is true now):\n" + "\n".join(bad)
