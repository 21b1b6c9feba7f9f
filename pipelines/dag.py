"""Building the node graphs of a run: content-addressed keys, one node per (stage, unit).

Three graphs run in turn on the same scheduler:

1. **ingestion**: one node per segmenter (key from the detection file's bytes, the targets
   file, ``cfg.ingestion`` and the task). Its value is read back by the driver, which
   writes, per image and ensemble, the union of the segmenters' candidates as a
   ``candidates-<digest>`` entry (the digest of its content);
2. **query caching**: one node per object (key from the model file's bytes, the object's
   models_info entry, ``cfg.query`` and the backend names);
3. **online**: per image ``target_features → matching → refinement → nms``. Each key hashes
   the config section the stage reads, the keys of its inputs (the image's candidates
   digest, its rgb/depth/camera content, the query keys) and the seed. So adding a segmenter
   changes only the images where it contributes candidates, and changing ``matching.k``
   changes matching, refinement and NMS keys only.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from bopbench.pipelines.cache import digest, file_digest, node_key
from bopbench.pipelines.nodes import (STAGE_VERSIONS, NodeContext, NodeSpec, ingestion_node, matching_node, nms_node,
                                      query_caching_node, refinement_node, target_features_node)
from bopbench.stages.config import MethodConfig


def _backend_fields(cfg: MethodConfig) -> dict:
    b = dataclasses.asdict(cfg.backends)
    b.pop("device", None)  # the device must not change results; it is not part of the key
    return b


def stage_config(stage: str, cfg: MethodConfig) -> dict:
    """The config fields ``stage`` reads (hashed into its key)."""
    if stage == "ingestion":
        return {"ingestion": dataclasses.asdict(cfg.ingestion), "task": cfg.task}
    if stage == "query_caching":
        return {"query": dataclasses.asdict(cfg.query), "backends": _backend_fields(cfg)}
    if stage == "target_features":
        return {"target": dataclasses.asdict(cfg.target), "backends": _backend_fields(cfg)}
    if stage == "matching":
        return {"matching": dataclasses.asdict(cfg.matching)}
    if stage == "refinement":
        return {"refinement": dataclasses.asdict(cfg.refinement)}
    if stage == "nms":
        return {"nms": dataclasses.asdict(cfg.nms), "task": cfg.task}
    raise KeyError(stage)


def key_for(stage: str, cfg: MethodConfig, inputs: list[str], seed: int | None = None) -> str:
    return node_key(stage, STAGE_VERSIONS[stage], stage_config(stage, cfg), inputs, seed)


def arrays_digest(arrays: dict[str, np.ndarray]) -> str:
    """Content digest of a dict of arrays (names, dtypes, shapes and bytes)."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(json.dumps([name, a.dtype.str, a.shape]).encode())
        h.update(a.tobytes())
    return h.hexdigest()


# -- offline graphs ------------------------------------------------------------------------------

def ingestion_key(ds, segmenter: str, det_path: Path, cfg: MethodConfig) -> str:
    targets_file = ds.path / ("test_targets_bop19.json" if cfg.task == "localization" else "test_targets_bop24.json")
    tdig = file_digest(targets_file) if targets_file.exists() else "missing"
    return key_for("ingestion", cfg, [f"segmenter:{segmenter}", file_digest(det_path), tdig])


def ingestion_graph(ctx: NodeContext, ds, det_paths: dict[str, Path]) -> tuple[dict, dict[str, str]]:
    """``({key: task}, {segmenter: key})``."""
    graph, keys = {}, {}
    for seg, path in sorted(det_paths.items()):
        k = ingestion_key(ds, seg, path, ctx.cfg)
        graph[k] = (ingestion_node, ctx, NodeSpec(k, seg, arg=str(path)))
        keys[seg] = k
    return graph, keys


def query_key(ds, obj_id: int, cfg: MethodConfig) -> str:
    from bopbench.datasets.bop import model_path

    obj = ds.objects[obj_id]
    info = {"diameter": float(obj.diameter), "sym_d": [np.asarray(s).tolist() for s in obj.symmetries_discrete],
            "sym_c": [{k: np.asarray(v).tolist() for k, v in s.items()} for s in obj.symmetries_continuous]}
    return key_for("query_caching", cfg, [file_digest(model_path(ds.path / "models", obj_id)), digest(info)],
                   cfg.seed)


def query_graph(ctx: NodeContext, ds, obj_ids) -> tuple[dict, dict[int, str]]:
    graph, keys = {}, {}
    for obj_id in sorted(set(int(o) for o in obj_ids)):
        k = query_key(ds, obj_id, ctx.cfg)
        graph[k] = (query_caching_node, ctx, NodeSpec(k, obj_id))
        keys[obj_id] = k
    return graph, keys


# -- online graph ----------------------------------------------------------------------------------

def image_digest(ds, scene_id: int, im_id: int) -> str:
    """Digest of what an image's nodes read: the rgb and depth files and the camera entry."""
    cam = ds.camera(scene_id, im_id)
    parts = [file_digest(ds.image_file(scene_id, im_id)),
             file_digest(ds._find_image(scene_id, ("depth",), im_id, (".png", ".tif", ".tiff"))),
             digest({"K": np.asarray(cam.K).tolist(), "depth_scale": float(cam.depth_scale)})]
    return digest(parts)


@dataclasses.dataclass(frozen=True)
class ImageKeys:
    """The keys of one image's online nodes (for one ensemble)."""

    image: tuple
    candidates: str
    target_features: str
    matching: str
    refinement: str
    nms: str
    query: tuple  # the query keys it reads

    def online(self) -> dict[str, str]:
        return {"target_features": self.target_features, "matching": self.matching,
                "refinement": self.refinement, "nms": self.nms}


def image_keys(cfg: MethodConfig, image: tuple, img_digest: str, cand_key: str,
               query_keys: dict[int, str]) -> ImageKeys:
    q = tuple(query_keys[o] for o in sorted(query_keys))
    tf = key_for("target_features", cfg, [img_digest, cand_key, *q], cfg.seed)
    m = key_for("matching", cfg, [tf, cand_key, *q], cfg.seed)
    r = key_for("refinement", cfg, [m, tf, cand_key, *q], cfg.seed)
    n = key_for("nms", cfg, [r, cand_key])
    return ImageKeys(image, cand_key, tf, m, r, n, q)


def add_image_nodes(graph: dict, ctx: NodeContext, ik: ImageKeys, query_keys: dict[int, str],
                    query_in_graph: bool = False) -> None:
    """Add the four online nodes of one image to ``graph`` (shared keys dedupe)."""
    qk = tuple(sorted((str(o), k) for o, k in query_keys.items()))
    qdeps = list(ik.query) if query_in_graph else []
    im = tuple(int(x) for x in ik.image)
    refs = (("candidates", ik.candidates), ("target_features", ik.target_features), ("matching", ik.matching),
            ("refinement", ik.refinement))
    graph[ik.target_features] = (target_features_node, ctx, NodeSpec(ik.target_features, im, refs, qk), *qdeps)
    graph[ik.matching] = (matching_node, ctx, NodeSpec(ik.matching, im, refs, qk), ik.target_features)
    graph[ik.refinement] = (refinement_node, ctx, NodeSpec(ik.refinement, im, refs, qk), ik.matching)
    graph[ik.nms] = (nms_node, ctx, NodeSpec(ik.nms, im, refs, qk), ik.refinement)
