"""Building the node graphs of a run: content-addressed keys, one node per (stage, unit).

Three graphs run in turn on the same scheduler:

1. **ingestion**: one node per segmenter (key from the detection file's bytes, the targets
   file, ``cfg.ingestion`` and the task). Its value is read back by the driver, which
   writes, per image and ensemble, the union of the segmenters' candidates as a
   ``candidates-<digest>`` entry (the digest of its content);
2. **query caching**: one node per object (key from the model file's bytes, the object's
   models_info entry, ``cfg.query`` and the backend names);
3. **online**: per candidate mask ``target_features → matching → refinement``, then per
   image (and ensemble) ``nms`` (the online stages of :data:`bopbench.pipelines.registry.REGISTRY`,
   whose ``StageSpec.inputs`` say what each key hashes). Each key hashes the config section the stage reads, the
   keys of its inputs (the image's rgb/depth/camera content, the candidate's content, its
   object's query key) and the seed where the stage draws random numbers. So ensembles
   that share a mask share its nodes (the union of segmenters a and b costs only its NMS
   once a and b ran), adding a segmenter adds the nodes of its own masks and the NMS of the
   images where it contributes, and changing ``matching.k`` changes matching, refinement and
   NMS keys only.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from bopbench.pipelines.cache import digest, file_digest, node_key
from bopbench.pipelines.code_version import stage_code_version
from bopbench.pipelines.nodes import NodeContext, NodeSpec, run_node
from bopbench.pipelines.registry import REGISTRY, Registry
from bopbench.stages.config import MethodConfig
from bopbench.stages.segmentation_ingestion import candidate_digest


def stage_config(stage: str, cfg: MethodConfig, registry: Registry = REGISTRY) -> dict:
    """The config fields ``stage`` reads (hashed into its key; ``StageSpec.config``)."""
    return registry.spec(stage).config(cfg)


def key_for(stage: str, cfg: MethodConfig, inputs: list[str], seed: int | None = None,
            registry: Registry = REGISTRY) -> str:
    return node_key(stage, stage_code_version(stage, registry=registry), stage_config(stage, cfg, registry),
                    inputs, seed)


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
    targets_file = ds.targets_file(cfg.task)
    tdig = file_digest(targets_file) if targets_file.exists() else "missing"
    return key_for("ingestion", cfg, [f"segmenter:{segmenter}", file_digest(det_path), tdig])


def ingestion_graph(ctx: NodeContext, ds, det_paths: dict[str, Path]) -> tuple[dict, dict[str, str]]:
    """``({key: task}, {segmenter: key})``."""
    graph, keys = {}, {}
    for seg, path in sorted(det_paths.items()):
        k = ingestion_key(ds, seg, path, ctx.cfg)
        graph[k] = (run_node, ctx, NodeSpec(k, seg, arg=str(path), stage="ingestion"))
        keys[seg] = k
    return graph, keys


def query_key(ds, obj_id: int, cfg: MethodConfig) -> str:
    obj = ds.objects[obj_id]
    info = {"diameter": float(obj.diameter), "sym_d": [np.asarray(s).tolist() for s in obj.symmetries_discrete],
            "sym_c": [{k: np.asarray(v).tolist() for k, v in s.items()} for s in obj.symmetries_continuous]}
    spec = REGISTRY.spec("query_caching")
    return key_for("query_caching", cfg, [file_digest(ds.model_file(obj_id)), digest(info)],
                   cfg.seed if spec.seeded else None)


def query_graph(ctx: NodeContext, ds, obj_ids) -> tuple[dict, dict[int, str]]:
    graph, keys = {}, {}
    for obj_id in sorted(set(int(o) for o in obj_ids)):
        k = query_key(ds, obj_id, ctx.cfg)
        graph[k] = (run_node, ctx, NodeSpec(k, obj_id, stage="query_caching"))
        keys[obj_id] = k
    return graph, keys


# -- online graph ----------------------------------------------------------------------------------

def image_digest(ds, scene_id: int, im_id: int) -> str:
    """Digest of what an image's nodes read: the rgb and depth files and the camera entry."""
    cam = ds.camera(scene_id, im_id)
    parts = [file_digest(ds.image_file(scene_id, im_id)),
             file_digest(ds.depth_file(scene_id, im_id)),
             digest({"K": np.asarray(cam.K).tolist(), "depth_scale": float(cam.depth_scale)})]
    return digest(parts)


@dataclasses.dataclass(frozen=True)
class CandidateKeys:
    """The keys of one candidate's nodes, per online stage of the registry (``keys``; also read
    as attributes: ``ck.matching``). ``index`` is its position in the image's candidates entry of
    the ensemble at hand (the node reads it from there); the keys do not depend on it."""

    index: int
    obj_id: int
    digest: str
    keys: tuple  # ((stage, key), ...) in registry order

    def key(self, stage: str) -> str:
        return dict(self.keys)[stage]

    def __getattr__(self, name: str) -> str:
        keys = dict(self.__dict__.get("keys", ()))
        if name in keys:
            return keys[name]
        raise AttributeError(f"CandidateKeys has no stage {name!r} (stages: {', '.join(keys)})")


@dataclasses.dataclass(frozen=True)
class ImageKeys:
    """The keys of one image's online nodes (for one ensemble)."""

    image: tuple
    candidates: str  # the image's candidates entry (the ensemble's union)
    cands: tuple  # CandidateKeys, in the candidates entry's order
    image_nodes: tuple  # ((stage, key), ...): the image's per-image stages (nms)
    query: tuple  # the query keys it reads
    cand_stages: tuple  # the per-candidate stages, in registry order

    @property
    def final(self) -> str:
        """The key of the node whose value is the image's final poses (the last per-image stage)."""
        return self.image_nodes[-1][1]

    @property
    def nms(self) -> str:
        return dict(self.image_nodes)["nms"]

    def online(self) -> dict[str, list[str]]:
        """Stage → the keys of this image's nodes of that stage (registry order)."""
        out = {stage: [c.key(stage) for c in self.cands] for stage in self.cand_stages}
        for stage, k in self.image_nodes:
            out[stage] = [k]
        return out


def _online_inputs(spec, known: dict[str, object]) -> list[str]:
    """The key inputs of one online node: ``known`` maps each input name to a key or a list of keys."""
    out: list[str] = []
    for name in spec.inputs:
        v = known[name]
        out.extend(v if isinstance(v, list) else [v])
    return out


def image_keys(cfg: MethodConfig, image: tuple, img_digest: str, cand_key: str, candidates,
               query_keys: dict[int, str], registry: Registry = REGISTRY) -> ImageKeys:
    """Keys of one image's nodes: per candidate the registry's per-candidate stages
    (``target_features → matching → refinement``, from the image's content, the candidate's
    content and its object's query key), then its per-image stages (``nms``, from the
    candidates entry and the refinement keys)."""
    cks = []
    for i, c in enumerate(candidates):
        known: dict[str, object] = {"image": img_digest, "candidate": candidate_digest(c),
                                    "query": query_keys[int(c.obj_id)]}
        keys = []
        for spec in registry.per_candidate():
            known[spec.name] = key_for(spec.name, cfg, _online_inputs(spec, known),
                                       cfg.seed if spec.seeded else None, registry)
            keys.append((spec.name, known[spec.name]))
        cks.append(CandidateKeys(i, int(c.obj_id), known["candidate"], tuple(keys)))
    known = {"candidates": cand_key, **{s.name: [c.key(s.name) for c in cks] for s in registry.per_candidate()}}
    img_nodes = []
    for spec in registry.per_image():
        known[spec.name] = key_for(spec.name, cfg, _online_inputs(spec, known), cfg.seed if spec.seeded else None,
                                   registry)
        img_nodes.append((spec.name, known[spec.name]))
    return ImageKeys(image, cand_key, tuple(cks), tuple(img_nodes), tuple(query_keys[o] for o in sorted(query_keys)),
                     tuple(s.name for s in registry.per_candidate()))


def add_image_nodes(graph: dict, ctx: NodeContext, ik: ImageKeys, query_keys: dict[int, str],
                    registry: Registry = REGISTRY) -> None:
    """Add one image's nodes to ``graph`` (a candidate shared by several ensembles is one node).

    A node's Dask dependencies are the nodes of its ``StageSpec.deps``; its ``NodeSpec.refs``
    name the candidates entry, the candidate's digest and every key of the candidate (per-
    candidate nodes) or ``<stage>:<index>`` of every candidate (per-image nodes)."""
    im = tuple(int(x) for x in ik.image)
    for c in ik.cands:
        qk = ((str(c.obj_id), query_keys[c.obj_id]),)
        refs = (("candidates", ik.candidates), ("candidate", c.digest)) + tuple(c.keys)
        for spec in registry.per_candidate():
            k = c.key(spec.name)
            if k not in graph:
                graph[k] = (run_node, ctx, NodeSpec(k, im, refs, qk, str(c.index), spec.name),
                            *[c.key(d) for d in spec.deps])
    for spec in registry.per_image():
        k = dict(ik.image_nodes)[spec.name]
        refs = (("candidates", ik.candidates),) + tuple((f"{d}:{c.index}", c.key(d)) for d in spec.deps
                                                         for c in ik.cands)
        graph[k] = (run_node, ctx, NodeSpec(k, im, refs, stage=spec.name),
                    *[c.key(d) for d in spec.deps for c in ik.cands])
