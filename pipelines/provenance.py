"""Where each final pose comes from: the segmenter (and its detection) whose mask produced it.

Written beside the results CSV (which stays exactly the BOP format) as ``<csv name>.provenance.json``:
one entry per CSV row, in the CSV's order, ``{row, scene_id, im_id, obj_id, segmenter, det_index}``.
A final pose is one of its image's refined candidate poses (NMS keeps, it never changes one): its
candidate is the one of the same object whose refined pose is the final pose, bit for bit, read back
from the content-addressed cache, so the file is the same on every scheduler and on a rerun from cache.
"""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

PROVENANCE_SUFFIX = ".provenance.json"


def provenance_path(csv_path: Path) -> Path:
    """``<csv name>.provenance.json`` beside the CSV."""
    return Path(csv_path).with_name(Path(csv_path).name + PROVENANCE_SUFFIX)


def _image_rows(cache, registry, ik, cands: tuple) -> list[tuple[int, str, int]]:
    """``[(obj_id, segmenter, det_index)]`` of one image's final poses, in the NMS output's order."""
    v = cache.arrays(ik.final)
    decode = registry.spec("refinement").result.from_arrays
    refined = {}
    for i, ck in enumerate(ik.cands):
        k = ck.key("refinement")
        if not cache.has(k):
            continue
        try:
            p = decode(cache.arrays(k))
            refined[i] = (p.R, p.t, p.s_final)
        except (KeyError, ValueError, IndexError):  # a skipped candidate has no pose
            continue
    rows = []
    for j in range(len(v["obj_id"])):
        obj = int(v["obj_id"][j])
        hit = next((i for i, (R, t, _) in refined.items() if cands[i].obj_id == obj
                    and np.array_equal(np.reshape(R, (3, 3)), np.reshape(v["R"][j], (3, 3)))
                    and np.array_equal(np.reshape(t, -1), np.reshape(v["t"][j], -1))), None)
        rows.append((obj, cands[hit].segmenter, int(cands[hit].det_index)) if hit is not None else (obj, "", -1))
    return rows


def write_provenance(res, cache, registry, cands_by_image: dict) -> dict[str, float]:
    """Write the sidecar of one ensemble's CSV; returns ``{pose_share_<segmenter>: share of its poses}``."""
    entries = []
    for im in cands_by_image:  # the run's images, in the CSV's order
        ik = res.image_keys.get(im)
        if im not in res.image_times or isinstance(ik, str) or ik is None:  # failed images have no rows
            continue
        for obj, seg, det in _image_rows(cache, registry, ik, cands_by_image[im]):
            entries.append({"row": len(entries), "scene_id": int(im[0]), "im_id": int(im[1]), "obj_id": obj,
                            "segmenter": seg, "det_index": det})
    path = provenance_path(res.csv_path)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text("[\n" + ",\n".join(json.dumps(e, sort_keys=True) for e in entries) + "\n]")
    tmp.replace(path)
    n = Counter(e["segmenter"] for e in entries)
    return {f"pose_share_{s}": n[s] / len(entries) if entries else 0.0 for s in res.ensemble}
