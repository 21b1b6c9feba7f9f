"""Torch intra-op threads for the stages' small tensor work.

RANSAC's batched ops work on arrays of ~10^4 elements: splitting them over threads buys
nothing, and on a shared CPU (more runnable threads than cores) torch's thread pool waits for
descheduled workers, which made matching 10-20x slower at a load of 3 on 2 cores (XFeat on
one 4 x 224 px batch: 29 ms with one thread, 383 ms with two; on an idle CPU two threads gain
at most 1.5x). The per-candidate stages (target features' visual pass, matching) therefore
run their torch code with one intra-op thread (the pipeline's worker nodes pin every library
to one thread anyway); results do not change. Query caching (large offline batches) keeps
the caller's setting.
"""
from __future__ import annotations

from contextlib import contextmanager

import torch


@contextmanager
def torch_threads(n: int = 1):
    """Run the block with ``n`` torch intra-op threads, then restore the previous number."""
    prev = torch.get_num_threads()
    if prev == n:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(prev)
