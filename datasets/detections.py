"""BOP default-detections JSON files (2D segmentations from a segmenter such as CNOS).

The file is a JSON list of entries::

    {"scene_id": int, "image_id": int, "category_id": int (= obj_id), "score": float,
     "bbox": [x, y, w, h] (px), "segmentation": {"counts": [...] | "<COCO string>", "size": [H, W]},
     "time": float (s per image)}

``counts`` is either an uncompressed run-length list (column-major, starting with a run of
zeros) or a COCO compressed string. The RLE is kept as given; decode it when needed with
``bopbench.core.rle.rle_to_mask``. Validation errors name the file, the entry index and the key.
"""
from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from bopbench.core.errors import DataError
from bopbench.datasets.bop import read_json
from bopbench.datasets.types import Detection
from bopbench.datasets.writer import write_json

REQUIRED_KEYS = ("scene_id", "image_id", "category_id", "score", "bbox", "segmentation")
# Value written/returned when an entry has no "time" (unknown).
UNKNOWN_TIME = -1.0


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and v == v and abs(v) != float("inf")


def _is_int(v) -> bool:
    return _is_num(v) and float(v) == int(v)


def _check_segmentation(path: Path, i: int, seg) -> dict:
    where = f"{path} entry {i} [segmentation"
    if not isinstance(seg, dict):
        raise DataError(f"{where}]: expected {{counts, size}}, got {type(seg).__name__}")
    if "size" not in seg or "counts" not in seg:
        missing = [k for k in ("counts", "size") if k not in seg]
        raise DataError(f"{where}]: missing key(s) {', '.join(missing)} (expected {{counts, size}})")
    size = seg["size"]
    if not (isinstance(size, list) and len(size) == 2 and all(_is_int(v) and v >= 0 for v in size)):
        raise DataError(f"{where}.size]: expected [H, W] (two non-negative integers), got {size!r:.60}")
    counts = seg["counts"]
    if isinstance(counts, str):
        if not counts and size[0] * size[1] > 0:
            raise DataError(f"{where}.counts]: empty compressed RLE string for a non-empty image")
    elif isinstance(counts, list):
        if not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in counts):
            raise DataError(f"{where}.counts]: expected non-negative integer run lengths")
        total = sum(counts)
        if total != size[0] * size[1]:
            raise DataError(f"{where}.counts]: run lengths sum to {total}, expected H*W = "
                            f"{size[0]}*{size[1]} = {size[0] * size[1]}")
    else:
        raise DataError(f"{where}.counts]: expected a list of ints or a COCO RLE string, "
                        f"got {type(counts).__name__}")
    return seg


def parse_detections(data, path: Path | str = "detections") -> list[Detection]:
    """Validate already-parsed detections JSON (a list of dicts) into :class:`Detection` records."""
    path = Path(path)
    if not isinstance(data, list):
        raise DataError(f"{path}: expected a JSON list of detections, got {type(data).__name__}")
    out = []
    for i, e in enumerate(data):
        if not isinstance(e, dict):
            raise DataError(f"{path} entry {i}: expected a JSON object, got {type(e).__name__}")
        for k in REQUIRED_KEYS:
            if k not in e:
                raise DataError(f"{path} entry {i}: missing key '{k}' (expected {', '.join(REQUIRED_KEYS)}, time)")
        for k in ("scene_id", "image_id", "category_id"):
            if not _is_int(e[k]):
                raise DataError(f"{path} entry {i} [{k}]: expected an integer, got {e[k]!r:.40}")
        if not _is_num(e["score"]):
            raise DataError(f"{path} entry {i} [score]: expected a finite number, got {e['score']!r:.40}")
        bbox = e["bbox"]
        if not (isinstance(bbox, list) and len(bbox) == 4 and all(_is_num(v) for v in bbox)):
            raise DataError(f"{path} entry {i} [bbox]: expected [x, y, w, h] (4 numbers), got {bbox!r:.60}")
        if bbox[2] < 0 or bbox[3] < 0:
            raise DataError(f"{path} entry {i} [bbox]: width and height must be >= 0, got {bbox}")
        time = e.get("time", UNKNOWN_TIME)
        if time is None:
            time = UNKNOWN_TIME
        if not _is_num(time):
            raise DataError(f"{path} entry {i} [time]: expected a finite number (s), got {time!r:.40}")
        seg = _check_segmentation(path, i, e["segmentation"])
        out.append(Detection(scene_id=int(e["scene_id"]), image_id=int(e["image_id"]),
                             category_id=int(e["category_id"]), score=float(e["score"]),
                             bbox=tuple(bbox), segmentation=seg, time=float(time)))
    return out


def read_detections(path: Path | str) -> list[Detection]:
    """Read and validate a BOP default-detections JSON file (entries in file order).

    Raises DataError naming the file, the entry index and the key for any malformed entry.
    """
    path = Path(path)
    return parse_detections(read_json(path, " (check the detections path / segmenter name)"), path)


def detection_record(d: Detection) -> dict:
    """The JSON entry of one detection (segmentation written exactly as held)."""
    seg = d.segmentation
    counts = seg["counts"]
    if not isinstance(counts, str):
        counts = [int(c) for c in counts]
    return {
        "scene_id": int(d.scene_id), "image_id": int(d.image_id), "category_id": int(d.category_id),
        "score": float(d.score), "bbox": list(d.bbox),
        "segmentation": {"counts": counts, "size": [int(v) for v in seg["size"]]},
        "time": float(d.time),
    }


def write_detections(path: Path | str, detections: Iterable[Detection]) -> Path:
    """Write detections as a BOP default-detections JSON list (one entry per line, sorted keys)."""
    return write_json(path, [detection_record(d) for d in detections])


# -- the COCO results of BOP22 tasks 5/6 (segmentation, 2D detection) ----------------------------

def _check_compressed(path: Path, i: int, seg: dict) -> None:
    from bopbench.core.rle import rle_decode_string

    h, w = seg["size"]
    try:
        total = sum(rle_decode_string(seg["counts"]))
    except ValueError as exc:
        raise DataError(f"{path} entry {i} [segmentation.counts]: the compressed RLE does not decode ({exc})") from None
    if total != h * w:
        raise DataError(f"{path} entry {i} [segmentation.counts]: the compressed RLE decodes to {total} pixels, "
                        f"expected H*W = {h}*{w} = {h * w}")


def _check_coco_entry(path: Path, i: int, e, ann_type: str) -> None:
    if not isinstance(e, dict):
        raise DataError(f"{path} entry {i}: expected a JSON object, got {type(e).__name__}")
    need = ("scene_id", "image_id", "category_id", "score") + (("segmentation",) if ann_type == "segm" else ("bbox",))
    for k in need:
        if k not in e:
            raise DataError(f"{path} entry {i}: missing key '{k}' (a {ann_type} result needs {', '.join(need)})")
    for k in ("scene_id", "image_id", "category_id"):
        if not (_is_int(e[k]) and isinstance(e[k], int)):
            raise DataError(f"{path} entry {i} [{k}]: expected an integer, got {e[k]!r:.40}")
    if not _is_num(e["score"]):
        raise DataError(f"{path} entry {i} [score]: expected a finite number, got {e['score']!r:.40}")
    if "bbox" in e and not (isinstance(e["bbox"], list) and (len(e["bbox"]) == 4 or (ann_type == "segm" and not e["bbox"]))
                            and all(_is_num(v) for v in e["bbox"])):
        raise DataError(f"{path} entry {i} [bbox]: expected [x, y, w, h] (4 finite numbers), got {e['bbox']!r:.60}")
    if "time" in e and not _is_num(e["time"]):
        raise DataError(f"{path} entry {i} [time]: expected a finite number (s; -1 if unknown), got {e['time']!r:.40}")
    if e.get("segmentation") or ann_type == "segm":
        seg = _check_segmentation(path, i, e["segmentation"])
        if isinstance(seg["counts"], str):
            _check_compressed(path, i, seg)


def _check_times(path: Path, data: list[dict]) -> None:
    """One time per image (within 1 ms), as the toolkit's ``check_consistent_timings`` demands."""
    first: dict[tuple[int, int], tuple[int, float]] = {}
    for i, e in enumerate(data):
        t = e.get("time", UNKNOWN_TIME)
        if t < 0:
            continue
        j, t0 = first.setdefault((e["scene_id"], e["image_id"]), (i, t))
        if abs(t - t0) > 0.001:
            raise DataError(f"{path} entry {i} [time]: {t} s, but entry {j} of the same image (scene "
                            f"{e['scene_id']}, image {e['image_id']}) says {t0} s: one time per image")


def read_coco_results(path: Path | str, ann_type: str) -> list[dict]:
    """Read and check a BOP22 COCO results file (the default-detections format) for ``ann_type``
    ``"segm"`` (needs ``segmentation``) or ``"bbox"`` (needs ``bbox``); entries kept as raw dicts, in
    file order. Raises DataError naming the file, the entry index and the key (not a list, a missing
    key, a NaN, an RLE that does not decode, two times for one image)."""
    path = Path(path)
    data = read_json(path, " (check the detections path)")
    if not isinstance(data, list):
        raise DataError(f"{path}: expected a JSON list of detections, got {type(data).__name__}")
    for i, e in enumerate(data):
        _check_coco_entry(path, i, e, ann_type)
    _check_times(path, data)
    return data
