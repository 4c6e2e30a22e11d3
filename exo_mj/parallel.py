"""Independent jobs in parallel — a local process pool or a Dask cluster — with one Ctrl-C policy.

:func:`run_jobs` submits ``fn(*args)`` for every job to an :class:`Executor` and hands each
result to a callback in the parent, in completion order.  Every command that runs
simulations in parallel (``exo-mj sweep``, ``exo-mj table1``, ``scripts/paper_figures.py``)
goes through it, so they all stop the same way on Ctrl-C:

1. no new job starts: jobs not yet started are cancelled;
2. the jobs that are running are interrupted: on the local pool each receives one
   KeyboardInterrupt (a simulation then stops at its next sample and returns the partial
   run with status ``"interrupted"``); on Dask they are cancelled;
3. the parent waits for the interrupted jobs and hands every result that comes back to the
   callback, as for a normal completion (the callback decides what a partial result is worth);
4. KeyboardInterrupt is raised again, for the caller to write what it has and exit.

A second Ctrl-C while the parent waits stops the worker processes at once.  Local workers
see SIGINT only while they run a job, never while they start, import or wait for work, so a
Ctrl-C never prints a worker's traceback or breaks the pool.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor
from concurrent.futures import as_completed as _futures_as_completed
from concurrent.futures import wait as _futures_wait
from pathlib import Path
from typing import Any, Protocol, TypeVar

from .params import ParameterError

K = TypeVar("K")

#: Thread-count variables of numpy's BLAS and OpenMP; local workers get "1" unless the user set them.
THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


class Executor(Protocol):
    """Where jobs execute: a local process pool (:class:`LocalExecutor`) or Dask (:class:`DaskExecutor`)."""

    def submit(self, fn: Callable, /, *args: Any) -> Any:
        """Start ``fn(*args)``; returns a future (``done()``, ``cancelled()``, ``result()``)."""
        ...

    def as_completed(self, futures: Iterable[Any]) -> Iterator[Any]:
        """The futures in the order they finish."""
        ...

    def wait_any(self, futures: list[Any]) -> list[Any]:
        """Block until at least one of ``futures`` is done; return those that are done."""
        ...

    def capacity(self) -> int:
        """How many jobs :func:`run_jobs` keeps submitted at once (a few per worker)."""
        ...

    def interrupt(self, futures: Iterable[Any]) -> Iterator[Any]:
        """Stop the batch (steps 1 and 2 of the module's policy) and yield ``futures`` as they end."""
        ...

    def run_fault(self, exc: BaseException) -> bool:
        """True if ``exc`` (from ``future.result()``) means the job itself killed its workers."""
        ...

    def close(self, *, cancel: bool = False) -> None:
        """Release the workers; ``cancel``: stop what still runs instead of waiting for it."""
        ...

    def describe(self) -> str:
        """Where the jobs run, for a log line."""
        ...


def run_jobs(
    executor: Executor,
    fn: Callable[..., Any],
    jobs: Iterable[tuple[K, tuple]],
    on_result: Callable[[K, Any], None],
    on_error: Callable[[K, BaseException], None] | None = None,
    max_pending: int | None = None,
) -> None:
    """Run ``fn(*args)`` for each ``(key, args)`` of ``jobs`` on ``executor``.

    ``on_result(key, value)`` is called in this process as each job returns; ``on_error(key,
    exc)`` as one raises (without it the exception propagates).  Either callback may raise
    KeyboardInterrupt to stop the batch.  On Ctrl-C the module's policy applies and
    KeyboardInterrupt is raised once every interrupted job's result has been handed to
    ``on_result``.  The executor stays open: its owner closes it.

    Submission is bounded: at most ``max_pending`` jobs (default ``executor.capacity()``, a
    few per worker) are submitted and not yet handed back at any time, and ``jobs`` is read
    lazily, so memory does not grow with the number of jobs.
    """
    cap = max(1, int(max_pending if max_pending is not None else executor.capacity()))
    futures: dict[Any, K] = {}  # submitted and not yet handed to a callback

    def deliver(fut: Any, stopping: bool) -> None:
        key = futures.pop(fut)
        try:
            value = fut.result()
        except KeyboardInterrupt:
            if stopping:
                return
            raise
        except BaseException as exc:  # includes a cancelled job's CancelledError
            if stopping:
                return
            if on_error is None:
                raise
            on_error(key, exc)
            return
        if not stopping:
            on_result(key, value)
            return
        try:
            on_result(key, value)
        except KeyboardInterrupt:
            pass  # already stopping

    it = iter(jobs)
    more = True
    try:
        while True:
            while more and len(futures) < cap:
                job = next(it, None)
                if job is None:
                    more = False
                    break
                key, args = job
                futures[executor.submit(fn, *args)] = key
            if not futures:
                break
            for fut in executor.wait_any(list(futures)):
                deliver(fut, stopping=False)
    except KeyboardInterrupt:
        pending = list(futures)
        try:
            for fut in executor.interrupt(pending):
                deliver(fut, stopping=True)
        except KeyboardInterrupt:  # a second Ctrl-C: do not wait any longer
            executor.close(cancel=True)
            for fut in pending:
                if fut in futures and fut.done():
                    deliver(fut, stopping=True)
        raise


# --------------------------------------------------------------------------- local process pool


def check_workers(workers: int | None) -> int:
    """The number of local worker processes: ``workers``, or the CPU count for None."""
    n = (os.cpu_count() or 1) if workers is None else workers
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ParameterError(f"workers = {workers!r} must be a whole number >= 1")
    return n


def single_threaded_workers() -> None:
    """Make processes spawned from now on use one BLAS/OpenMP thread (unless the user set a count).

    A simulation is single-threaded, but numpy's OpenBLAS starts a thread per core and lets
    it spin after each call (setting up a run solves small linear systems: the reference
    filter's matrix exponential, the human-motion spline), so two workers on two cores fight
    over the cores and scale far below 2×.  Spawned workers inherit the environment; the
    parent's own numpy, already loaded, is unaffected.
    """
    for name in THREAD_VARIABLES:
        os.environ.setdefault(name, "1")


_stop_event: Any = None  # in a local worker: set by the parent when the batch is interrupted


#: How often a worker without a parent-death signal (not Linux) checks that its parent lives [s].
PARENT_WATCH_S = 1.0


def _die_with_parent(parent_pid: int) -> None:
    """End this worker when the parent process dies, however it dies (kill -9 included).

    Linux: prctl(PR_SET_PDEATHSIG, SIGKILL) asks the kernel to send SIGKILL when the parent
    exits; elsewhere a daemon thread polls os.getppid() every PARENT_WATCH_S.  Either way,
    a parent that died before this call is seen at once (the worker is re-parented).
    """
    armed = False
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
            armed = libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent_pid:
        os._exit(1)
    if not armed:
        import threading

        def watch() -> None:
            while os.getppid() == parent_pid:
                time.sleep(PARENT_WATCH_S)
            os._exit(1)

        threading.Thread(target=watch, name="exo-mj-parent-watch", daemon=True).start()


def _init_worker(stop: Any, parent_pid: int | None = None) -> None:
    """Worker initializer: dies with its parent (:func:`_die_with_parent`); SIGINT and SIGTERM
    are ignored except while a job runs (see :func:`_call`)."""
    global _stop_event
    if parent_pid is not None:
        _die_with_parent(parent_pid)
    _stop_event = stop
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)
    if hasattr(signal, "pthread_sigmask"):  # started with SIGINT blocked by LocalExecutor.submit
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})


def _ignore(signum: int, frame: Any) -> None:
    """SIGINT/SIGTERM after a job's first, or after the job: nothing.  A Python handler, not
    SIG_IGN: a signal that arrived just before the switch is then run through this instead of
    CPython printing "Signal 15 ignored due to race condition" for it."""


def _interrupt_once(signum: int, frame: Any) -> None:
    """A job's SIGINT/SIGTERM handler: one KeyboardInterrupt, later ones ignored (a terminal's
    Ctrl-C, a scheduler's SIGTERM to the whole process group and the parent's forwarded SIGINT
    may all arrive while the job writes its partial result)."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _ignore)
    raise KeyboardInterrupt


def _call(fn: Callable, args: tuple) -> Any:
    """Run one job in a local worker, interruptible by SIGINT and SIGTERM."""
    for s in (signal.SIGINT, signal.SIGTERM):  # before the check: a signal sent after it is seen
        signal.signal(s, _interrupt_once)
    try:
        if _stop_event is not None and _stop_event.is_set():
            raise KeyboardInterrupt  # the batch was interrupted before this job started
        return fn(*args)
    finally:
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, _ignore)


class LocalExecutor:
    """A process pool on this machine, ``"spawn"`` context (fresh interpreters: no inherited
    MuJoCo state), workers with one BLAS thread each (:func:`single_threaded_workers`)."""

    def __init__(self, workers: int | None = None) -> None:
        self.workers = check_workers(workers)
        single_threaded_workers()
        ctx = mp.get_context("spawn")
        self._stop = ctx.Event()
        self._pool = ProcessPoolExecutor(
            max_workers=self.workers, mp_context=ctx, initializer=_init_worker, initargs=(self._stop, os.getpid())
        )
        self._procs: dict[int, Any] = {}  # every worker seen; the pool forgets them on shutdown

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close(cancel=exc_type is not None)

    def _processes(self) -> list[Any]:
        # ProcessPoolExecutor has no public way to reach its workers before Python 3.14.
        self._procs.update(getattr(self._pool, "_processes", None) or {})
        return list(self._procs.values())

    def submit(self, fn: Callable, /, *args: Any) -> Any:
        if not hasattr(signal, "pthread_sigmask"):  # pragma: no cover - not POSIX
            return self._pool.submit(_call, fn, args)
        old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})  # submit may start a worker
        try:
            return self._pool.submit(_call, fn, args)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)

    def as_completed(self, futures: Iterable[Any]) -> Iterator[Any]:
        return _futures_as_completed(list(futures))

    def wait_any(self, futures: list[Any]) -> list[Any]:
        done, _ = _futures_wait(futures, return_when=FIRST_COMPLETED)
        return [f for f in futures if f in done]  # submission order among the finished

    def capacity(self) -> int:
        return 2 * self.workers  # one running and one queued per worker: no worker idles

    def interrupt(self, futures: Iterable[Any]) -> Iterator[Any]:
        self._stop.set()
        # Cancel here, not through shutdown(cancel_futures=True): a future the pool cancels
        # is never "notified", and as_completed would wait for it forever.
        running = [f for f in futures if not f.cancel()]
        procs = self._processes()
        self._pool.shutdown(wait=False)
        for p in procs:  # the terminal's Ctrl-C may not have reached them
            if p.is_alive():
                try:
                    os.kill(p.pid, signal.SIGINT)
                except OSError:
                    pass
        return _futures_as_completed(running)

    def run_fault(self, exc: BaseException) -> bool:
        return False  # a broken pool cannot say which job broke it

    def close(self, *, cancel: bool = False) -> None:
        if cancel:
            procs = self._processes()
            self._pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                p.kill()  # workers ignore SIGTERM between jobs
            for p in procs:
                p.join(timeout=10)
        self._pool.shutdown(wait=True)

    def describe(self) -> str:
        return f"{self.workers} local process{'es' if self.workers != 1 else ''}"


# --------------------------------------------------------------------------- Dask

#: A Dask sweep stops when the cluster has had no workers this long while jobs wait [s].
NO_WORKERS_TIMEOUT_S = 60.0
#: How often it checks [s].
DASK_POLL_S = 1.0
#: How long a tcp:// scheduler address may take to accept a connection before the Client is made [s].
SCHEDULER_CONNECT_TIMEOUT_S = 5.0


class ClusterError(RuntimeError):
    """The Dask cluster cannot run the jobs (no workers for NO_WORKERS_TIMEOUT_S)."""


def _scheduler_address(addr: str) -> str:
    """The scheduler address of ``addr``: itself (``tcp://host:port`` or ``host:port``), or the
    ``address`` of a scheduler file (JSON, written by ``dask scheduler --scheduler-file``);
    ParameterError for anything else, before a Client is made."""
    import json
    import re

    p = Path(addr)
    if p.exists():
        try:
            doc = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ParameterError(f"scheduler file {p} is not JSON: {' '.join(str(exc).split())}") from None
        if not isinstance(doc, dict) or not isinstance(doc.get("address"), str):
            raise ParameterError(
                f'scheduler file {p} has no "address" string (write it with dask scheduler --scheduler-file)'
            )
        addr = doc["address"]
    proto, sep, _ = addr.partition("://")
    if sep and proto not in ("tcp", "") and re.fullmatch(r"[a-z][a-z0-9+]*", proto):
        return addr  # tls://, ucx://, inproc://: Dask's own address forms
    if not re.fullmatch(r"([a-z][a-z0-9+]*://)?[^\s/:]+:\d{1,5}", addr):
        raise ParameterError(f"--scheduler {addr!r} is neither a scheduler file nor an address like tcp://host:8786")
    return addr


def _check_reachable(addr: str) -> None:
    """ParameterError if a tcp:// (or bare host:port) scheduler does not accept a connection."""
    import socket

    proto, _, rest = addr.rpartition("://")
    if proto not in ("", "tcp"):
        return  # tls://, ucx://, inproc://: left to Dask
    host, _, port = rest.rpartition(":")
    try:
        with socket.create_connection((host, int(port)), timeout=SCHEDULER_CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        raise ParameterError(f"cannot connect to the Dask scheduler {addr!r}: {exc.strerror or exc}") from None


class DaskExecutor:
    """Dask distributed: ``DaskExecutor("tcp://host:8786")``, a scheduler file, or a Client.

    Workers need exo_mj installed (and every file a job reads or writes, at the same paths).
    A client it was given stays open on close.
    """

    def __init__(self, scheduler: Any) -> None:
        try:
            import distributed
        except ImportError as exc:
            raise ParameterError(f"--scheduler needs Dask: pip install -e .[dask] ({exc})") from None
        self._distributed = distributed
        self._futures: list[Any] = []
        if isinstance(scheduler, distributed.Client):
            self.client, self._owned = scheduler, False
        else:
            addr = _scheduler_address(str(scheduler))
            _check_reachable(addr)
            try:
                self.client = distributed.Client(address=addr, timeout="10s", set_as_default=False)
            except (OSError, TimeoutError, ValueError) as exc:
                raise ParameterError(f"cannot connect to the Dask scheduler {addr!r}: {exc}") from None
            self._owned = True

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close(cancel=exc_type is not None)

    def submit(self, fn: Callable, /, *args: Any) -> Any:
        fut = self.client.submit(fn, *args, pure=False)
        # Only unfinished futures, for close(cancel=True): a held future keeps its result alive
        # on the cluster, so keeping every one would grow with the number of jobs.
        self._futures = [f for f in self._futures if not f.done()]
        self._futures.append(fut)
        return fut

    def as_completed(self, futures: Iterable[Any]) -> Iterator[Any]:
        return self._distributed.as_completed(list(futures), loop=self.client.loop)

    def _workers(self) -> dict[str, Any]:
        return self.client.scheduler_info().get("workers", {})

    def capacity(self) -> int:
        try:
            threads = sum(int(w.get("nthreads", 1)) for w in self._workers().values())
        except Exception:  # the scheduler did not answer: a modest batch
            threads = 0
        return max(8, 2 * threads)

    def wait_any(self, futures: list[Any]) -> list[Any]:
        """As the protocol says; raises ClusterError once the cluster has had no workers for
        NO_WORKERS_TIMEOUT_S while jobs wait (Dask itself would wait for ever)."""
        idle_since = None
        next_check = time.monotonic() + DASK_POLL_S
        while True:
            done = [f for f in futures if f.done()]
            if done:
                return done
            time.sleep(0.02)  # a Client has no wait-with-timeout that works without being the default
            if time.monotonic() < next_check:
                continue
            next_check = time.monotonic() + DASK_POLL_S
            if self._workers():
                idle_since = None
            elif idle_since is None:
                idle_since = time.monotonic()
            elif time.monotonic() - idle_since > NO_WORKERS_TIMEOUT_S:
                raise ClusterError(
                    f"the Dask cluster at {self.client.scheduler.address} has had no workers for "
                    f"{NO_WORKERS_TIMEOUT_S:g} s; start workers (dask worker ADDRESS) or run without --scheduler"
                )

    def interrupt(self, futures: Iterable[Any]) -> Iterator[Any]:
        futures = list(futures)
        running = [f for f in futures if not f.done()]
        if running:
            self.client.cancel(running)  # a Dask task cannot be interrupted, only dropped
        return iter([f for f in futures if f.done()])

    def run_fault(self, exc: BaseException) -> bool:
        return isinstance(exc, self._distributed.KilledWorker)  # the task killed worker after worker

    def close(self, *, cancel: bool = False) -> None:
        if cancel and self._futures:
            self.client.cancel(self._futures)
        self._futures = []
        if self._owned:
            self.client.close()

    def describe(self) -> str:
        return f"Dask scheduler {self.client.scheduler.address}"


def check_executor_args(workers: int | None, scheduler: Any) -> None:
    """``workers`` is for the local pool, ``scheduler`` for Dask: not both."""
    if scheduler is not None and workers is not None:
        raise ParameterError("--workers sets the local process pool; with --scheduler the Dask cluster has the workers")
    if scheduler is None:
        check_workers(workers)


def make_executor(workers: int | None = None, scheduler: Any = None) -> LocalExecutor | DaskExecutor:
    """The local process pool, or Dask when ``scheduler`` is given (an address, file or Client)."""
    check_executor_args(workers, scheduler)
    return DaskExecutor(scheduler) if scheduler is not None else LocalExecutor(workers)
