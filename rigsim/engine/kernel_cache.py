"""The compiled rig loop's caches: the stale-cache guard and the shipped cache, in one place.

**The guard.** numba invalidates a cached kernel when its own file changes, not when a kernel it calls
from another file does (the rig loop's kernels in :mod:`rigsim.engine.core` compile the PMSM, cascade,
sensor and drivetrain kernels into themselves): an edit of ``motor.py`` alone would leave the loop
running the old PMSM. So when any kernel module's source (:func:`kernel_files`: rigsim's own and every
module beside a registered controller) differs from the last seen, every cache of these modules is
dropped (:func:`drop_stale_caches`); the generated span modules carry a digest of the same sources in
their names (:mod:`rigsim.engine.loopgen`).

**The shipped cache.** numba compiles the rig loop for each controller set the first time it runs: a
few seconds per set, the wait after an install. numba's cache files are portable between installs when

1. the CPU they are compiled for is the same: rigsim compiles for LLVM's ``generic`` x86-64 CPU
   (:mod:`rigsim.base.jit` sets ``NUMBA_CPU_NAME``; results are bit for bit those compiled for the host);
2. numba and Python are the same versions (numba's index holds its version and refuses another;
   Python's bytecode is hashed into each entry);
3. the sources are the same: numba stamps an index with its source file's sha256, and the span modules
   are named by a digest of what they compile in.

:func:`build` (``python -m rigsim.engine.kernel_cache``, run by the release build before the wheel is
made) compiles the shipped controller sets and every stage of every shipped scenario in a clean copy of
the source tree and writes ``data/kernel_cache/``: ``manifest.json`` (what it is built with, a digest
of the kernel sources, each file's sha256) and one folder per kernel folder (``blocks``, ``engine``,
``controllers/runtime``, …, named relative to the rigsim package) plus ``loops`` (the span modules'
caches). It is a build product, not a source: a source tree without it compiles on first use.

:func:`ensure_ready` runs once per process, when the simulator first needs a loop: the guard, then
:func:`install`, which copies each shipped index that applies (manifest matching this process) and is
absent or of another numba, with its data files, where numba keeps that folder's cache
(``__pycache__``, ``NUMBA_CACHE_DIR``, or its user-wide cache for an install it cannot write). It never
overwrites a current index. Anything else leaves numba's normal path: it compiles and caches.

numba's private attributes are used here and only here (:data:`NUMBA_CHECKED`); a test fails when the
installed numba is outside the versions they are checked against.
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
import pickle

from rigsim.base.files import atomic_copy
from rigsim.base import jit  # before numba: it sets the CPU numba compiles for (rigsim.base.jit)

import numba  # noqa: E402  (isort: skip)

from rigsim.base.plugins import CONTROLLER_GROUP, entry_points

# numba versions whose private cache API (``CacheImpl._locator_classes``, a locator's
# ``get_cache_path``, a dispatcher's ``_cache._cache_file._index_path``) this module is checked against
NUMBA_CHECKED = ((0, 61), (0, 68))
PACKAGE = jit.PACKAGE_DIR
SHIPPED = PACKAGE / "data" / "kernel_cache"
MANIFEST = "manifest.json"
STAMP = PACKAGE / "__pycache__" / "kernel-sources.sha256"
# rigsim's kernel modules, relative to the package (the controllers' are found by their entry points)
RIGSIM_KERNEL_FILES = ("base/jit.py", "base/records.py", "blocks/pi.py", "blocks/motor.py", "blocks/cascade.py",
                       "blocks/sensors.py", "blocks/drivetrain.py", "blocks/load_control.py",
                       "blocks/rig_computer.py", "blocks/faults.py", "blocks/monitors.py", "engine/core.py")
# the build's child process: rigsim from the clean copy, then every loop a shipped scenario needs
_BUILD_SCRIPT = """
import sys
import rigsim, rigsim.controllers
from pathlib import Path
tree = Path(sys.argv[1]).resolve()
for m in (rigsim, rigsim.controllers):
    assert Path(m.__file__).resolve().is_relative_to(tree), f"{m.__name__} imported from {m.__file__}, not {tree}"
from rigsim.simulation.shipped import run_shipped_loops
run_shipped_loops()
"""


def cache_dir() -> Path:
    """The folder of the generated span modules and the design records: ``$RIGSIM_CACHE_DIR``, else
    ``engine/__pycache__/loops`` in the package, else a user cache folder, else a temporary one."""
    env = os.environ.get("RIGSIM_CACHE_DIR")
    candidates = [Path(env)] if env else []
    candidates += [PACKAGE / "engine" / "__pycache__" / "loops",
                   Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "rigsim" / "loops",
                   Path(tempfile.gettempdir()) / f"rigsim-loops-{os.getuid() if hasattr(os, 'getuid') else 0}"]
    for d in candidates:
        try:
            d.mkdir(parents=True, exist_ok=True)
            probe = d / f".probe-{os.getpid()}"
            probe.write_text("")
            probe.unlink()
            return d
        except OSError:
            continue
    raise RuntimeError("no writable folder for the compiled rig loop (set RIGSIM_CACHE_DIR)")


def numba_supported(version: str = numba.__version__) -> bool:
    """Whether ``version`` lies within :data:`NUMBA_CHECKED` (major, minor inclusive)."""
    major_minor = tuple(int(x) for x in version.split(".")[:2])
    return NUMBA_CHECKED[0] <= major_minor <= NUMBA_CHECKED[1]


def _controller_folders() -> dict[str, Path]:
    """The folder of each registered controller's module, by its package path below ``rigsim``
    (``controllers/runtime``), found without importing the controllers: an entry point names a scenario
    table's model (light), which names its controller class by ``module:Class``."""
    out = {}
    for ep in entry_points(CONTROLLER_GROUP).values():
        module = str(getattr(ep.load(), "controller", "")).partition(":")[0].strip()
        spec = importlib.util.find_spec(module) if module else None
        if spec is not None and spec.origin:
            out[module.rpartition(".")[0].removeprefix("rigsim.").replace(".", "/")] = Path(spec.origin).resolve().parent
    return dict(sorted(out.items()))


def kernel_folders() -> dict[str, Path]:
    """Every folder holding a kernel module, by its path below the rigsim package (the shipped cache's
    folder names), with its place in this install."""
    own = {f.partition("/")[0]: PACKAGE / f.partition("/")[0] for f in RIGSIM_KERNEL_FILES}
    return {**own, **_controller_folders()}


def kernel_files() -> tuple[Path, ...]:
    """The sources compiled into the rig loop: rigsim's kernel modules and every Python file beside a
    registered controller's module (its kernels call each other's)."""
    return tuple(PACKAGE / f for f in RIGSIM_KERNEL_FILES) + tuple(
        f for d in _controller_folders().values() for f in sorted(d.glob("*.py")))


def sources_digest(tree: Path | None = None) -> str:
    """The digest the caches are valid for: every kernel module and the span modules' template, of this
    install or of the same files in ``tree`` (a copy laid out as an install: what a build compiled)."""
    files = (*kernel_files(), PACKAGE / "engine" / "loopgen.py")
    if tree is not None:
        folders = {folder.resolve(): key for key, folder in kernel_folders().items()}
        folders[PACKAGE / "engine"] = "engine"
        files = tuple(tree / "rigsim" / folders[f.resolve().parent] / f.name for f in files)
    return jit.sources_digest(files)


def drop_stale_caches(files: tuple[Path, ...] | None = None, stamp: Path = STAMP) -> bool:
    """Delete numba's caches of ``files`` (default: the kernel modules, :func:`kernel_files`) and the span
    modules with theirs when their sources changed since the digest in ``stamp``; returns whether it did.
    An unwritable tree is left as it is."""
    digest = sources_digest() if files is None else jit.sources_digest(files)
    files = kernel_files() if files is None else files
    try:
        if stamp.exists() and stamp.read_text().strip() == digest:
            return False
        for f in files:
            drop_cache_of(f)
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(digest + "\n")
    except OSError:
        return False
    try:
        loops = cache_dir()
    except RuntimeError:
        return True
    for old in (*loops.glob("rigsim_loop_*"), *_loops_cache_dir(loops).glob("rigsim_loop_*")):
        old.unlink(missing_ok=True)
    return True


_ready = False


def ensure_ready() -> None:
    """Once per process, before the first kernel compiles or loads: drop stale caches, then copy the
    shipped cache in where it applies."""
    global _ready
    if not _ready:
        _ready = True
        drop_stale_caches()
        install()


def _cache_dir_for(py_file: Path) -> Path:
    """The folder numba keeps the cache of ``py_file``'s kernels in, asked of numba's own locators."""
    from numba.core.caching import CacheImpl  # numba: loaded only where needed

    for cls in CacheImpl._locator_classes:
        locator = cls.from_function(_cache_dir_for, str(py_file))
        if locator is not None:
            return Path(locator.get_cache_path())
    raise RuntimeError(f"numba has no cache folder for {py_file}")


def drop_cache_of(py_file: Path) -> None:
    """Delete numba's cache files (index and data) of the kernels of ``py_file``, wherever numba keeps them."""
    try:
        folder = _cache_dir_for(py_file)
    except RuntimeError:
        return
    for cached in folder.glob(f"{py_file.stem}.*.nb[ic]"):
        cached.unlink(missing_ok=True)


def index_present(dispatcher) -> bool:
    """Whether numba's cache index of a compiled function exists on disk (its dispatcher's index path:
    not a public API, so any surprise counts as present, and a changed numba only costs a notice)."""
    try:
        return Path(dispatcher._cache._cache_file._index_path).exists()
    except AttributeError:
        return True


def _destinations() -> dict[str, Path]:
    """Where each shipped folder goes: the kernel folders by numba's locators, the span modules' by
    :func:`cache_dir` (numba's own folder there, too)."""
    out = {key: _cache_dir_for(next(folder.glob("*.py"))) for key, folder in kernel_folders().items()}
    out["loops"] = _loops_cache_dir(cache_dir())
    return out


def _loops_cache_dir(loops: Path) -> Path:
    """Where numba keeps the span modules' caches. They may not exist yet (no file for numba's locators to
    ask about): numba keeps them in ``__pycache__`` beside the modules (``loops`` is writable) unless
    ``NUMBA_CACHE_DIR`` says otherwise."""
    if numba.config.CACHE_DIR:
        from numba.core.caching import UserProvidedCacheLocator  # numba: loaded only where needed

        return Path(numba.config.CACHE_DIR) / UserProvidedCacheLocator.get_suitable_cache_subpath(
            str(loops / "rigsim_loop.py"))
    return loops / "__pycache__"


def _this_process() -> dict[str, str]:
    return {"numba": numba.__version__, "python": sys.implementation.cache_tag, "machine": platform.machine(),
            "system": sys.platform, "cpu": str(numba.config.CPU_NAME)}


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _index_version(path: Path):
    """The numba version that wrote an index file (its first pickle), None when unreadable."""
    try:
        with open(path, "rb") as f:
            return pickle.load(f)
    except (OSError, pickle.UnpicklingError, EOFError, ValueError):
        return None


def _copy(src: Path, dst: Path) -> None:
    atomic_copy(src, dst)  # sweep workers may install the same file at once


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
        return "the kernel sources changed since it was built (python -m rigsim.engine.kernel_cache rebuilds it)"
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
        folder, _, name = rel.rpartition("/")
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
                _copy(shipped / r, dst_dir / r.rpartition("/")[2])
        except OSError:
            continue
        copied += 1
    return copied


def copy_source_tree(dest: Path, shipped_cache: bool) -> Path:
    """A copy of this source tree in ``dest`` laid out as an install has it (``rigsim/`` with its
    ``controllers``, ``models`` and ``scenarios``), without ``__pycache__``, with or without the shipped
    cache (the build, its tests, ``bench/end_to_end.py``'s first runs)."""
    skip = ("__pycache__", *(() if shipped_cache else ("kernel_cache",)))
    shutil.copytree(PACKAGE, dest / "rigsim", ignore=shutil.ignore_patterns(*skip))
    for name in ("controllers", "models", "scenarios"):  # found, not imported
        src = Path(importlib.util.find_spec(f"rigsim.{name}").origin).resolve().parent
        target = dest / "rigsim" / name
        if not target.exists():
            shutil.copytree(src, target, ignore=shutil.ignore_patterns(*skip))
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
        for folder, src in [*((key, tree / "rigsim" / key) for key in kernel_folders()), ("loops", loops)]:
            (staged / folder).mkdir(parents=True, exist_ok=True)
            for f in sorted((src / "__pycache__").glob("*.nb[ic]")):
                shutil.copyfile(f, staged / folder / f.name)
                files[f"{folder}/{f.name}"] = _sha256(f)
        built_with = {**_this_process(), "cpu": "generic"}
        # the digest of the copy compiled (the live tree may change while the build runs)
        manifest = {"built_with": built_with, "sources": sources_digest(tree), "files": files}
        (staged / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
        if out.exists():
            shutil.rmtree(out)
        shutil.move(staged, out)
    return manifest


if __name__ == "__main__":
    if not numba_supported():
        sys.exit(f"numba {numba.__version__} is outside {NUMBA_CHECKED}: check this module's use of numba's cache API")
    m = build()
    size = sum((SHIPPED / r).stat().st_size for r in m["files"])
    print(f"{SHIPPED}: {len(m['files'])} files, {size / 1e6:.2f} MB, numba {m['built_with']['numba']}, "
          f"{m['built_with']['python']}, {m['built_with']['machine']}")
