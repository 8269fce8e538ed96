"""rigsim's tiers import only downwards and the core never imports the controllers: the import-linter
contracts of pyproject.toml, checked on the package laid out as an install has it (``rigsim.controllers``
inside ``rigsim/``; in the source tree it is the top-level ``controllers/`` folder, which grimp, reading
folders, would not see as part of rigsim)."""

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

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


HEAVY = ("matplotlib", "scipy", "control", "ray", "h5py", "pyarrow", "rerun", "mcap", "foxglove_schemas_protobuf",
         "numba", "mujoco", "zstandard", "pythonfmu")


def _lazy_imports():
    """(module imported, 'file:line module', the line says why) of every import inside a function."""
    files = [p for d in ("rigsim", "controllers") for p in sorted((REPO / d).rglob("*.py"))
             if "__pycache__" not in p.parts and p != REPO / "rigsim" / "__init__.py"]  # its lazy API: the library
    for p in files:
        lines = p.read_text().splitlines()
        for module, n in _function_imports(p):
            said = "#" in lines[n - 1] or "#" in " ".join(lines[n - 1:n + 3]).split(")")[0]
            yield module, f"{p.relative_to(REPO).as_posix()}:{n} {module}", said


def test_an_import_inside_a_function_says_why_and_is_of_a_heavy_dependency():
    """A function imports only what would make its module heavy to import (MuJoCo, numba, matplotlib,
    python-control, scipy, Ray, the exports' and logs' libraries, pythonfmu) or a rigsim module that does
    (checked in the slow tier); the line says which, in a comment. The rest is at the module's top."""
    found = list(_lazy_imports())
    assert not [w for _, w, said in found if not said]
    assert not [w for m, w, _ in found if m.split(".")[0] not in HEAVY + ("rigsim",)]


@pytest.mark.slow  # a fresh interpreter per rigsim module imported lazily (about 20 s)
def test_a_rigsim_module_imported_inside_a_function_is_heavy():
    """A rigsim module imported inside a function loads a heavy dependency at its own top (else it belongs
    at the top of the module that imports it)."""
    code = ("import importlib, json, sys\nfor m in sys.argv[1:]:\n    importlib.import_module(m)\n"
            f"print(json.dumps([h for h in {HEAVY!r} if h in sys.modules]))")

    def heavy(module: str) -> bool:  # in a fresh interpreter: what importing it loads
        res = subprocess.run([sys.executable, "-c", code, module], capture_output=True, text=True, timeout=120)
        return res.returncode == 0 and res.stdout.strip() != "[]"

    targets = {(m, w) for m, w, _ in _lazy_imports() if m.split(".")[0] == "rigsim"}
    verdict = {m: heavy(m) for m in {m for m, _ in targets}}
    # ``from rigsim.outputs import figures``: the package is light, the module it names is what counts
    light = [w for m, w in sorted(targets) if not verdict[m] and not _names_a_heavy_module(w, heavy)]
    assert not light, light


def _names_a_heavy_module(where: str, heavy) -> bool:
    path, rest = where.split(":", 1)
    n = int(rest.split()[0])
    node = next(nd for nd in ast.walk(ast.parse((REPO / path).read_text()))
                if isinstance(nd, ast.ImportFrom) and nd.lineno == n)
    return any(heavy(f"{node.module}.{a.name}") for a in node.names
               if (REPO / "rigsim" / Path(*node.module.split(".")[1:]) / f"{a.name}.py").exists()
               or (REPO / Path(*node.module.split(".")[1:]) / f"{a.name}.py").exists())


def test_every_package_of_the_tree_is_in_the_wheel():
    """pyproject.toml lists rigsim's packages one by one (the top-level controllers/, models/, scenarios/ and
    examples/ are mapped into rigsim): a new subpackage missing from the list would be missing from the wheel."""
    import tomllib

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    tree = {"rigsim." + ".".join(p.parent.relative_to(REPO / "rigsim").parts) if p.parent != REPO / "rigsim" else "rigsim"
            for p in (REPO / "rigsim").rglob("__init__.py") if "__pycache__" not in p.parts}
    for top in ("controllers", "models", "scenarios", "examples"):
        tree |= {".".join(("rigsim", top, *p.parent.relative_to(REPO / top).parts))
                 for p in (REPO / top).rglob("*") if p.is_dir() and "__pycache__" not in p.parts
                 and any(p.glob("*.py")) | any(p.glob("*.toml")) | any(p.glob("*.xml"))}
        tree.add(f"rigsim.{top}")
    assert tree <= listed, f"not in [tool.setuptools] packages: {sorted(tree - listed)}"
