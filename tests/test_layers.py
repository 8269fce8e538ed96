"""rigsim's tiers import only downwards and the core never imports the controllers: the import-linter
contracts of pyproject.toml, checked on the package laid out as an install has it (``rigsim.controllers``
inside ``rigsim/``; in the source tree it is the top-level ``controllers/`` folder, which grimp, reading
folders, would not see as part of rigsim)."""

import ast
import shutil
import subprocess
import sys
from pathlib import Path

from rigsim.engine import kernel_cache

REPO = Path(__file__).resolve().parent.parent
LINT = Path(sys.executable).with_name("lint-imports")


def test_the_import_contracts_hold(tmp_path):
    tree = kernel_cache.copy_source_tree(tmp_path / "tree", shipped_cache=False)
    shutil.copy(REPO / "pyproject.toml", tree / "pyproject.toml")
    res = subprocess.run([str(LINT), "--no-cache"], cwd=tree, env={"PYTHONPATH": str(tree), "PATH": ""},
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "3 kept, 0 broken" in res.stdout


def _function_imports(path: Path):
    tree = ast.parse(path.read_text())
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    yield node.module, node.lineno
                elif isinstance(node, ast.Import):
                    for a in node.names:
                        yield a.name, node.lineno


def test_the_block_and_model_tiers_import_nothing_inside_functions():
    """The lowest tiers have no lazy imports at all: each module's dependencies are at its top."""
    found = [(p.relative_to(REPO).as_posix(), m, n) for d in ("base", "blocks", "model")
             for p in sorted((REPO / "rigsim" / d).glob("*.py")) for m, n in _function_imports(p)
             if m.split(".")[0] == "rigsim"]
    assert not found, found


def test_every_package_of_the_tree_is_in_the_wheel():
    """pyproject.toml lists rigsim's packages one by one (the top-level controllers/, models/ and scenarios/
    are mapped into rigsim): a new subpackage missing from the list would be missing from the wheel."""
    import tomllib

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    tree = {"rigsim." + ".".join(p.parent.relative_to(REPO / "rigsim").parts) if p.parent != REPO / "rigsim" else "rigsim"
            for p in (REPO / "rigsim").rglob("__init__.py") if "__pycache__" not in p.parts}
    for top in ("controllers", "models", "scenarios"):
        tree |= {".".join(("rigsim", top, *p.parent.relative_to(REPO / top).parts))
                 for p in (REPO / top).rglob("*") if p.is_dir() and "__pycache__" not in p.parts
                 and any(p.glob("*.py")) | any(p.glob("*.toml")) | any(p.glob("*.xml"))}
        tree.add(f"rigsim.{top}")
    assert tree <= listed, f"not in [tool.setuptools] packages: {sorted(tree - listed)}"
