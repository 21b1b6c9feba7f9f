"""Simulated 2D segmenters: default detections with known, distinct error profiles.

Each segmenter turns the ground truth of one image (visible masks, visibility) into BOP
default detections (``Detection`` with an RLE segmentation, a score and a per-image time):

- ``oracle``: every visible instance, mask = its visible GT mask, score 1.
- ``tight``: eroded masks; misses small and heavily occluded instances, most instances of
  one "weak" object, and a random few; scores well calibrated (they follow the mask's IoU
  with the truth).
- ``bloated``: dilated masks that bleed into neighbours, sometimes one mask over two
  touching instances; misses most instances of one "blind" object (never tight's weak one)
  and a random few that ``tight`` finds (the same per-instance draw, the other end of it),
  so that the union of ``tight`` and ``bloated`` recovers instances that either alone misses.
- ``noisy``: jittered masks, many false positives (right region with a wrong object, blobs on
  the background), and scores unrelated to quality, so a wrong mask can outrank a right one.

Everything is drawn from generators seeded by (dataset seed, segmenter, scene, image), so a
segmenter's output on an image does not depend on the others or on the order of images.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from bopbench.core.rle import mask_bbox, mask_to_rle
from bopbench.datasets.types import Detection

# tight: erosion radius (px), minimum visible fraction / visible pixels it can detect, and the
# per-instance draw below which it misses an instance anyway.
TIGHT_ERODE_PX = 3
TIGHT_MIN_VISIB_FRACT = 0.45
TIGHT_MIN_PX = 900
TIGHT_RANDOM_MISS = 0.12
TIGHT_WEAK_MISS = 0.6
# bloated: dilation radius (px), probability of merging two touching instances, the draw above
# which it misses an instance, and how often it misses its blind object.
BLOATED_DILATE_PX = 6
BLOATED_MERGE_PROB = 0.35
BLOATED_RANDOM_MISS_ABOVE = 0.88
BLOATED_BLIND_MISS = 0.85
# Smallest visible area (px) any imperfect segmenter can detect.
MIN_DETECTABLE_PX = 80
# noisy: detection rate of true instances, wrong-object duplicates per instance, background blobs.
NOISY_DETECT = 0.85
NOISY_WRONG_OBJECT = 0.5
NOISY_BLOBS = (2, 6)
# Per-image run time ranges (s) of each segmenter.
TIMES_S = {"oracle": (0.10, 0.14), "tight": (0.25, 0.35), "bloated": (0.15, 0.25), "noisy": (0.35, 0.50)}


@dataclass(frozen=True)
class ImageTruth:
    """The ground truth a segmenter sees in one image.

    obj_ids: (N,) per instance; masks_visib: N (H, W) bool visible masks; visib_fract: (N,);
    all_obj_ids: the dataset's object ids (for wrong labels).
    """

    scene_id: int
    im_id: int
    obj_ids: tuple
    masks_visib: tuple
    visib_fract: tuple
    all_obj_ids: tuple


def _disk(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _det(truth: ImageTruth, obj_id: int, mask: np.ndarray, score: float, time_s: float) -> Detection:
    return Detection(scene_id=truth.scene_id, image_id=truth.im_id, category_id=int(obj_id),
                     score=round(float(score), 4), bbox=tuple(mask_bbox(mask)),
                     segmentation=mask_to_rle(mask), time=time_s)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    u = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / u) if u else 0.0


def instance_draws(seed: int, truth: ImageTruth) -> np.ndarray:
    """(N,) uniform draws per instance shared by ``tight`` and ``bloated`` (their complementary misses)."""
    return np.random.default_rng([seed, 7777, truth.scene_id, truth.im_id]).random(len(truth.obj_ids))


def blind_object(seed: int, all_obj_ids: tuple) -> int:
    """The object ``bloated`` mostly fails to see (chosen by the seed)."""
    return _two_objects(seed, all_obj_ids)[0]


def weak_object(seed: int, all_obj_ids: tuple) -> int | None:
    """The object ``tight`` mostly fails to see (chosen by the seed; never bloated's blind one,
    None for a one-object dataset)."""
    return _two_objects(seed, all_obj_ids)[1]


def _two_objects(seed: int, all_obj_ids: tuple) -> tuple[int, int | None]:
    ids = sorted(all_obj_ids)
    perm = np.random.default_rng([seed, 4242]).permutation(len(ids))
    return int(ids[perm[0]]), (int(ids[perm[1]]) if len(ids) > 1 else None)


def oracle(truth: ImageTruth, rng: np.random.Generator, seed: int) -> list[Detection]:
    """Every instance with visible pixels; mask = visible GT mask; score 1."""
    t = round(float(rng.uniform(*TIMES_S["oracle"])), 4)
    return [_det(truth, o, m, 1.0, t) for o, m in zip(truth.obj_ids, truth.masks_visib) if m.any()]


def tight(truth: ImageTruth, rng: np.random.Generator, seed: int) -> list[Detection]:
    """Eroded masks; misses small / occluded instances and a weak object; score ~ IoU with the truth."""
    t = round(float(rng.uniform(*TIMES_S["tight"])), 4)
    draws = instance_draws(seed, truth)
    weak = weak_object(seed, truth.all_obj_ids)
    out = []
    for o, m, vf, u in zip(truth.obj_ids, truth.masks_visib, truth.visib_fract, draws):
        n = int(m.sum())
        miss_weak = o == weak and rng.random() < TIGHT_WEAK_MISS
        if (n < max(TIGHT_MIN_PX, MIN_DETECTABLE_PX) or vf < TIGHT_MIN_VISIB_FRACT or u < TIGHT_RANDOM_MISS
                or miss_weak):
            continue
        e = cv2.erode(m.astype(np.uint8), _disk(TIGHT_ERODE_PX)).astype(bool)
        if not e.any():
            continue
        score = np.clip(_iou(e, m) + rng.normal(0.0, 0.03), 0.05, 0.99)
        out.append(_det(truth, o, e, score, t))
    return out


def bloated(truth: ImageTruth, rng: np.random.Generator, seed: int) -> list[Detection]:
    """Dilated masks (bleeding into neighbours), merged neighbours, a blind object."""
    t = round(float(rng.uniform(*TIMES_S["bloated"])), 4)
    draws = instance_draws(seed, truth)
    blind = blind_object(seed, truth.all_obj_ids)
    kernel = _disk(BLOATED_DILATE_PX)
    keep = []
    for i, (o, m, u) in enumerate(zip(truth.obj_ids, truth.masks_visib, draws)):
        miss_blind = o == blind and rng.random() < BLOATED_BLIND_MISS
        if m.sum() < MIN_DETECTABLE_PX or u > BLOATED_RANDOM_MISS_ABOVE or miss_blind:
            continue
        keep.append(i)
    grown = {i: cv2.dilate(truth.masks_visib[i].astype(np.uint8), kernel).astype(bool) for i in keep}
    merged_into: dict[int, int] = {}
    for a in keep:
        for b in keep:
            if b <= a or a in merged_into or b in merged_into:
                continue
            if np.any(grown[a] & truth.masks_visib[b]) and rng.random() < BLOATED_MERGE_PROB:
                big, small = (a, b) if truth.masks_visib[a].sum() >= truth.masks_visib[b].sum() else (b, a)
                grown[big] = grown[big] | grown[small]
                merged_into[small] = big
    out = []
    for i in keep:
        if i in merged_into:
            continue
        m = truth.masks_visib[i]
        score = np.clip(0.45 + 0.5 * _iou(grown[i], m) + rng.normal(0.0, 0.05), 0.05, 0.99)
        out.append(_det(truth, truth.obj_ids[i], grown[i], score, t))
    return out


def noisy(truth: ImageTruth, rng: np.random.Generator, seed: int) -> list[Detection]:
    """Jittered masks, wrong-object duplicates and background blobs; uncalibrated scores."""
    t = round(float(rng.uniform(*TIMES_S["noisy"])), 4)
    h, w = truth.masks_visib[0].shape if truth.masks_visib else (480, 640)
    others = list(truth.all_obj_ids)
    out = []
    any_obj = np.zeros((h, w), bool)
    for o, m in zip(truth.obj_ids, truth.masks_visib):
        any_obj |= m
        if m.sum() < MIN_DETECTABLE_PX or rng.random() > NOISY_DETECT:
            continue
        mm = m.astype(np.uint8)
        r = int(rng.integers(1, 4))
        mm = cv2.dilate(mm, _disk(r)) if rng.random() < 0.5 else cv2.erode(mm, _disk(r))
        dx, dy = (int(v) for v in rng.integers(-3, 4, size=2))
        mm = cv2.warpAffine(mm, np.float32([[1, 0, dx], [0, 1, dy]]), (w, h), flags=cv2.INTER_NEAREST)
        if mm.any():
            out.append(_det(truth, o, mm.astype(bool), rng.uniform(0.15, 0.85), t))
        wrong = [x for x in others if x != o]
        if wrong and rng.random() < NOISY_WRONG_OBJECT:
            out.append(_det(truth, int(rng.choice(wrong)), m, rng.uniform(0.3, 1.0), t))
    for _ in range(int(rng.integers(NOISY_BLOBS[0], NOISY_BLOBS[1] + 1))):
        blob = np.zeros((h, w), np.uint8)
        c = (int(rng.integers(40, w - 40)), int(rng.integers(40, h - 40)))
        axes = (int(rng.integers(15, 70)), int(rng.integers(15, 70)))
        cv2.ellipse(blob, c, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        blob = blob.astype(bool) & ~any_obj
        if blob.sum() >= MIN_DETECTABLE_PX and others:
            out.append(_det(truth, int(rng.choice(others)), blob, rng.uniform(0.2, 0.95), t))
    return out


SEGMENTERS: dict[str, Callable[[ImageTruth, np.random.Generator, int], list[Detection]]] = {
    "oracle": oracle, "tight": tight, "bloated": bloated, "noisy": noisy,
}


def simulate(name: str, truth: ImageTruth, seed: int) -> list[Detection]:
    """Detections of segmenter ``name`` on one image (deterministic for seed, scene, image)."""
    if name not in SEGMENTERS:
        from bopbench.core.errors import ConfigError

        raise ConfigError(f"unknown simulated segmenter {name!r}; known: {', '.join(SEGMENTERS)}")
    idx = list(SEGMENTERS).index(name)
    rng = np.random.default_rng([seed, 100 + idx, truth.scene_id, truth.im_id])
    return SEGMENTERS[name](truth, rng, seed)
