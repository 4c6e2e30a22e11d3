"""Stop requests: Ctrl-C (SIGINT) and SIGTERM are one and the same request to stop.

Batch schedulers (a SLURM time limit), ``timeout`` and ``docker stop`` send SIGTERM, a
terminal sends SIGINT.  While :func:`handled` is active both raise KeyboardInterrupt in the
main thread, so every command stops as it does on Ctrl-C (its partial outputs are written
and marked ``interrupted``); the exit code is then 128 + the signal number (130 for SIGINT,
143 for SIGTERM), as a shell reports a process killed by that signal.

Inside :func:`deferred` a stop request is only recorded: the block that writes a run's files
finishes (bounded: every Rerun flush has a timeout), so a file is never cut mid-way by a signal.

This module imports only the standard library: the command line installs the handlers
before it imports anything heavy, so a Ctrl-C during start-up gives no traceback either.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_received: list[int] = []


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _raise(signum: int, frame) -> None:
    _received.append(signum)
    raise KeyboardInterrupt


def _record(signum: int, frame) -> None:
    _received.append(signum)


@contextmanager
def handled() -> Iterator[None]:
    """SIGINT and SIGTERM raise KeyboardInterrupt while the block runs (main thread only;
    elsewhere a no-op); the previous handlers come back afterwards."""
    if not _main_thread():
        yield
        return
    old = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    _received.clear()
    for s in STOP_SIGNALS:
        signal.signal(s, _raise)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextmanager
def deferred() -> Iterator[list[int]]:
    """Record, do not act on, SIGINT and SIGTERM while the block runs; yields the list of the
    signals that arrived in it.  The previous handlers come back afterwards."""
    arrived: list[int] = []
    if not _main_thread():
        yield arrived
        return
    old = {s: signal.getsignal(s) for s in STOP_SIGNALS}

    def record(signum: int, frame) -> None:
        arrived.append(signum)
        _record(signum, frame)

    for s in STOP_SIGNALS:
        signal.signal(s, record)
    try:
        yield arrived
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextmanager
def held() -> Iterator[None]:
    """A stop request that arrives in the block is acted on at its end (KeyboardInterrupt).

    For calls into C code that runs Python callbacks and swallows what they raise: numba's
    compiler and cache loader call back into Python, and a KeyboardInterrupt raised there is
    printed as "Exception ignored" and lost, so the stop request would be ignored."""
    with deferred() as arrived:
        yield
    if arrived:
        raise KeyboardInterrupt


def stop_exit_code() -> int:
    """128 + the last stop signal received (130 when none was: a KeyboardInterrupt raised in code)."""
    return 128 + int(_received[-1] if _received else signal.SIGINT)


def exit_on_stop(code: int) -> None:
    """From now on a SIGINT or SIGTERM ends the process at once with ``code``: for the moments
    after a command has finished (its files are complete and fsync'ed), so that a late Ctrl-C
    neither prints a traceback from the interpreter's shutdown nor changes the exit code."""
    if _main_thread():
        for s in STOP_SIGNALS:
            signal.signal(s, lambda _s, _f: os._exit(code))


def caused_by_interrupt(exc: BaseException | None) -> bool:
    """True if a KeyboardInterrupt is in ``exc``'s chain of causes: a stop request that arrived
    while an extension module initialised or compiled (MuJoCo, numba) may come back as that
    library's own error, e.g. ImportError("initialization failed")."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False
