"""Binary masks <-> run-length encoding in the COCO / BOP format.

Runs are counted over the mask in column-major (Fortran) order and start with a run of
zeros (possibly of length 0). ``counts`` is either a list of ints ("uncompressed RLE") or
the COCO compressed string (LEB128-like, 5 bits a character, offset 48, runs after the
second one stored as differences to the run two places before). Interoperable with
pycocotools' ``frPyObjects`` / ``encode`` / ``decode``.
"""
from __future__ import annotations

import numpy as np


def mask_to_rle(mask: np.ndarray) -> dict:
    """(H, W) bool mask -> ``{"counts": list[int], "size": [H, W]}`` (uncompressed RLE)."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask_to_rle: expected an (H, W) mask, got shape {mask.shape}")
    h, w = mask.shape
    flat = mask.ravel(order="F").astype(bool)
    if flat.size == 0:
        return {"counts": [0], "size": [int(h), int(w)]}
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate(([0], change, [flat.size]))
    counts = np.diff(bounds)
    if flat[0]:
        counts = np.concatenate(([0], counts))
    return {"counts": [int(c) for c in counts], "size": [int(h), int(w)]}


def rle_encode_string(counts: list[int]) -> str:
    """Uncompressed run counts -> the COCO compressed counts string."""
    out = []
    cnts = [int(c) for c in counts]
    for i, x in enumerate(cnts):
        if i > 2:
            x -= cnts[i - 2]
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = (x != -1) if (c & 0x10) else (x != 0)
            if more:
                c |= 0x20
            out.append(chr(c + 48))
    return "".join(out)


def rle_decode_string(s: str | bytes) -> list[int]:
    """The COCO compressed counts string -> uncompressed run counts."""
    if isinstance(s, bytes):
        s = s.decode("ascii")
    cnts: list[int] = []
    p = 0
    n = len(s)
    while p < n:
        x = 0
        k = 0
        more = True
        while more:
            if p >= n:
                raise ValueError("rle_decode_string: truncated RLE string")
            c = ord(s[p]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(cnts) > 2:
            x += cnts[-2]
        cnts.append(x)
    return cnts


def rle_counts(rle: dict) -> list[int]:
    """The run counts of an RLE dict, whether ``counts`` is a list or a compressed string."""
    counts = rle["counts"]
    if isinstance(counts, (str, bytes)):
        return rle_decode_string(counts)
    return [int(c) for c in counts]


def rle_to_mask(rle: dict) -> np.ndarray:
    """RLE dict (list or compressed-string counts) -> (H, W) bool mask.

    Raises ValueError if the runs do not add up to H * W.
    """
    h, w = (int(v) for v in rle["size"])
    counts = np.asarray(rle_counts(rle), dtype=np.int64)
    if counts.size and (counts < 0).any():
        raise ValueError("rle_to_mask: negative run length in counts")
    if int(counts.sum()) != h * w:
        raise ValueError(f"rle_to_mask: runs sum to {int(counts.sum())} but size {h}x{w} needs {h * w}")
    values = (np.arange(len(counts)) % 2).astype(bool)
    flat = np.repeat(values, counts)
    return flat.reshape((h, w), order="F")


def rle_area(rle: dict) -> int:
    """Number of foreground pixels."""
    return int(sum(rle_counts(rle)[1::2]))


def rle_bbox(rle: dict) -> list[int]:
    """Tight ``[x, y, w, h]`` box of the foreground (all zeros for an empty mask)."""
    m = rle_to_mask(rle)
    ys, xs = np.nonzero(m)
    if len(xs) == 0:
        return [0, 0, 0, 0]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def mask_bbox(mask: np.ndarray) -> list[int]:
    """Tight ``[x, y, w, h]`` box of an (H, W) bool mask (zeros when empty)."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [0, 0, 0, 0]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]
