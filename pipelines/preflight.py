"""Checks of a run's options before anything runs (no dataset read, no tracking run opened).

``bopbench run`` and ``bopbench bench`` call :func:`check_run_options` first: a count that is not
a positive number, a Dask scheduler that does not answer, or an output or cache folder that
cannot be written is a :class:`~bopbench.core.errors.ConfigError` naming the option, the value
and the fix (the CLI prints it and exits with status 2).
"""
from __future__ import annotations

import socket
import tempfile
from pathlib import Path
from urllib.parse import urlsplit

from bopbench.core.errors import ConfigError

# Seconds to wait for a TCP connection to the Dask scheduler before calling it unreachable.
SCHEDULER_CONNECT_SECONDS = 5.0
# The address schemes whose host:port the check connects to (others are left to Dask).
TCP_SCHEMES = ("tcp", "tls")


def check_positive(flag: str, value: int | None, meaning: str) -> None:
    """``value`` is None (the default) or an integer >= 1."""
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ConfigError(f"{flag}: expected {meaning} >= 1, got {value!r}")


def check_parallelism(workers: int | None, scheduler: str | None, threads: int | None) -> None:
    """``--workers`` / ``--scheduler`` / ``--threads``: one scheduler, positive counts."""
    if workers is not None and scheduler is not None:
        raise ConfigError("--workers and --scheduler: give one or the other, not both")
    check_positive("--workers", workers, "a number of worker processes")
    check_positive("--threads", threads, "a number of threads")


def scheduler_host_port(address: str) -> tuple[str, int] | None:
    """``tcp://host:port`` (or ``host:port``) → ``(host, port)``; None for another scheme."""
    parts = urlsplit(address if "://" in address else f"tcp://{address}")
    if parts.scheme not in TCP_SCHEMES:
        return None
    try:
        port = parts.port
    except ValueError:
        port = None
    if not parts.hostname or port is None:
        raise ConfigError(f"--scheduler {address!r}: expected tcp://HOST:PORT (e.g. tcp://10.0.0.5:8786)")
    return parts.hostname, port


def check_scheduler_reachable(address: str, timeout: float = SCHEDULER_CONNECT_SECONDS) -> None:
    """A TCP connection to the scheduler's address opens within ``timeout`` seconds."""
    hp = scheduler_host_port(address)
    if hp is None:
        return
    try:
        with socket.create_connection(hp, timeout=timeout):
            pass
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        raise ConfigError(f"--scheduler {address}: no Dask scheduler answers at {hp[0]}:{hp[1]} ({why}); "
                          "start one there (`dask scheduler`), or drop --scheduler to run on this machine") from None


def check_writable_folder(flag: str, folder: Path | str) -> None:
    """A file can be written in ``folder``, or in the nearest folder above it that exists (where
    the run would make it). Nothing is left behind: the probe file is removed, no folder made."""
    p = Path(folder)
    probe = p
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise ConfigError(f"{flag} {p}: cannot write there (a file of that name is in the way: {probe}); "
                          "give a writable folder")
    try:
        with tempfile.NamedTemporaryFile(dir=probe, prefix=".bopbench-write-check-"):
            pass
    except OSError as exc:
        raise ConfigError(f"{flag} {p}: cannot write there ({exc.strerror or type(exc).__name__} in {probe}); "
                          "give a writable folder") from None


def check_run_values(workers: int | None, scheduler: str | None, threads: int | None, limit_images: int | None,
                     out_dir: Path | str, cache_dir: Path | str) -> None:
    """Every check above, on the values of ``run`` / ``bench``'s options."""
    check_parallelism(workers, scheduler, threads)
    check_positive("--limit-images", limit_images, "a number of images")
    if scheduler is not None:
        check_scheduler_reachable(scheduler)
    check_writable_folder("--out", out_dir)
    check_writable_folder("--cache", cache_dir)


def check_run_options(opts) -> None:
    """:func:`check_run_values` on a :class:`~bopbench.pipelines.run.RunOptions`."""
    check_run_values(opts.workers, opts.scheduler, opts.threads, opts.limit_images, opts.out_dir, opts.cache_dir)
