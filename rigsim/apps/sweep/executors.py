"""Where the points run: local worker processes (:class:`LocalExecutor`) or a Ray cluster
(:class:`RayExecutor`)."""

from __future__ import annotations

import os
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Callable
import multiprocessing as mp
import socket

from rigsim.base.errors import ScenarioError
from rigsim.base.processes import die_with_parent
from rigsim.simulation.scenario import REPO_ROOT
from rigsim.apps.sweep.point import run_point


class LocalExecutor:
    """Worker processes on this machine (default: one per core). A dead worker breaks the pool; the
    pool is rebuilt and the points it had running are handed back to the runner for a retry."""

    def __init__(self, workers: int | None = None, point: Callable[[dict], dict] = run_point):
        """``point``: what a worker runs for a point (a picklable, module-level function; the tests of
        worker death pass one that dies)."""
        self.workers = workers or os.cpu_count() or 1
        self.point = point
        self._pool = None

    def __enter__(self):
        self._pool = self._new_pool()
        return self

    def __exit__(self, *exc):
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)

    def _new_pool(self):
        # forkserver: workers fork from a clean server process that has imported the simulator and
        # loaded its compiled loop once (fast start, no threads inherited from the CLI's progress
        # bar); spawn where there is no fork
        if "forkserver" in mp.get_all_start_methods():
            ctx = mp.get_context("forkserver")
            ctx.set_forkserver_preload(["rigsim.simulation.simulator", "rigsim.apps.sweep", "rigsim.apps.preload"])
        else:  # pragma: no cover - Windows, macOS default
            ctx = mp.get_context("spawn")
        return ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx, initializer=die_with_parent)

    def map_unordered(self, items: list[tuple[int, dict]], on_result: Callable, on_crash: Callable) -> None:
        """Run the points; ``on_result(i, result)``, or ``on_crash(i, error)`` for a point whose worker died
        twice. When a worker dies, every point it may have been running is retried alone (one at a
        time in a fresh pool), so the retry tells the guilty point from the innocent ones."""
        pending = list(items)
        running: dict = {}
        suspects: list[tuple[int, dict]] = []
        while pending or running:
            while pending and len(running) < 2 * self.workers:
                try:
                    fut = self._pool.submit(self.point, pending[0][1])
                except BrokenProcessPool:  # a worker died since the last wait: its futures fail below
                    break
                running[fut] = pending.pop(0)
            if not running:  # broken with nothing running (the submit above failed): a fresh pool
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = self._new_pool()
                continue
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            broken = False
            for fut in done:
                item = running.pop(fut)
                try:
                    on_result(item[0], fut.result())
                except BrokenProcessPool:
                    broken = True
                    suspects.append(item)
            if broken:
                suspects += list(running.values())
                running.clear()
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = self._new_pool()
        for i, sc in sorted(suspects):
            try:
                res = self._pool.submit(self.point, sc).result()
                # said, not hidden: a worker died while this point may have been running on it
                on_result(i, dict(res, retried="a worker process died while this point may have been running; "
                                              "run again alone, it " + ("completed" if res["status"] == "completed"
                                                                        else res["status"])))
            except BrokenProcessPool:
                on_crash(i, "worker process died (after a retry)")
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = self._new_pool()

RAY_PROBE_TIMEOUT_S = 5.0


def probe_cluster_address(address: str, timeout_s: float = RAY_PROBE_TIMEOUT_S) -> None:
    """Refuse a Ray address where nothing answers before handing it to Ray: ``ray.init`` retries a closed
    port for longer than a user waits (minutes, with no end in sight). ``auto``/``local`` are Ray's to resolve."""
    if address in ("auto", "local"):
        return
    host, _, port = address.split("://", 1)[-1].rstrip("/").rpartition(":")
    host = host.strip("[]")  # an IPv6 literal
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ScenarioError(f"--address {address!r}: expected HOST:PORT (the head node's GCS port, 6379 by "
                            "default) or ray://HOST:PORT (Ray Client, 10001)")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s) as conn:
            if os.environ.get("RAY_USE_TLS", "0").lower() in ("1", "true"):
                return  # a TLS handshake is Ray's to make
            # Ray's head (GCS) and its Ray Client server speak gRPC, i.e. HTTP/2: its server answers the
            # client preface with a SETTINGS frame (RFC 9113 §3.4). Anything else (a web server, a database)
            # would keep ray.init retrying as a closed port does.
            conn.sendall(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0]))
            head = conn.recv(9)
    except OSError as exc:
        why = "no answer within %g s" % timeout_s if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        raise ScenarioError(f"cannot connect to the Ray cluster at --address {address}: nothing answers at "
                            f"{host}:{port} ({why}); start one there (`ray start --head`) or check the address") from None
    if len(head) < 4 or head[3] != 4:
        raise ScenarioError(f"cannot connect to the Ray cluster at --address {address}: {host}:{port} answers, but "
                            "not as a Ray head node (no gRPC there); the head's address is printed by `ray start --head`")


class RayExecutor:
    """The same points on a Ray cluster (``address``), or on a local Ray runtime when none is given."""

    def __init__(self, address: str | None = None, workers: int | None = None):
        self.address = address
        self.workers = workers

    def __enter__(self):
        if self.address:
            probe_cluster_address(self.address)
        try:
            import ray  # Ray: loaded only where needed
        except ImportError:
            raise ScenarioError("--engine ray needs the cluster extra: pip install -e '.[cluster]'") from None
        self.ray = ray
        kw = {"address": self.address} if self.address else {"num_cpus": self.workers or os.cpu_count()}
        repo = str(REPO_ROOT)
        try:
            ray.init(ignore_reinit_error=True, include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": {"PYTHONPATH": repo}} if not self.address else None, **kw)
        except (ConnectionError, RuntimeError, ValueError) as exc:  # no cluster there, or it would not start
            where = f"the Ray cluster at --address {self.address}" if self.address else "a local Ray runtime"
            raise ScenarioError(f"cannot connect to {where}: {exc}") from None
        # a worker that dies is retried once by Ray itself (max_retries=1)
        self._remote = ray.remote(num_cpus=1, max_retries=1)(run_point)
        return self

    def __exit__(self, *exc):
        if not self.address:
            self.ray.shutdown()

    def map_unordered(self, items: list[tuple[int, dict]], on_result: Callable, on_crash: Callable) -> None:
        ray = self.ray
        refs = {self._remote.remote(sc): i for i, sc in items}
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                i = refs.pop(ref)
                try:
                    on_result(i, ray.get(ref))
                except (ray.exceptions.WorkerCrashedError, ray.exceptions.RayTaskError,
                        ray.exceptions.NodeDiedError) as exc:
                    on_crash(i, f"worker process died (after a retry): {type(exc).__name__}")
