"""The torch device of the online stages (``backends.device``): ``cpu``, ``cuda`` or ``cuda:N``.

Every torch computation of the feature backends and of matching (correspondence search,
triplet sampling, pruning, Kabsch, scoring) runs there; refinement (Open3D ICP) stays on the
CPU. A device that is not there is an error, never a silent fallback to the CPU.
"""
from __future__ import annotations

import re

import torch

from bopbench.core.errors import BackendError, ConfigError

_SPEC = re.compile(r"^(cpu|cuda)(?::(\d+))?$")


def device_kind(spec: str) -> str:
    """``"cpu"`` or ``"cuda"``: what the stage cache keys hold (results may differ between kinds in
    the last bits; GPUs of one kind are taken as interchangeable). ConfigError on a bad spec."""
    m = _SPEC.match(str(spec).strip()) if isinstance(spec, str) else None
    if m is None or (m.group(1) == "cpu" and m.group(2) is not None):
        raise ConfigError(
            f"backends.device: {spec!r} is not a device; expected 'cpu', 'cuda' or 'cuda:N' (N = GPU index)"
        )
    return m.group(1)


def torch_device(spec: str) -> torch.device:
    """``torch.device`` for ``spec``, checked: BackendError when CUDA (or GPU N) is not available."""
    kind = device_kind(spec)
    if kind == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        build = f"torch {torch.__version__}" + (" (a CPU-only build)" if torch.version.cuda is None else "")
        raise BackendError(
            f"backends.device={spec!r}: CUDA is not available here ({build}); "
            "install a CUDA build of torch on a machine with an NVIDIA GPU (docs/clusters.md: GPU), or set backends.device=cpu"
        )
    dev = torch.device(spec.strip())
    n = torch.cuda.device_count()
    if dev.index is not None and dev.index >= n:
        raise BackendError(f"backends.device={spec!r}: no such GPU; this machine has {n} (cuda:0..cuda:{n - 1})")
    return dev
