"""Ctrl-C and ``kill``: a run that is stopped ends KILLED with exit status 130 (SIGINT) or 143
(SIGTERM), whatever it was doing when the signal came.

A Python signal handler runs between two bytecodes of the main thread, wherever that is: inside
a library's callback (SQLAlchemy's weak-reference callbacks, where Python ignores exceptions), in
the middle of an MLflow write. So the handler installed by :func:`stop_on_signals` raises nothing:
it records the request, and the driver acts on it at its safe points (:func:`check`: between two
nodes, while it waits for the scheduler, before each step of the run's end), where raising
:class:`RunInterrupted` unwinds through code that closes the tracked runs KILLED and leaves the
cache whole (every entry is written to a temporary file and renamed).
"""
from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from typing import Callable

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class RunInterrupted(KeyboardInterrupt):
    """Raised at a safe point after SIGINT or SIGTERM; ``exit_status`` = 128 + the signal number."""

    def __init__(self, signum: int):
        self.signum = int(signum)
        super().__init__(f"signal {signal.Signals(self.signum).name}")

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


_requested: list[int] = []  # the signals received while a handler of stop_on_signals is installed


def requested() -> int | None:
    """The first signal received (its number), or None."""
    return _requested[0] if _requested else None


def check() -> None:
    """A safe point: raise :class:`RunInterrupted` if a stop was requested."""
    if _requested:
        raise RunInterrupted(_requested[0])


def _record(signum, frame) -> None:
    _requested.append(signum)


@contextlib.contextmanager
def stop_on_signals(exit_after: bool = False):
    """Within the block, SIGINT and SIGTERM only record a stop request (see the module doc). After
    it the previous handlers come back and the record is cleared, or, with ``exit_after`` (a process
    that ends when the block does: the console command, which then calls :func:`exit_process`), the
    recording handlers stay. Outside the main thread (where handlers cannot be set) the block runs
    unchanged."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _requested.clear()
    previous = {s: signal.signal(s, _record) for s in SIGNALS}
    try:
        yield
    finally:
        if not exit_after:
            for s, h in previous.items():
                signal.signal(s, h)
            _requested.clear()


def exit_process(status: int) -> None:
    """End this process now with ``status``, or 128 + the signal if one was recorded meanwhile.

    After :func:`run_stoppable` with ``exit_after`` everything is written and closed; ending with
    ``os._exit`` (standard streams and logging flushed) leaves no interpreter shutdown in which a
    late signal, with Python's handlers already gone, would kill the process with no status of ours."""
    import logging

    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    signum = requested()
    os._exit(128 + signum if signum is not None else int(status))


def run_stoppable(work: Callable[[], int], label: str, exit_after: bool = False) -> int:
    """``work()``'s exit status, run under :func:`stop_on_signals` (``exit_after`` as there): a stop at
    a safe point returns 130 (SIGINT) / 143 (SIGTERM) with one line on stderr; a signal that came after
    the last safe point (the work complete and recorded) returns that status too, and says so."""
    with stop_on_signals(exit_after):
        try:
            status = work()
        except RunInterrupted as exc:
            print(f"{label}: interrupted ({exc}); computed nodes are cached, rerun to resume", file=sys.stderr)
            return exc.exit_status
        late = requested()
    if late is not None:
        print(f"{label}: {RunInterrupted(late)} came after the last safe point: the work is complete and "
              "recorded (runs closed before it stay FINISHED)", file=sys.stderr)
        return 128 + late
    return status
