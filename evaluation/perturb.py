"""Estimates made from GT poses, exact or perturbed, to check and benchmark the evaluation.

:func:`perturbed_estimates` is the input of the agreement check with the BOP toolkit and of
the benchmark: GT poses with rotations and translations of mixed sizes (from none to far
off), some instances swapped (an estimate placed at another instance of the same object),
some GT instances without any estimate, extra estimates of lower score, random scores.
"""
from __future__ import annotations

import numpy as np

from bopbench.core.transforms import axis_angle_to_R
from bopbench.datasets.types import Estimate


def gt_estimates(dataset, time_s: float = 0.5) -> list[Estimate]:
    """One estimate per GT instance of every image of the dataset, at the GT pose, score 1."""
    out = []
    for sid in dataset.scene_ids:
        for iid in dataset.image_ids(sid):
            for g in dataset.gt(sid, iid):
                out.append(Estimate(sid, iid, g.obj_id, 1.0, np.array(g.R), np.array(g.t), time_s))
    return out


def _random_axis(rng: np.random.Generator) -> np.ndarray:
    a = rng.normal(size=3)
    return a / np.linalg.norm(a)


def perturbed_estimates(dataset, seed: int = 0, p_missing: float = 0.15, p_swap: float = 0.15,
                        p_extra: float = 0.2, p_wrong_obj: float = 0.0, score_levels: int = 0,
                        n_off_target: int = 0) -> list[Estimate]:
    """GT poses perturbed at random (see the module docstring); deterministic by ``seed``.

    Per GT instance: with ``p_missing`` no estimate; else one estimate whose pose is the GT
    pose of this instance (or, with ``p_swap``, of another instance of the same object in the
    image), rotated by an angle drawn from {0, 1..5, 5..20, 20..180} degrees about a random
    axis through the model origin and shifted by {0, 1..10, 10..60, 60..300} mm; plus, with
    ``p_extra``, a second, worse-scored far-off estimate. Times are per image, equal on its rows.

    Detection-style extras (off by default): with ``p_wrong_obj`` per GT instance, an estimate
    at its pose labelled with another object of the dataset (a false positive, or an object
    absent from the image); ``score_levels > 0`` rounds scores to that many levels (ties);
    ``n_off_target`` rows for images that do not exist (ignored by the evaluation).
    """
    rng = np.random.default_rng(seed)
    out = []
    obj_ids = list(dataset.obj_ids)
    for sid in dataset.scene_ids:
        for iid in dataset.image_ids(sid):
            gts = dataset.gt(sid, iid)
            t_img = float(np.round(rng.uniform(0.05, 2.0), 4))
            for g in gts:
                if p_wrong_obj > 0 and len(obj_ids) > 1 and rng.random() < p_wrong_obj:
                    other = [o for o in obj_ids if o != g.obj_id]
                    out.append(Estimate(sid, iid, int(other[int(rng.integers(len(other)))]),
                                        float(rng.uniform(0.0, 1.0)), np.asarray(g.R, dtype=np.float64),
                                        np.asarray(g.t, dtype=np.float64), t_img))
            for k, g in enumerate(gts):
                if rng.random() < p_missing:
                    continue
                src = g
                same = [h for j, h in enumerate(gts) if h.obj_id == g.obj_id and j != k]
                if same and rng.random() < p_swap:
                    src = same[int(rng.integers(len(same)))]
                ang = [0.0, rng.uniform(1, 5), rng.uniform(5, 20), rng.uniform(20, 180)][int(rng.integers(4))]
                dist = [0.0, rng.uniform(1, 10), rng.uniform(10, 60), rng.uniform(60, 300)][int(rng.integers(4))]
                R = axis_angle_to_R(_random_axis(rng), np.deg2rad(ang)) @ np.asarray(src.R)
                t = np.asarray(src.t, dtype=np.float64) + dist * _random_axis(rng)
                out.append(Estimate(sid, iid, g.obj_id, float(rng.uniform(0.1, 1.0)), R, t, t_img))
                if rng.random() < p_extra:
                    R2 = axis_angle_to_R(_random_axis(rng), np.deg2rad(rng.uniform(0, 60))) @ np.asarray(g.R)
                    t2 = np.asarray(g.t, dtype=np.float64) + rng.uniform(0, 80) * _random_axis(rng)
                    out.append(Estimate(sid, iid, g.obj_id, float(rng.uniform(0.0, 0.5)), R2, t2, t_img))
    if n_off_target and out:
        sid = dataset.scene_ids[0]
        missing = max(dataset.image_ids(sid)) + 1000
        for k in range(n_off_target):
            e = out[int(rng.integers(len(out)))]
            out.append(Estimate(sid, missing + k, e.obj_id, e.score, e.R, e.t, 0.25))
    if score_levels > 0:
        out = [Estimate(e.scene_id, e.im_id, e.obj_id, float(np.round(e.score * score_levels) / score_levels),
                        e.R, e.t, e.time) for e in out]
    order = rng.permutation(len(out))  # rows of an image need not be contiguous
    return [out[i] for i in order]
