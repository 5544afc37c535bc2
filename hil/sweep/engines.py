"""Where sweep points run: in this process, a local process pool, or a Dask cluster.

Every engine has one method that matters, ``run(fn, tasks, lost, chunk)``: it calls
``fn(task)`` for every task on the workers and yields the results as they complete (in
completion order). Tasks travel in chunks of ``chunk()`` tasks (asked again for every chunk,
so the caller can size them from the point times it sees: one message per chunk instead of
one per point), at most :data:`INFLIGHT_PER_WORKER` chunks per worker are out at a time, and
tasks are drawn from the iterable only as results come back, so memory does not grow with the
sweep. A chunk whose worker died is rerun task by task, each alone; a task that still cannot
complete after :data:`ATTEMPTS` tries yields ``lost(task, reason)`` instead, and the sweep
goes on.
"""
from __future__ import annotations

import contextlib
import itertools
import multiprocessing as mp
import os
import select
import signal
import threading
import time
import urllib.parse
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

#: times a task is started before a dying worker is blamed on it
ATTEMPTS = 3
#: chunks in flight per worker (one running, one queued, so no worker waits for the next)
INFLIGHT_PER_WORKER = 2


def default_workers() -> int:
    """The cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def apply_chunk(fn: Callable, tasks: list) -> list:
    """``[fn(t) for t in tasks]``, on a worker; ``fn.batch(tasks)`` where ``fn`` has one (the
    same results, done chunk-wise, e.g. decoding every task before running any)."""
    batch = getattr(fn, "batch", None)
    return batch(tasks) if batch is not None else [fn(t) for t in tasks]


def _noop() -> None:
    return None


def _worker_init(sweep_pid: int) -> None:
    """A pool worker's set-up: Ctrl-C is the parent's (it stops dispatching, keeps the table
    and ends the workers), and the worker ends when the sweep's process does, however it
    ended (SIGKILL included: the worker holds the forkserver's and the resource tracker's
    pipes, so those would live on with it)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_exit_with, args=(sweep_pid,), daemon=True,
                     name="hil-sweep-parent-watch").start()


def _exit_with(pid: int) -> None:
    """Wait for process ``pid`` to end, then end this process at once."""
    fd = None
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        os._exit(1)
    except (AttributeError, OSError):  # no pidfd (not Linux, an old kernel): poll
        pass
    if fd is not None:
        select.select([fd], [], [])  # readable once the process has ended
        os._exit(1)
    while True:
        time.sleep(1.0)
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            os._exit(1)
        except OSError:
            pass


def _chunker(tasks: Iterable, chunk) -> Callable[[], list]:
    source = iter(tasks)
    size = chunk if callable(chunk) else (lambda: chunk)
    return lambda: list(itertools.islice(source, max(1, int(size()))))


class Inline:
    """Every task in this process, one after another (``--workers 0``: for debugging, and a
    baseline without any scheduling)."""

    kind = "inline"
    workers = 1

    def describe(self) -> dict:
        return {"kind": self.kind, "workers": 1}

    def start(self) -> None:
        pass

    def run(self, fn: Callable, tasks: Iterable, lost: Callable[[Any, str], Any],
            chunk=1) -> Iterator:
        for task in tasks:
            yield fn(task)

    def close(self) -> None:
        pass


class ProcessPool:
    """``workers`` local processes (forkserver where available, so a worker never inherits
    the parent's threads); a pool broken by a dying worker is replaced, and the tasks it held
    are rerun one at a time so that only the task that kills its worker is lost."""

    kind = "process_pool"

    def __init__(self, workers: int | None = None,
                 preload: tuple[str, ...] = ("hil.sweep.runner", "hil.session",
                                              "hil.bilateral_session")) -> None:
        self.workers = int(workers or default_workers())
        if self.workers < 1:
            raise ValueError("workers must be >= 1")
        methods = mp.get_all_start_methods()
        self._ctx = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
        if self._ctx.get_start_method() == "forkserver":
            self._ctx.set_forkserver_preload(list(preload))
        self._pool: ProcessPoolExecutor | None = None

    def describe(self) -> dict:
        return {"kind": self.kind, "workers": self.workers,
                "start_method": self._ctx.get_start_method()}

    def start(self) -> None:
        """Start the workers now (not at the first task), so start-up is timed apart."""
        pool = self._pool or self._fresh()
        wait([pool.submit(_noop) for _ in range(self.workers)])

    def _fresh(self) -> ProcessPoolExecutor:
        self._kill()
        self._pool = ProcessPoolExecutor(self.workers, mp_context=self._ctx,
                                         initializer=_worker_init, initargs=(os.getpid(),))
        return self._pool

    def _kill(self) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        procs = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(5)

    def run(self, fn: Callable, tasks: Iterable, lost: Callable[[Any, str], Any],
            chunk=1) -> Iterator:
        take = _chunker(tasks, chunk)
        limit = INFLIGHT_PER_WORKER * self.workers
        first = [c for c in (take() for _ in range(limit)) if c]
        if not first:
            return
        pool = self._pool or self._fresh()
        pending: dict = {}
        broken: deque = deque()

        def submit(part) -> bool:
            # a worker that died since the last wait breaks the pool for submit() as well:
            # the part then goes with the other tasks of the broken pool
            try:
                pending[pool.submit(apply_chunk, fn, part)] = part
            except BrokenProcessPool:
                broken.extend((t, 1) for t in part)
                return False
            return True

        try:
            for i, part in enumerate(first):
                if not submit(part):  # the rest join the broken pool's tasks
                    for rest in first[i + 1:]:
                        broken.extend((t, 1) for t in rest)
                    break
            while pending or broken:
                results = []
                if pending:
                    done, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in done:
                        part = pending.pop(fut)
                        try:
                            results += fut.result()
                        except BrokenProcessPool:
                            broken.extend((t, 1) for t in part)
                        except Exception as exc:  # noqa: BLE001 - e.g. a task that cannot pickle
                            results += [lost(t, f"{type(exc).__name__}: {exc}") for t in part]
                if broken:
                    for part in pending.values():
                        broken.extend((t, 1) for t in part)
                    pending.clear()
                    self._fresh()
                    yield from self._isolate(fn, broken, lost)
                    pool = self._pool or self._fresh()
                yield from results
                while len(pending) < limit and not broken:
                    part = take()
                    if not part or not submit(part):
                        break
        finally:
            if pending:
                self._kill()

    def _isolate(self, fn, broken: deque, lost) -> Iterator:
        """Rerun the tasks of a broken pool one at a time (a fresh pool after each death)."""
        while broken:
            task, attempt = broken.popleft()
            try:
                assert self._pool is not None  # _fresh() made one
                result = self._pool.submit(fn, task).result()
            except BrokenProcessPool:
                self._fresh()
                if attempt + 1 >= ATTEMPTS:
                    result = lost(task, f"worker process died ({ATTEMPTS} attempts)")
                else:
                    broken.appendleft((task, attempt + 1))
                    continue
            except Exception as exc:  # noqa: BLE001
                result = lost(task, f"{type(exc).__name__}: {exc}")
            yield result

    def close(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)


class DaskCluster:
    """A running ``dask.distributed`` scheduler at ``address`` (``tcp://HOST:PORT``).

    Chunks go out in bounded batches (``inflight``, default two per worker thread) and
    results come back as they complete. The scheduler reassigns the work of a worker that
    dies (up to its ``allowed-failures``); a chunk that still fails (``KilledWorker``, a lost
    connection) is resubmitted task by task, and a task that fails alone is lost.
    """

    kind = "dask"

    def __init__(self, address: str, inflight: int | None = None,
                 timeout_s: float = 30.0) -> None:
        try:
            from distributed import Client
        except ImportError:
            raise RuntimeError("--scheduler needs dask.distributed: "
                               "pip install 'smith-hil[sweep]'") from None
        self.address = address
        _check_address(address)
        if address.startswith("tcp://"):
            _probe(address, timeout_s)
        self.client = Client(address, timeout=f"{timeout_s}s", set_as_default=False)
        try:
            self.client.wait_for_workers(1, timeout=timeout_s)
        except BaseException:
            with contextlib.suppress(Exception):
                self.client.close(timeout=timeout_s)
            raise
        self.workers = max(1, sum(self.client.nthreads().values()))
        self.inflight = int(inflight or INFLIGHT_PER_WORKER * self.workers)
        self._tag = uuid.uuid4().hex[:8]
        # one count per engine, not per run(): a sweep calls run() twice (the plan, then the
        # points), and a key the scheduler still holds from the first call would hand the
        # second one its old result (a plan result read as a point's row)
        self._counter = itertools.count()

    def next_key(self) -> str:
        """A task key no earlier submission of this engine has used."""
        return f"hil-sweep-{self._tag}-{next(self._counter)}"

    def describe(self) -> dict:
        return {"kind": self.kind, "scheduler": self.address, "workers": self.workers,
                "inflight": self.inflight}

    def start(self) -> None:
        pass

    def run(self, fn: Callable, tasks: Iterable, lost: Callable[[Any, str], Any],
            chunk=1) -> Iterator:
        from distributed import as_completed

        take = _chunker(tasks, chunk)
        owner: dict = {}

        def submit(part: list):
            fut = self.client.submit(apply_chunk, fn, part, pure=False,
                                     key=self.next_key())
            owner[fut.key] = (fut, part)
            return fut

        first = [c for c in (take() for _ in range(self.inflight)) if c]
        if not first:
            return
        stream = as_completed([submit(c) for c in first], loop=self.client.loop)
        try:
            for fut in stream:
                _, part = owner.pop(fut.key)
                try:
                    results = fut.result()
                except Exception as exc:  # noqa: BLE001 - KilledWorker, a lost connection
                    if len(part) > 1:
                        for t in part:
                            stream.add(submit([t]))
                        results = []
                    else:
                        results = [lost(part[0], f"{type(exc).__name__}: {exc}")]
                fut.release()
                nxt = take()
                if nxt:
                    stream.add(submit(nxt))
                yield from results
        finally:
            if owner:
                self.client.cancel([f for f, _ in owner.values()])
                owner.clear()

    def close(self) -> None:
        self.client.close()


def _check_address(address: str) -> None:
    """``tcp://HOST:PORT`` or ``tls://HOST:PORT`` with a port in 1-65535, else ValueError (a
    scheduler of another process cannot be ``inproc://``)."""
    url = urllib.parse.urlsplit(address)
    if url.scheme not in ("tcp", "tls"):
        raise ValueError(f"a scheduler of another process is tcp://HOST:PORT or "
                         f"tls://HOST:PORT, not {url.scheme}://")
    try:
        port = url.port
    except ValueError:
        port = None
    if not url.hostname or port is None or not 0 < port < 65536:
        raise ValueError("expected tcp://HOST:PORT with a port number in 1-65535")


def _probe(address: str, timeout_s: float) -> None:
    """Ask ``address`` for its identity over dask's protocol, all within ``timeout_s``: a
    service that accepts but does not answer as a scheduler is refused (TimeoutError,
    RuntimeError) before a Client is made, so none is left half-made."""
    import asyncio

    from distributed.comm import connect

    async def identity():
        comm = await connect(address, timeout=timeout_s)
        try:
            await comm.write({"op": "identity"})
            return await comm.read()
        finally:
            comm.abort()

    try:
        reply = asyncio.run(asyncio.wait_for(identity(), timeout_s))
    except TimeoutError:
        raise TimeoutError(f"no dask scheduler answered within {timeout_s:g} s (the port "
                           f"accepts connections but does not speak dask's protocol)") from None
    except OSError:
        raise
    except Exception as exc:  # noqa: BLE001 - whatever a foreign protocol makes dask raise
        raise RuntimeError(f"not a dask scheduler ({type(exc).__name__})") from None
    kind = reply.get("type") if isinstance(reply, dict) else None
    if kind != "Scheduler":
        raise RuntimeError(f"not a dask scheduler (it says it is {kind!r})")


def make_engine(workers: int | None = None, scheduler: str | None = None):
    """A :class:`DaskCluster` for ``scheduler``, else a :class:`ProcessPool` of ``workers``
    (``0``: :class:`Inline`)."""
    if scheduler:
        return DaskCluster(scheduler)
    if workers == 0:
        return Inline()
    return ProcessPool(workers)
