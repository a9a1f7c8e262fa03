"""Where evaluations run: inline, a local process pool, or a Ray / Dask cluster; results in submission order."""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any

from rtcontrol.lab.tuning.config import TuningError


class Executor:
    """submit(fn, *args) -> a future with .result(); workers=1 with "process" runs inline in this process.

    "process": concurrent.futures.ProcessPoolExecutor (spawned workers); "dask": a dask.distributed
    Client (at `address`, else a local cluster of `workers` processes); "ray": ray.remote tasks
    (ray.init(address) or a local Ray with `workers` CPUs). Ray and Dask are imported only here.
    """

    def __init__(self, kind: str = "process", workers: int = 1, address: str | None = None) -> None:
        self.kind = kind
        self._close: Callable[[], None] = lambda: None
        # what actually runs in parallel, for the record: --workers only sizes a pool this process starts
        self._workers: Callable[[], int] = lambda: max(1, workers)
        if kind == "process":
            if workers <= 1:
                self.submit = _inline_submit
            else:
                pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
                self.submit = pool.submit  # type: ignore[assignment]
                self._close = lambda: pool.shutdown(wait=True, cancel_futures=True)
        elif kind == "dask":
            try:  # optional dependency, imported only when asked for
                from dask.distributed import Client
            except ImportError as exc:
                raise TuningError("--executor dask needs dask.distributed: pip install 'rtcontrol[dask]'") from exc
            client = Client(address) if address else Client(n_workers=workers, threads_per_worker=1)
            # distributed.Future has .result(); pure=False: never merged with an identical earlier task
            self.submit = lambda fn, *a: client.submit(fn, *a, pure=False)  # type: ignore[assignment]
            self._close = client.close
            # one task per worker thread; an external cluster's size is its own, not --workers
            self._workers = lambda: sum(client.nthreads().values())
        elif kind == "ray":
            try:  # optional dependency, imported only when asked for
                import ray
            except ImportError as exc:
                raise TuningError("--executor ray needs ray: pip install 'rtcontrol[ray]'") from exc
            if not ray.is_initialized():
                ray.init(address=address) if address else ray.init(num_cpus=workers)
            remotes: dict[Callable[..., Any], Any] = {}
            # each task asks for one CPU (below), so the cluster's CPUs are the parallel evaluations
            self._workers = lambda: int(ray.cluster_resources().get("CPU", 0))

            def submit(fn: Callable[..., Any], *a: Any) -> _RayResult:
                if fn not in remotes:
                    remotes[fn] = ray.remote(num_cpus=1)(fn)
                return _RayResult(ray, remotes[fn].remote(*a))

            self.submit = submit  # type: ignore[assignment]
        else:
            raise TuningError(f"unknown executor {kind!r} (process, ray or dask)")

    def map(self, fn: Callable[..., Any], args: Iterable[tuple], on_done: Callable[[], None] | None = None) -> list:
        """Results in submission order (so the outcome never depends on which worker was first)."""
        futures = [self.submit(fn, *a) for a in args]
        out = []
        for fut in futures:
            out.append(fut.result())
            if on_done is not None:
                on_done()
        return out

    @property
    def workers(self) -> int:
        """Evaluations that can run at once: the pool's size, or the cluster's (asked now) for Ray / Dask."""
        return self._workers()

    def describe(self) -> str:
        """`kind, N worker(s)` as the tuning record and the CLI state it."""
        n = self.workers
        unit = {"dask": "worker thread(s) on the cluster", "ray": "CPU(s) on the cluster"}.get(self.kind, "worker(s)")
        return f"{self.kind}, {n} {unit}"

    def close(self) -> None:
        self._close()

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _RayResult:
    """An ObjectRef behind the .result() of a future."""

    def __init__(self, ray: Any, ref: Any) -> None:
        self._ray, self._ref = ray, ref

    def result(self) -> Any:
        return self._ray.get(self._ref)


def _inline_submit(fn: Callable[..., Any], *args: Any) -> Future:
    fut: Future = Future()
    try:
        fut.set_result(fn(*args))
    except BaseException as exc:  # noqa: BLE001 - delivered through the future like a pool would
        fut.set_exception(exc)
    return fut
