"""GPU-aware scheduling on Dask: the nodes that run torch on the GPU ask for a ``GPU`` worker resource.

A stage runs on ``backends.device`` when the config fields its key hashes change with the device
kind (:data:`~bopbench.pipelines.registry.REGISTRY`: query caching, target features, matching, and
refinement with render-and-compare), so the registry's declarations say it once. With
``backends.device=cuda`` every node of such a stage carries the Dask annotation
``resources={"GPU": 1}``; the other nodes (ingestion, NMS, ICP-only refinement) carry none and run on
any worker. On a distributed scheduler a GPU node then runs only on a worker started with
``--resources GPU=1``, at most one at a time per unit declared; the threaded scheduler ignores
annotations. ``docs/scaling.md`` has the launch lines.
"""
from __future__ import annotations

import dataclasses

from bopbench.core.errors import ConfigError
from bopbench.pipelines.cache import stage_of
from bopbench.stages.backends.device import device_kind

GPU_RESOURCE = "GPU"
"""The Dask worker resource a GPU node asks for (``dask worker ... --resources GPU=1``)."""


def device_stages(cfg, registry) -> frozenset[str]:
    """The stages of ``registry`` whose nodes run on ``backends.device`` (their keys hash its kind)."""
    def on(kind: str):
        return dataclasses.replace(cfg, backends=dataclasses.replace(cfg.backends, device=kind))
    return frozenset(s.name for s in registry.stages if s.config(on("cpu")) != s.config(on("cuda")))


@dataclasses.dataclass(frozen=True)
class GpuResources:
    """``resources(key)``: the Dask resources the node of ``key`` asks for (``{}``: none)."""

    stages: frozenset

    def __call__(self, key: str) -> dict:
        return {GPU_RESOURCE: 1} if stage_of(key) in self.stages else {}


def gpu_resources(cfg, registry) -> GpuResources | None:
    """The annotation of a run whose config is ``cfg``: None unless ``backends.device`` is a GPU."""
    if device_kind(cfg.backends.device) != "cuda":
        return None
    return GpuResources(device_stages(cfg, registry))


def check_gpu_workers(client, graph: dict, resources: GpuResources) -> None:
    """ConfigError (never a wait without end) when GPU nodes are to run and no worker declares the resource."""
    if not any(resources(k) for k in graph):
        return
    workers = client.scheduler_info().get("workers", {})
    if not any(w.get("resources", {}).get(GPU_RESOURCE, 0) >= 1 for w in workers.values()):
        raise ConfigError(f"backends.device=cuda on a Dask cluster whose {len(workers)} worker(s) declare no "
                          f"{GPU_RESOURCE} resource: start the GPU workers with `dask worker SCHEDULER "
                          f"--resources {GPU_RESOURCE}=1` (docs/scaling.md), or set backends.device=cpu")
