"""The shipped examples of user code (``rigsim.examples``, the repository's ``examples/``): controllers
and a monitor to copy into a folder of one's own and start from (``rigsim examples copy``)."""

from __future__ import annotations

import ast
import shutil
from importlib import resources
from pathlib import Path

from rigsim.base.errors import ScenarioError


def folder() -> Path:
    """Where the examples are installed (a wheel's ``rigsim/examples/``, a source tree's ``examples/``)."""
    return Path(str(resources.files("rigsim.examples")))


def shipped() -> dict[str, str]:
    """Every example by name (its module's name) with the first line of its docstring, read without
    importing it (an example imports numba)."""
    out = {}
    for path in sorted(folder().glob("*.py")):
        if path.stem.startswith("_"):
            continue
        doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
        out[path.stem] = doc.strip().splitlines()[0] if doc.strip() else ""
    return out


def copy(name: str, dest: Path, force: bool = False) -> Path:
    """Copy the example ``name`` into the folder ``dest`` (made if missing) as ``NAME.py``; an existing
    file is kept unless ``force``. Returns the file written."""
    known = shipped()
    if name not in known:
        raise ScenarioError(f"no example {name!r} (shipped: {', '.join(known)})")
    if dest.exists() and not dest.is_dir():
        raise ScenarioError(f"{dest}: not a folder (the example is copied into a folder, as {name}.py)")
    target = dest / f"{name}.py"
    if target.exists() and not force:
        raise ScenarioError(f"{target} exists: choose another folder or add --force to overwrite it")
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(folder() / f"{name}.py", target)
    return target
