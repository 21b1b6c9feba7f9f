"""Non-maximum suppression of refined poses by translation distance.

Paper, "Our method" → Non-Maximum Suppression: per image and object, candidates are sorted by
``S_final`` (descending; equal scores keep their input order) and greedily kept unless
their translation lies closer than ``cfg.dist_rel * diameter`` (default 0.1, i.e. 10 % of the
object's diameter; our value: the paper names no threshold, L546) to an already kept pose. 6D
localization keeps the ``N = inst_count`` best survivors; 6D detection keeps all. Invalid poses are dropped first.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from bopbench.core.errors import ConfigError, DataError
from bopbench.stages.config import NMSConfig
from bopbench.stages.refinement import RefinedPose

TASKS = ("localization", "detection")


def _diameter_of(p: RefinedPose, diameter: float | Mapping[int, float] | None) -> float:
    if diameter is None:
        d = float(p.diameter)
    elif isinstance(diameter, Mapping):
        if p.obj_id not in diameter:
            raise DataError(f"nms [diameter]: no diameter given for obj_id {p.obj_id}; known: {sorted(diameter)}")
        d = float(diameter[p.obj_id])
    else:
        d = float(diameter)
    if not d > 0:
        raise DataError(f"nms [diameter]: must be > 0 mm for obj_id {p.obj_id}, got {d}")
    return d


def final_poses(
    refined: list[RefinedPose],
    inst_count: int | None,
    diameter: float | Mapping[int, float] | None,
    cfg: NMSConfig,
    task: str,
) -> list[RefinedPose]:
    """The final poses of one image (or one image and object).

    Args:
        refined: candidate poses, any order; grouped here by (scene_id, im_id, obj_id).
        inst_count: localization: ``N`` kept per group (required); detection: ignored.
        diameter: mm, one value, a ``{obj_id: diameter}`` mapping, or None to use each
            pose's own ``diameter`` field.
        cfg: NMS section (``dist_rel``); task: "localization" | "detection".
    Returns:
        kept poses, groups in ascending (scene_id, im_id, obj_id), each by descending S_final.
    """
    if task not in TASKS:
        raise ConfigError(f"task: unknown task {task!r}; expected one of {TASKS}")
    if task == "localization" and (inst_count is None or inst_count < 1):
        raise DataError(f"nms [inst_count]: localization needs a positive instance count, got {inst_count!r}")
    groups: dict[tuple[int, int, int], list[tuple[int, RefinedPose]]] = {}
    for i, p in enumerate(refined):
        if p.valid and np.isfinite(p.s_final):
            groups.setdefault((p.scene_id, p.im_id, p.obj_id), []).append((i, p))
    out: list[RefinedPose] = []
    for key in sorted(groups):
        cands = sorted(groups[key], key=lambda ip: (-ip[1].s_final, ip[0]))
        kept: list[RefinedPose] = []
        for _, p in cands:
            radius = float(cfg.dist_rel) * _diameter_of(p, diameter)
            if all(np.linalg.norm(np.asarray(p.t) - np.asarray(q.t)) >= radius for q in kept):
                kept.append(p)
            if task == "localization" and len(kept) >= inst_count:
                break
        out.extend(kept)
    return out
