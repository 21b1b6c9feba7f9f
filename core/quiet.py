"""Swallowing what a library prints on stdout, safely while other threads do the same.

``contextlib.redirect_stdout`` swaps the process-wide ``sys.stdout``: two threads that enter and
leave it interleaved (thread A saves the real stream, B saves A's buffer, A restores the real one,
B restores A's buffer) leave ``sys.stdout`` pointing at a buffer for good, and every later print is
lost. :func:`quiet_stdout` holds one process-wide lock while the stream is swapped.
"""
from __future__ import annotations

import contextlib
import io
import threading

_LOCK = threading.RLock()


@contextlib.contextmanager
def quiet_stdout():
    """Run the block with ``sys.stdout`` sent to a discarded buffer (one thread at a time)."""
    with _LOCK, contextlib.redirect_stdout(io.StringIO()):
        yield
