"""The compiled rig loop shipped with rigsim (rigsim.engine.kernel_cache): current, used, and safe to skip."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numba
import numpy as np
import pytest

from rigsim.engine import kernel_cache

REPO = Path(__file__).resolve().parent.parent
BUILD = "python -m rigsim.engine.kernel_cache"


def test_numba_is_a_version_the_cache_machinery_was_checked_against():
    """rigsim.engine.kernel_cache reads numba's private cache API: another numba must fail here, not skip."""
    assert kernel_cache.numba_supported(), (f"numba {numba.__version__} is outside {kernel_cache.NUMBA_CHECKED}: "
                                            "check rigsim.engine.kernel_cache against it, then widen NUMBA_CHECKED")
    assert not kernel_cache.numba_supported("0.60.0") and not kernel_cache.numba_supported("1.0.0")


@pytest.fixture(scope="module")
def built_cache(tmp_path_factory):
    """The shipped cache built from these sources, as the release build does (``BUILD``)."""
    out = tmp_path_factory.mktemp("built") / "kernel_cache"
    manifest = kernel_cache.build(out)
    return out, manifest


@pytest.mark.slow
def test_the_build_writes_every_shipped_loop_with_its_manifest(built_cache):
    out, manifest = built_cache
    assert manifest["sources"] == kernel_cache.sources_digest()
    assert manifest["built_with"]["cpu"] == "generic"
    for rel, digest in manifest["files"].items():
        assert kernel_cache._sha256(out / rel) == digest, rel
    indexes = [r for r in manifest["files"] if r.endswith(".nbi")]
    assert sum(r.startswith("loops/") for r in indexes) == 3  # the shipped controller sets: none, PI, PI + GRNN
    folders = {r.rpartition("/")[0] for r in indexes}
    assert {"blocks", "controllers/runtime", "loops"} <= folders  # the blocks', the controllers' and the spans' kernels
    assert not [p for p in out.rglob("*") if p.is_file()
                and p.relative_to(out).as_posix() not in {*manifest["files"], kernel_cache.MANIFEST}]


# the shipped sets, or also every stage of every shipped scenario, counting numba's compilations
_PROBE = """
import sys
import rigsim.base.jit
from numba.core import event
compiled = []
class Count(event.Listener):
    def on_start(self, ev): compiled.append(ev.data["dispatcher"].py_func.__qualname__)
    def on_end(self, ev): pass
event.register("numba:compile", Count())
import rigsim
from rigsim.simulation.shipped import run_shipped_loops
run_shipped_loops(every_scenario=sys.argv[1] == "every-scenario")
print(rigsim.__file__)
print("compiled:", ",".join(compiled))
"""


@pytest.mark.slow
@pytest.mark.parametrize("numba_cache_dir", [False, True])
def test_a_fresh_install_runs_every_shipped_scenario_without_compiling(tmp_path, numba_cache_dir, built_cache):
    """With NUMBA_CACHE_DIR numba keeps every cache there, not in __pycache__, as it does for an install
    it cannot write (a container's root-owned site-packages): the shipped cache goes where numba looks."""
    tree = kernel_cache.copy_source_tree(tmp_path / "tree", shipped_cache=False)
    shutil.copytree(built_cache[0], tree / "rigsim" / "data" / "kernel_cache")
    env = kernel_cache.child_env(tree, RIGSIM_CACHE_DIR=str(tmp_path / "loops"))
    if numba_cache_dir:
        env.update(NUMBA_CACHE_DIR=str(tmp_path / "numba-cache"))
    # the designs this process has recorded (same sources, same keys): the probe then does not import
    # python-control (seconds); they are not what is tested here
    designs = kernel_cache.cache_dir() / "designs"
    if designs.is_dir():
        shutil.copytree(designs, tmp_path / "loops" / "designs")
    # the shipped controller sets only, where the folder is the point; every shipped scenario otherwise
    what = "shipped-sets" if numba_cache_dir else "every-scenario"
    res = subprocess.run([sys.executable, "-c", _PROBE, what], env=env, cwd=tmp_path, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    where, compiled = res.stdout.strip().splitlines()[-2:]
    assert where == str(tree / "rigsim" / "__init__.py")
    assert compiled == "compiled:", f"numba compiled {compiled[len('compiled:'):]} despite the shipped cache"
    indexes = list((tmp_path / ("numba-cache" if numba_cache_dir else "loops")).rglob("rigsim_loop_*.nbi"))
    assert len(indexes) == 3
    assert bool(list((tree / "rigsim" / "blocks" / "__pycache__").glob("*.nbi"))) is not numba_cache_dir


FOLDERS = ("blocks", "controllers/runtime", "loops")


def _fake_shipped(tmp_path: Path, **built_with) -> Path:
    """A shipped cache of two indexes per folder, each with a data file, and a manifest saying this process
    built it from these sources (or ``built_with`` did)."""
    import pickle

    shipped = tmp_path / "shipped"
    files = {}
    for folder in FOLDERS:
        (shipped / folder).mkdir(parents=True)
        for k in (1, 2):
            for name, data in ((f"m{k}.f-{k}.py311.nbi", pickle.dumps(numba.__version__) + b"index"),
                               (f"m{k}.f-{k}.py311.1.nbc", f"data {folder} {k}".encode())):
                (shipped / folder / name).write_bytes(data)
                files[f"{folder}/{name}"] = kernel_cache._sha256(shipped / folder / name)
    manifest = {"built_with": {**kernel_cache._this_process(), **built_with}, "sources": kernel_cache.sources_digest(),
                "files": files}
    (shipped / kernel_cache.MANIFEST).write_text(json.dumps(manifest))
    return shipped


def _manifest(shipped: Path) -> dict:
    return json.loads((shipped / kernel_cache.MANIFEST).read_text())


def _destinations(tmp_path: Path) -> dict[str, Path]:
    return {folder: tmp_path / "dst" / folder for folder in FOLDERS}


def test_install_copies_each_index_with_its_data_files(tmp_path):
    dst, shipped = _destinations(tmp_path), _fake_shipped(tmp_path)
    n = kernel_cache.install(shipped, dst)
    assert n == 2 * len(FOLDERS)
    for rel, digest in _manifest(shipped)["files"].items():
        folder, _, name = rel.rpartition("/")
        assert kernel_cache._sha256(dst[folder] / name) == digest
    assert kernel_cache.install(_fake_shipped(tmp_path / "again"), dst) == 0  # present and current: left alone


@pytest.mark.parametrize("field,value", [("numba", "0.0.1"), ("python", "cpython-399"), ("machine", "riscv64"),
                                         ("cpu", "None")])
def test_install_copies_nothing_built_for_another_process(tmp_path, field, value):
    dst = _destinations(tmp_path)
    assert kernel_cache.install(_fake_shipped(tmp_path, **{field: value}), dst) == 0
    assert not (tmp_path / "dst").exists()


def test_install_copies_nothing_after_a_kernel_changed(tmp_path, monkeypatch):
    shipped = _fake_shipped(tmp_path)  # built from these sources; then a kernel changes
    monkeypatch.setattr(kernel_cache, "sources_digest", lambda: "0" * 64)
    assert kernel_cache.install(shipped, _destinations(tmp_path)) == 0


def test_install_keeps_a_current_index_and_skips_a_damaged_file(tmp_path):
    shipped, dst = _fake_shipped(tmp_path), _destinations(tmp_path)
    files = _manifest(shipped)["files"]
    nbi = sorted(r for r in files if r.startswith("blocks/") and r.endswith(".nbi"))
    kept, damaged = nbi[0].rpartition("/")[2], nbi[1][:-len(".nbi")]
    dst["blocks"].mkdir(parents=True)
    import pickle

    current = pickle.dumps(numba.__version__) + b"numba's own index"
    (dst["blocks"] / kept).write_bytes(current)
    (shipped / f"{damaged}.1.nbc").write_bytes(b"damaged")
    n = kernel_cache.install(shipped, dst)
    assert n == 2 * len(FOLDERS) - 2
    assert (dst["blocks"] / kept).read_bytes() == current
    assert not list(dst["blocks"].glob(f"{damaged.rpartition('/')[2]}.*"))
    # an index numba would refuse (another numba's) is replaced
    (dst["blocks"] / kept).write_bytes(pickle.dumps("0.0.1") + b"old")
    assert kernel_cache.install(shipped, dst) == 1
    assert kernel_cache._sha256(dst["blocks"] / kept) == files[nbi[0]]


def test_the_process_compiles_for_the_generic_cpu():
    assert numba.config.CPU_NAME == "generic" and os.environ["NUMBA_CPU_NAME"] == "generic"


_SIGNALS = """
import sys, numpy as np
from rigsim.simulation.scenario import load_scenario
from rigsim.simulation.simulator import run
r = run(load_scenario("uncompensated", ["duration_s=0.3", "controllers.feedback.enabled=true",
                                        "controllers.grnn.enabled=true"]))
np.savez(sys.argv[1], **{k: np.asarray(v) for k, v in r.signals.items()})
"""


@pytest.mark.slow
def test_generic_and_host_compiles_give_the_same_run_to_the_last_bit(tmp_path):
    """The claim behind compiling for the generic CPU: it changes the speed at most, never a result."""
    runs = {}
    for cpu, extra in (("generic", {}), ("host", {"RIGSIM_HOST_CPU": "1"})):
        env = kernel_cache.child_env(REPO, **extra, RIGSIM_CACHE_DIR=str(tmp_path / cpu))
        out = tmp_path / f"{cpu}.npz"
        res = subprocess.run([sys.executable, "-c", _SIGNALS, str(out)], env=env, cwd=REPO, capture_output=True,
                             text=True, timeout=900)
        assert res.returncode == 0, res.stderr
        runs[cpu] = np.load(out)
    assert len(runs["generic"].files) > 20
    for k in runs["generic"].files:
        np.testing.assert_array_equal(runs["generic"][k], runs["host"][k], err_msg=k)


def test_why_the_shipped_cache_is_not_used_is_said_in_words(tmp_path, monkeypatch):
    """The CLI's compile notice says why (rigsim.apps.cli._compile_notice)."""
    assert kernel_cache.why_not_used(_fake_shipped(tmp_path / "ok")) is None
    assert "numba 0.0.1" in kernel_cache.why_not_used(_fake_shipped(tmp_path / "a", numba="0.0.1"))
    assert kernel_cache.why_not_used(tmp_path / "nothing") == "this install has no shipped compiled loop"
    shipped = _fake_shipped(tmp_path / "b")
    monkeypatch.setattr(kernel_cache, "sources_digest", lambda: "0" * 64)
    assert "python -m rigsim.engine.kernel_cache" in kernel_cache.why_not_used(shipped)
    monkeypatch.setattr(numba.config, "CPU_NAME", None)
    assert "its own CPU" in kernel_cache.why_not_used(shipped)


@pytest.mark.parametrize("module", ["rigsim.engine.kernel_cache", "rigsim.engine.core", "rigsim.blocks.motor",
                                    "rigsim.simulation.simulator", "rigsim.controllers.runtime.feedforward"])
def test_any_rigsim_module_imported_first_compiles_for_the_generic_cpu(module):
    """Whichever module a process imports first, numba is set up for the CPU the shipped cache is built for."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("NUMBA_", "RIGSIM_"))}
    res = subprocess.run([sys.executable, "-c", f"import {module}, numba; print(numba.config.CPU_NAME)"], env=env,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "generic"


def test_the_install_keeps_numba_within_the_checked_versions():
    """pyproject.toml's numba bound and NUMBA_CHECKED say the same: an install cannot bring a numba whose
    cache internals nobody checked."""
    import re
    import tomllib

    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    spec = next(d for d in deps if d.startswith("numba"))
    low, high = re.fullmatch(r"numba>=(\d+)\.(\d+),<(\d+)\.(\d+)", spec.replace(" ", "")).groups() and \
        [tuple(map(int, g)) for g in re.findall(r"(\d+)\.(\d+)", spec)]
    assert low == kernel_cache.NUMBA_CHECKED[0]
    assert high == (kernel_cache.NUMBA_CHECKED[1][0], kernel_cache.NUMBA_CHECKED[1][1] + 1)


def test_the_stale_cache_guard_watches_every_registered_controllers_kernels():
    """The entry points name the controllers' scenario tables; the guard follows each table to its
    controller class's module and watches every file beside it (a controller kernel's edit recompiles)."""
    from rigsim.base.plugins import CONTROLLER_GROUP, entry_points

    folders = kernel_cache.kernel_folders()
    assert folders["controllers/runtime"].name == "runtime", folders
    files = {p.name for p in kernel_cache.kernel_files()}
    for ep in entry_points(CONTROLLER_GROUP).values():
        module = ep.load().controller.partition(":")[0]
        assert module.rpartition(".")[2] + ".py" in files, module


def test_the_stale_cache_guard_watches_every_module_the_rig_loop_compiles_in():
    """Every rigsim module rigsim.engine.core imports is compiled into the loop (its kernels, its
    records' layouts): an edit of one not in RIGSIM_KERNEL_FILES would leave a stale loop cached."""
    import ast

    from rigsim.engine import core

    tree = ast.parse(Path(core.__file__).read_text())
    imported = {n.module for n in tree.body if isinstance(n, ast.ImportFrom) and (n.module or "").startswith("rigsim.")}
    files = {m.removeprefix("rigsim.").replace(".", "/") + ".py" for m in imported} | {"engine/core.py"}
    assert files <= set(kernel_cache.RIGSIM_KERNEL_FILES), files - set(kernel_cache.RIGSIM_KERNEL_FILES)
