"""What the command line prints besides its results: Python logging, warnings, libraries' noise.

Quiet by default, loud on request (``-v``, ``-vv``; ``-q`` for warnings and errors only):

- bopbench's loggers (``bopbench.*``) print INFO and above; ``-v`` adds DEBUG, ``-q`` keeps WARNING;
- other libraries' loggers (MLflow, Dask, alembic, ...) print WARNING and above; ``-v`` adds their
  INFO, ``-vv`` their DEBUG;
- a Python warning raised by bopbench's own code is printed as one ``warning:`` line; one raised in
  a third-party library (deprecations and the like, nothing the user can act on) is logged at
  DEBUG, so it shows with ``-v`` only;
- MLflow's artifact-download progress bars are off (``MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR``), and so is
  Dask distributed's INFO logging (``DASK_LOGGING__DISTRIBUTED``), unless ``-v`` or the variable is set
  already.

:func:`configure_output` is called once by the CLI's ``main``, before any heavy import.
"""
from __future__ import annotations

import logging
import os
import sys
import warnings
from pathlib import Path

QUIET, NORMAL, VERBOSE, DEBUG = -1, 0, 1, 2
"""Verbosity levels: ``-q``, default, ``-v``, ``-vv``."""

_PACKAGE_ROOT = Path(__file__).resolve().parent.parent
"""The folder holding bopbench's packages (the checkout for an editable install)."""

_THIRD_PARTY = ("mlflow", "alembic", "distributed", "dask", "numba", "urllib3", "matplotlib", "PIL", "trimesh",
                "fsspec", "asyncio", "bokeh", "tornado", "git")


_HANDLER_NAME = "bopbench-console"


class _StderrHandler(logging.StreamHandler):
    """A handler writing to whatever ``sys.stderr`` is when a record is emitted (a caller that swaps
    ``sys.stderr`` after set-up, as a test's capture does, still gets the lines)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


class _Formatter(logging.Formatter):
    """``message`` for INFO from bopbench, ``warning: message`` / ``error: message`` above; with -v
    every line says its time, level and logger."""

    def __init__(self, verbosity: int):
        super().__init__("%(asctime)s %(levelname)s %(name)s: %(message)s" if verbosity >= VERBOSE else "%(message)s",
                         datefmt="%H:%M:%S")
        self.verbosity = verbosity

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        if self.verbosity < VERBOSE and record.levelno >= logging.WARNING:
            return f"{record.levelname.lower()}: {text}"
        return text


def is_own_file(filename: str) -> bool:
    """Whether ``filename`` (a warning's source) is bopbench's own code."""
    try:
        path = Path(filename).resolve()
    except (OSError, ValueError):
        return False
    return path.is_relative_to(_PACKAGE_ROOT) and "site-packages" not in path.relative_to(_PACKAGE_ROOT).parts


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """``warnings.showwarning``: bopbench's own warnings as ``warning:`` lines, others at DEBUG."""
    if is_own_file(filename):
        logging.getLogger("bopbench").warning("%s", message)
    else:
        logging.getLogger("py.warnings").debug("%s:%s: %s: %s", filename, lineno, category.__name__, message)


def configure_output(verbosity: int = NORMAL) -> None:
    """Set up logging, warnings and the libraries' own output for one CLI invocation."""
    handler = _StderrHandler()
    handler.setFormatter(_Formatter(verbosity))
    handler.set_name(_HANDLER_NAME)
    root = logging.getLogger()
    for h in [h for h in root.handlers if h.get_name() == _HANDLER_NAME]:  # a second call replaces the first's
        root.removeHandler(h)
    root.addHandler(handler)  # other handlers (a test's log capture) stay
    root.setLevel(logging.WARNING)
    own = {QUIET: logging.WARNING, NORMAL: logging.INFO}.get(verbosity, logging.DEBUG)
    logging.getLogger("bopbench").setLevel(own)
    logging.getLogger("py.warnings").setLevel(logging.DEBUG if verbosity >= VERBOSE else logging.WARNING)
    libs = {VERBOSE: logging.INFO, DEBUG: logging.DEBUG}.get(min(verbosity, DEBUG), logging.WARNING)
    for name in _THIRD_PARTY:
        logging.getLogger(name).setLevel(libs)
    # MLflow configures its loggers when imported, from this variable (its default is INFO)
    os.environ.setdefault("MLFLOW_LOGGING_LEVEL", "INFO" if verbosity >= VERBOSE else "WARNING")
    if verbosity < VERBOSE:
        os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
        # Dask's distributed sets its loggers from its config when imported (INFO: a LocalCluster's start-up
        # and shut-down chatter); the variable reaches the worker processes too
        os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")
    warnings.showwarning = _show_warning
    if verbosity >= VERBOSE:
        warnings.simplefilter("default")  # deprecations too, each once per place
