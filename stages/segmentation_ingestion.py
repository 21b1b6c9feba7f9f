"""Segmentation ingestion: the candidate masks of every image, from K segmenters.

Paper, "Our method" → Segmentation: for each segmenter keep its top ``M`` masks per image
and object by score; the candidate set is the union over segmenters, with no merging or
filtering of overlapping masks. 6D localization: ``M = N + 1`` (``N`` = the target's
instance count; ``N + m`` or ``factor × N`` by config), only the target objects of the
target images. 6D detection: ``M = 100`` per image and object, masks scored below
``tau_mask = 0.4`` dropped, every object a segmenter reports.

Tie-breaking is deterministic: equal scores keep the order of the detections in the
segmenter's list (``det_index``, ascending). Segmenters are visited in sorted name order.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from bopbench.core.digest import digest
from bopbench.core.errors import ConfigError, DataError
from bopbench.datasets.types import Detection, Target
from bopbench.stages.config import IngestionConfig

TASKS = ("localization", "detection")
M_RULES = ("n_plus", "times")


@dataclass(frozen=True)
class Candidate:
    """One candidate mask of one object in one image.

    Attributes:
        obj_id: the object the segmenter assigned (``category_id``).
        segmenter: name of the segmenter that produced the mask.
        score: the segmenter's confidence (not used by the pose score; passed through).
        mask_rle: ``{"counts": list[int] | str, "size": [H, W]}``, column-major RLE as in the file.
        bbox: ``(x, y, w, h)`` px, as in the file.
        det_index: index of the detection in that segmenter's list (provenance, tie-break).
    """

    obj_id: int
    segmenter: str
    score: float
    mask_rle: dict = field(repr=False)
    bbox: tuple
    det_index: int


@dataclass(frozen=True)
class ImageCandidates:
    """All candidate masks of one image.

    Attributes:
        scene_id, im_id: the image.
        candidates: tuple of :class:`Candidate`, grouped by object (ascending obj_id), then by
            segmenter (sorted names), then by descending score.
        obj_ids: (T,) int64 the objects asked for in this image (localization: the targets;
            detection: every object some segmenter reported here).
        inst_counts: (T,) int64 the instance count ``N`` of each of ``obj_ids``
            (detection: -1, unknown).
        seg_time: seconds of segmentation for this image = sum over segmenters of the
            time each reports for it (-1 if no segmenter reports a time).
        seg_time_by_segmenter: tuple of ``(segmenter, seconds)`` pairs (-1 = unknown).
    """

    scene_id: int
    im_id: int
    candidates: tuple
    obj_ids: np.ndarray
    inst_counts: np.ndarray
    seg_time: float
    seg_time_by_segmenter: tuple = ()

    def inst_count(self, obj_id: int) -> int | None:
        """``N`` for ``obj_id`` (None if not a target of this image or unknown)."""
        hit = np.flatnonzero(self.obj_ids == obj_id)
        if len(hit) == 0 or self.inst_counts[hit[0]] < 0:
            return None
        return int(self.inst_counts[hit[0]])

    def for_object(self, obj_id: int) -> list[Candidate]:
        """The candidates of one object, in stored order."""
        return [c for c in self.candidates if c.obj_id == obj_id]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ImageCandidates):
            return NotImplemented
        return (
            self.scene_id == other.scene_id
            and self.im_id == other.im_id
            and self.candidates == other.candidates
            and np.array_equal(self.obj_ids, other.obj_ids)
            and np.array_equal(self.inst_counts, other.inst_counts)
            and self.seg_time == other.seg_time
            and tuple(self.seg_time_by_segmenter) == tuple(other.seg_time_by_segmenter)
        )

    __hash__ = None  # type: ignore[assignment]

    # -- serialisation (CONTRACTS.md: plain arrays, no objects) ----------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain numeric / string arrays; RLE counts stored as list ints or as the COCO string."""
        cands = self.candidates
        n = len(cands)
        list_counts: list[np.ndarray] = []
        str_counts: list[str] = []
        kind = np.zeros(n, dtype=np.int8)  # 0 = list of ints, 1 = compressed string
        offsets = [0]
        for i, c in enumerate(cands):
            counts = c.mask_rle["counts"]
            if isinstance(counts, (str, bytes)):
                kind[i] = 1
                str_counts.append(counts.decode("ascii") if isinstance(counts, bytes) else counts)
                list_counts.append(np.zeros(0, dtype=np.int64))
            else:
                str_counts.append("")
                list_counts.append(np.asarray(counts, dtype=np.int64).reshape(-1))
            offsets.append(offsets[-1] + len(list_counts[-1]))
        return {
            "scene_id": np.array(self.scene_id, dtype=np.int64),
            "im_id": np.array(self.im_id, dtype=np.int64),
            "obj_ids": np.asarray(self.obj_ids, dtype=np.int64),
            "inst_counts": np.asarray(self.inst_counts, dtype=np.int64),
            "seg_time": np.array(self.seg_time, dtype=np.float64),
            "seg_time_names": np.array([s for s, _ in self.seg_time_by_segmenter], dtype=np.str_).reshape(-1),
            "seg_time_values": np.array([v for _, v in self.seg_time_by_segmenter], dtype=np.float64).reshape(-1),
            "cand_obj_id": np.array([c.obj_id for c in cands], dtype=np.int64),
            "cand_segmenter": np.array([c.segmenter for c in cands], dtype=np.str_).reshape(-1),
            "cand_score": np.array([c.score for c in cands], dtype=np.float64),
            "cand_bbox": np.array([list(c.bbox) for c in cands], dtype=np.float64).reshape(n, 4),
            "cand_det_index": np.array([c.det_index for c in cands], dtype=np.int64),
            "cand_rle_size": np.array([list(c.mask_rle["size"]) for c in cands], dtype=np.int64).reshape(n, 2),
            "cand_rle_kind": kind,
            "cand_rle_str": np.array(str_counts, dtype=np.str_).reshape(-1),
            "cand_rle_counts": np.concatenate(list_counts) if n else np.zeros(0, dtype=np.int64),
            "cand_rle_offsets": np.asarray(offsets, dtype=np.int64),
        }

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray]) -> "ImageCandidates":
        """Inverse of :meth:`to_arrays` (a missing field or wrong dtype: DataError naming it)."""
        from bopbench.stages.feature_records import field_array

        def get(name: str, kinds: str, ndim: int) -> np.ndarray:
            return field_array(d, name, kinds, "candidates entry", "ImageCandidates", ndim)

        obj_id, segmenter, score = get("cand_obj_id", "iu", 1), get("cand_segmenter", "U", 1), get("cand_score", "fiu", 1)
        bboxes, det_index, sizes = get("cand_bbox", "fiu", 2), get("cand_det_index", "iu", 1), get("cand_rle_size", "iu", 2)
        kind, rle_str, rle_counts = get("cand_rle_kind", "iu", 1), get("cand_rle_str", "U", 1), get("cand_rle_counts", "iu", 1)
        off = get("cand_rle_offsets", "iu", 1)
        cands = []
        for i in range(len(obj_id)):
            if int(kind[i]) == 1:
                counts: list[int] | str = str(rle_str[i])
            else:
                counts = [int(x) for x in rle_counts[off[i] : off[i + 1]]]
            cands.append(Candidate(obj_id=int(obj_id[i]), segmenter=str(segmenter[i]), score=float(score[i]),
                                   mask_rle={"counts": counts, "size": [int(x) for x in sizes[i]]},
                                   bbox=tuple(_num(x) for x in bboxes[i]), det_index=int(det_index[i])))
        names, values = get("seg_time_names", "U", 1), get("seg_time_values", "fiu", 1)
        return cls(
            scene_id=int(get("scene_id", "iu", 0)),
            im_id=int(get("im_id", "iu", 0)),
            candidates=tuple(cands),
            obj_ids=get("obj_ids", "iu", 1).astype(np.int64),
            inst_counts=get("inst_counts", "iu", 1).astype(np.int64),
            seg_time=float(get("seg_time", "fiu", 0)),
            seg_time_by_segmenter=tuple((str(s), float(v)) for s, v in zip(names, values)),
        )


def _num(x: float) -> float | int:
    """Give integral bbox values back as int (as they come from JSON), others as float."""
    x = float(x)
    return int(x) if x.is_integer() else x


def masks_per_segmenter(inst_count: int | None, cfg: IngestionConfig, task: str) -> int:
    """``M``: how many masks one segmenter contributes for one object in one image.

    Localization: ``N + cfg.extra_masks`` (``m_rule == "n_plus"``) or
    ``cfg.masks_factor * N`` (``"times"``); detection: ``cfg.detection_max_masks``.
    """
    if task == "detection":
        return int(cfg.detection_max_masks)
    if task != "localization":
        raise ConfigError(f"task: unknown task {task!r}; expected one of {TASKS}")
    if inst_count is None or inst_count < 1:
        raise DataError(
            f"targets [inst_count]: localization needs a positive instance count per target, got {inst_count!r}; "
            "use the BOP19 targets file (test_targets_bop19.json) or task='detection'"
        )
    if cfg.m_rule == "n_plus":
        return int(inst_count) + int(cfg.extra_masks)
    if cfg.m_rule == "times":
        return int(cfg.masks_factor) * int(inst_count)
    raise ConfigError(f"ingestion.m_rule: unknown rule {cfg.m_rule!r}; expected one of {M_RULES}")


def _top(dets: list[tuple[int, Detection]], m: int, min_score: float | None) -> list[tuple[int, Detection]]:
    """Top ``m`` of (index, detection) pairs by descending score, ties by ascending index."""
    if min_score is not None:
        dets = [(i, d) for i, d in dets if d.score >= min_score]
    return sorted(dets, key=lambda p: (-float(p[1].score), p[0]))[: max(m, 0)]


def _wanted(targets: list[Target], cfg: IngestionConfig, task: str) -> dict[tuple[int, int], dict[int, int]]:
    """Which (image, object) pairs are asked for, with N: ``{(scene_id, im_id): {obj_id: N}}`` (detection: no objects)."""
    wanted: dict[tuple[int, int], dict[int, int]] = {}
    for tg in targets:
        key = (int(tg.scene_id), int(tg.im_id))
        objs = wanted.setdefault(key, {})
        if task == "localization":
            if tg.obj_id is None:
                raise DataError(
                    f"targets [obj_id]: localization target for scene {tg.scene_id} image {tg.im_id} has no obj_id; "
                    "use test_targets_bop19.json or task='detection'"
                )
            masks_per_segmenter(tg.inst_count, cfg, task)  # validates inst_count
            objs[int(tg.obj_id)] = max(objs.get(int(tg.obj_id), 0), int(tg.inst_count))
    return wanted


def _index_detections(detections_by_segmenter: dict[str, list[Detection]], wanted: dict) -> tuple[dict, dict]:
    """``(by_seg, seg_times)``: per segmenter, its detections of the wanted images by (scene, image, object),
    keeping list positions, and its segmentation seconds per image (the largest ``time`` reported)."""
    by_seg: dict[str, dict[tuple[int, int, int], list[tuple[int, Detection]]]] = {}
    seg_times: dict[str, dict[tuple[int, int], float]] = {}
    for seg in sorted(detections_by_segmenter):
        table: dict[tuple[int, int, int], list[tuple[int, Detection]]] = {}
        times: dict[tuple[int, int], float] = {}
        for i, det in enumerate(detections_by_segmenter[seg]):
            key = (int(det.scene_id), int(det.image_id))
            if key not in wanted:
                continue
            table.setdefault((key[0], key[1], int(det.category_id)), []).append((i, det))
            if det.time is not None and det.time >= 0:
                times[key] = max(times.get(key, 0.0), float(det.time))
        by_seg[seg] = table
        seg_times[seg] = times
    return by_seg, seg_times


def candidate_masks(
    detections_by_segmenter: dict[str, list[Detection]],
    targets: list[Target],
    cfg: IngestionConfig,
    task: str,
) -> dict[tuple[int, int], ImageCandidates]:
    """The candidate masks of every target image.

    Args:
        detections_by_segmenter: segmenter name -> its parsed detections (any order; the list
            index becomes ``Candidate.det_index``).
        targets: localization: BOP19 targets (``obj_id`` and ``inst_count`` set); detection:
            the images to process (``obj_id``/``inst_count`` ignored).
        cfg: the ingestion section of the method config.
        task: ``"localization"`` or ``"detection"``.
    Returns:
        ``{(scene_id, im_id): ImageCandidates}`` for every target image (also those without a
        single candidate), keys in ascending order.
    """
    if task not in TASKS:
        raise ConfigError(f"task: unknown task {task!r}; expected one of {TASKS}")
    if task == "localization" and cfg.m_rule not in M_RULES:
        raise ConfigError(f"ingestion.m_rule: unknown rule {cfg.m_rule!r}; expected one of {M_RULES}")

    wanted = _wanted(targets, cfg, task)
    by_seg, seg_times = _index_detections(detections_by_segmenter, wanted)
    out: dict[tuple[int, int], ImageCandidates] = {}
    for key in sorted(wanted):
        if task == "localization":
            objs = dict(sorted(wanted[key].items()))
        else:
            found = {o for seg in by_seg for (s, im, o) in by_seg[seg] if (s, im) == key}
            objs = {o: -1 for o in sorted(found)}
        cands: list[Candidate] = []
        for obj_id, n in objs.items():
            m = masks_per_segmenter(n if n >= 0 else None, cfg, task)
            min_score = float(cfg.tau_mask) if task == "detection" else None
            for seg in sorted(by_seg):
                for i, det in _top(by_seg[seg].get((key[0], key[1], obj_id), []), m, min_score):
                    cands.append(
                        Candidate(
                            obj_id=int(obj_id),
                            segmenter=seg,
                            score=float(det.score),
                            mask_rle=det.segmentation,
                            bbox=tuple(det.bbox),
                            det_index=int(i),
                        )
                    )
        per_seg = tuple((seg, float(seg_times[seg].get(key, -1.0))) for seg in sorted(by_seg))
        known = [v for _, v in per_seg if v >= 0]
        out[key] = ImageCandidates(
            scene_id=key[0],
            im_id=key[1],
            candidates=tuple(cands),
            obj_ids=np.array(list(objs), dtype=np.int64),
            inst_counts=np.array(list(objs.values()), dtype=np.int64),
            seg_time=float(sum(known)) if known else -1.0,
            seg_time_by_segmenter=per_seg,
        )
    return out


def candidates_to_arrays(cands: dict[tuple[int, int], ImageCandidates]) -> dict[str, np.ndarray]:
    """Freeze a whole ``candidate_masks`` result into one flat dict of arrays (prefixed per image)."""
    d: dict[str, np.ndarray] = {"keys": np.array(sorted(cands), dtype=np.int64).reshape(-1, 2)}
    for s, im in sorted(cands):
        for name, arr in cands[(s, im)].to_arrays().items():
            d[f"{s}_{im}/{name}"] = arr
    return d


def candidates_from_arrays(d: dict[str, np.ndarray]) -> dict[tuple[int, int], ImageCandidates]:
    """Inverse of :func:`candidates_to_arrays` (a missing field or wrong dtype: DataError naming it)."""
    from bopbench.stages.feature_records import field_array

    out = {}
    for s, im in field_array(d, "keys", "iu", "ingestion entry", "candidates").reshape(-1, 2):
        prefix = f"{int(s)}_{int(im)}/"
        sub = {k[len(prefix) :]: v for k, v in d.items() if k.startswith(prefix)}
        out[(int(s), int(im))] = ImageCandidates.from_arrays(sub)
    return out


@dataclasses.dataclass(frozen=True)
class SegmenterCandidates:
    """The ingestion result of one segmenter: ``by_image`` = ``{(scene_id, im_id): ImageCandidates}``."""

    by_image: dict

    def to_arrays(self) -> dict[str, np.ndarray]:
        return candidates_to_arrays(self.by_image)

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray]) -> "SegmenterCandidates":
        return cls(candidates_from_arrays(d))

    def node_meta(self) -> dict:
        return {"n_images": max(len(self.by_image), 1),
                "n_candidates": sum(len(c.candidates) for c in self.by_image.values())}


def union_candidates(per_segmenter: list[ImageCandidates], task: str) -> ImageCandidates:
    """The candidates of one image of an ensemble: the union of its segmenters' ImageCandidates, with no
    merging, ordered as :func:`candidate_masks` orders the candidates of several segmenters (by object,
    then segmenter, each segmenter's in score order); localization keeps the first's objects and counts,
    detection the union of the objects; the segmentation time is the sum of the known ones."""
    first = per_segmenter[0]
    cands = [c for ic in per_segmenter for c in ic.candidates]
    segs = sorted({c.segmenter for c in cands})
    cands.sort(key=lambda c: (c.obj_id, segs.index(c.segmenter)))  # stable: keeps score order
    if task == "localization":
        obj_ids, inst = first.obj_ids, first.inst_counts
    else:
        obj_ids = np.array(sorted({int(o) for ic in per_segmenter for o in ic.obj_ids}), np.int64)
        inst = -np.ones(len(obj_ids), np.int64)
    by_seg = tuple(sorted(p for ic in per_segmenter for p in ic.seg_time_by_segmenter))
    known = [v for _, v in by_seg if v >= 0]
    return dataclasses.replace(first, candidates=tuple(cands), obj_ids=obj_ids, inst_counts=inst,
                               seg_time=float(sum(known)) if known else -1.0, seg_time_by_segmenter=by_seg)


def candidate_digest(c: Candidate) -> str:
    """Content digest of one candidate mask: what its per-candidate stages read of it (the DAG's
    candidate identity and, through ``pose_estimation.candidate_seed``, its RANSAC seed)."""
    return digest({"obj_id": int(c.obj_id), "segmenter": str(c.segmenter), "score": float(c.score),
                   "mask_rle": {"counts": c.mask_rle["counts"], "size": [int(x) for x in c.mask_rle["size"]]},
                   "bbox": [float(x) for x in c.bbox], "det_index": int(c.det_index)})
