"""The compiled rig loop shipped with rigsim: numba's cache, built once, copied in on first use.

Why: numba compiles the rig loop for each controller set the first time it runs (the span function
with every kernel it calls, :mod:`rigsim.loopgen`): 6-10 s per set on a 2-core VM, ~24 s for the three
shipped sets, the wait after an install. numba's cache files are portable between installs when

1. the CPU they were compiled for is the same: rigsim compiles for LLVM's ``generic`` x86-64 CPU
   (:mod:`rigsim.jit` sets ``NUMBA_CPU_NAME``; results are bit for bit those compiled for the host, and
   the loop's cost is the same within noise, README "Performance");
2. numba and Python are the same versions (numba's index holds its version and refuses another;
   Python's bytecode is hashed into each entry);
3. the sources are the same: numba stamps an index with its source file's sha256 (not its mtime), and
   the span modules are named by a digest of what they compile in.

``data/kernel_cache/`` holds ``manifest.json`` (what it was built with, a digest of the kernel sources,
each file's sha256), ``rigsim/`` and ``controllers/`` (the caches of those kernel modules) and ``loops/``
(the span modules' caches; the modules themselves are written by :mod:`rigsim.loopgen` as always), each
copied where numba keeps that folder's cache: ``__pycache__`` beside the sources, or the folder numba
chose instead (``NUMBA_CACHE_DIR``, or its user-wide cache for an install it cannot write).

:func:`install` runs once per process (:func:`rigsim.jit.ensure_fresh_caches`): when the manifest
matches this process it copies each shipped index that is absent (or of another numba) with its data
files, and never overwrites a current one. Anything else — another numba or Python, another
machine type, a kernel changed since the build, ``NUMBA_CPU_NAME`` set to another CPU, an unwritable
tree — leaves numba's normal path: it compiles and caches as before. :func:`build` (``python -m
rigsim.kernel_cache`` from a source tree) must follow any change of a kernel module;
``tests/test_kernel_cache.py`` fails until it does.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numba

from . import jit

SHIPPED = jit._PKG / "data" / "kernel_cache"
MANIFEST = "manifest.json"
# the build's child process: rigsim from the clean copy, then every loop a shipped scenario needs
_BUILD_SCRIPT = """
import sys
import rigsim, rigsim.controllers
from pathlib import Path
tree = Path(sys.argv[1]).resolve()
for m in (rigsim, rigsim.controllers):
    assert Path(m.__file__).resolve().is_relative_to(tree), f"{m.__name__} imported from {m.__file__}, not {tree}"
from rigsim.kernel_cache import run_shipped_loops
run_shipped_loops()
"""


def run_shipped_loops(every_scenario: bool = True) -> None:
    """Run the shipped controller sets (:func:`rigsim.sim.load_kernels`), then, with ``every_scenario``,
    one millisecond of every stage of every shipped scenario: what the cache must hold (the build) and
    what a fresh install must run without compiling (its test)."""
    from .scenario import load_scenario, shipped_scenarios
    from .sim import Simulator, load_kernels

    load_kernels()
    for name in shipped_scenarios() if every_scenario else []:
        sc = load_scenario(name)
        for stage in [sc.stage_scenario(i) for i in range(len(sc.stages))] if sc.stages else [sc]:
            Simulator(stage.model_copy(update={"duration_s": 0.001})).run()


def sources_digest() -> str:
    """The digest the cache is valid for: every kernel module and the span modules' template."""
    return jit.sources_digest((*jit.KERNEL_FILES, jit._PKG / "loopgen.py"))


def _numba_cache_dir(kernel, default: Path) -> Path:
    """The folder numba keeps ``kernel``'s module's cache in: ``__pycache__`` beside it, or — for a
    read-only install (a container's site-packages owned by root) or ``NUMBA_CACHE_DIR`` — the folder numba
    chose instead (its locator's path; not a public API, so ``default`` when it moved)."""
    try:
        return Path(kernel._cache._cache_path)
    except AttributeError:
        return default


def _destinations() -> dict[str, Path]:
    from . import loopgen, motor
    from .controllers import grnn

    # loopgen chose a writable folder, so numba keeps the span modules' cache in its __pycache__ unless
    # NUMBA_CACHE_DIR says otherwise (the span modules may not exist yet: no dispatcher to ask)
    loops = loopgen._cache_dir() / "__pycache__"
    if numba.config.CACHE_DIR:
        try:
            from numba.core.caching import UserProvidedCacheLocator

            sub = UserProvidedCacheLocator.get_suitable_cache_subpath(str(loops.parent / "rigsim_loop.py"))
            loops = Path(numba.config.CACHE_DIR) / sub
        except (ImportError, AttributeError):
            pass
    return {"rigsim": _numba_cache_dir(motor.pmsm_step, jit._PKG / "__pycache__"),
            "controllers": _numba_cache_dir(grnn.activations_into, jit._CONTROLLERS / "__pycache__"),
            "loops": loops}


def _this_process() -> dict[str, str]:
    return {"numba": numba.__version__, "python": sys.implementation.cache_tag, "machine": platform.machine(),
            "system": sys.platform, "cpu": str(numba.config.CPU_NAME)}


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _index_version(path: Path):
    """The numba version an index file was written by (its first pickle), None when unreadable."""
    import pickle

    try:
        with open(path, "rb") as f:
            return pickle.load(f)
    except (OSError, pickle.UnpicklingError, EOFError, ValueError):
        return None


def _copy(src: Path, dst: Path) -> None:
    tmp = dst.with_name(f"{dst.name}.tmp-{os.getpid()}")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)  # atomic: sweep workers may install the same file at once


_WHAT = {"numba": "numba", "python": "Python", "machine": "machine", "system": "system", "cpu": "CPU"}


def _manifest(shipped: Path) -> dict | None:
    try:
        return json.loads((shipped / MANIFEST).read_text())
    except (OSError, ValueError):
        return None


def why_not_used(shipped: Path = SHIPPED) -> str | None:
    """Why the shipped cache does not apply to this process, in words (None: it applies)."""
    return _why_not(_manifest(shipped))


def _why_not(manifest: dict | None) -> str | None:
    if manifest is None:
        return "this install has no shipped compiled loop"
    built, here = manifest.get("built_with", {}), _this_process()
    if here["cpu"] != "generic":
        return "this process compiles for its own CPU (RIGSIM_HOST_CPU, NUMBA_CPU_NAME, or numba imported first)"
    for key, what in _WHAT.items():
        if built.get(key) != here[key]:
            return f"it was built for {what} {built.get(key)}, this is {here[key]}"
    if manifest.get("sources") != sources_digest():
        return "the kernel sources changed since it was built (python -m rigsim.kernel_cache rebuilds it)"
    return None


def install(shipped: Path = SHIPPED, destinations: dict[str, Path] | None = None) -> int:
    """Copy the shipped cache into place where it applies; returns how many index files it copied."""
    manifest = _manifest(shipped)
    if _why_not(manifest) is not None:
        return 0
    try:
        destinations = destinations or _destinations()
    except RuntimeError:  # no writable folder for the loops
        return 0
    files, copied = manifest.get("files", {}), 0
    for rel in files:
        folder, _, name = rel.partition("/")
        if not name.endswith(".nbi") or folder not in destinations:
            continue
        dst_dir = destinations[folder]
        if _index_version(dst_dir / name) == numba.__version__:
            continue  # numba's own current index: never overwritten
        base = name[:-len(".nbi")]
        group = [r for r in files if r.startswith(f"{folder}/{base}.") and r.endswith(".nbc")] + [rel]
        try:
            if any(_sha256(shipped / r) != files[r] for r in group):
                continue  # a damaged copy: numba compiles this one
            dst_dir.mkdir(parents=True, exist_ok=True)
            for r in group:  # the index last, so that it never names a data file not yet there
                _copy(shipped / r, dst_dir / r.partition("/")[2])
        except OSError:
            continue
        copied += 1
    return copied


def _package_dir(name: str) -> Path:
    return Path(importlib.util.find_spec(name).submodule_search_locations[0])


def copy_source_tree(dest: Path, shipped_cache: bool) -> Path:
    """A copy of this source tree in ``dest`` as a fresh install has it: no ``__pycache__``, with or
    without the shipped cache (the build, its tests, ``bench/end_to_end.py``'s first runs)."""
    if (jit._PKG / "controllers").exists():
        raise RuntimeError("copy a source tree (controllers/ beside rigsim/), not an installed wheel")
    skip = shutil.ignore_patterns("__pycache__", *(() if shipped_cache else ("kernel_cache",)))
    for name, folder in (("rigsim", "rigsim"), ("rigsim.controllers", "controllers"),
                         ("rigsim.models", "models"), ("rigsim.scenarios", "scenarios")):
        shutil.copytree(_package_dir(name), dest / folder, ignore=skip)
    return dest


def child_env(tree: Path, **extra: str) -> dict[str, str]:
    """This process's environment for a child that imports rigsim from ``tree``: without numba's,
    rigsim's and Python's own variables (they would change what it compiles, where, or what it imports)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("NUMBA_", "RIGSIM_", "PYTHON"))}
    env.update(PYTHONPATH=str(tree), **extra)
    return env


def build(out: Path = SHIPPED) -> dict:
    """Compile the shipped controller sets and scenarios in a clean copy of this source tree for the
    generic CPU, and write their caches to ``out`` (replacing it). Returns the manifest."""
    with tempfile.TemporaryDirectory(prefix="rigsim-kernel-build-") as tmp:
        tree, loops = copy_source_tree(Path(tmp) / "tree", shipped_cache=False), Path(tmp) / "loops"
        env = child_env(tree, NUMBA_CPU_NAME="generic", RIGSIM_CACHE_DIR=str(loops))
        subprocess.run([sys.executable, "-c", _BUILD_SCRIPT, str(tree)], env=env, cwd=tmp, check=True)
        staged = Path(tmp) / "kernel_cache"
        files = {}
        for folder, src in (("rigsim", tree / "rigsim" / "__pycache__"),
                            ("controllers", tree / "controllers" / "__pycache__"), ("loops", loops / "__pycache__")):
            (staged / folder).mkdir(parents=True)
            for f in sorted(src.glob("*.nb[ic]")):
                shutil.copyfile(f, staged / folder / f.name)
                files[f"{folder}/{f.name}"] = _sha256(f)
        built_with = {**_this_process(), "cpu": "generic"}
        manifest = {"built_with": built_with, "sources": sources_digest(), "files": files}
        (staged / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
        if out.exists():
            shutil.rmtree(out)
        shutil.move(staged, out)
    return manifest


if __name__ == "__main__":
    m = build()
    size = sum((SHIPPED / r).stat().st_size for r in m["files"])
    print(f"{SHIPPED}: {len(m['files'])} files, {size / 1e6:.2f} MB, numba {m['built_with']['numba']}, "
          f"{m['built_with']['python']}, {m['built_with']['machine']}")
