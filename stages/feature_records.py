"""Array (de)serialisation and exact equality of frozen result dataclasses (no pickle).

A record's fields are numpy arrays, ``int``, ``float``, ``bool`` or ``str`` (as annotated);
``to_arrays`` turns each into a numpy array (scalars 0-d, strings unicode), ``from_arrays``
restores the annotated Python types, so ``from_arrays(to_arrays(x)) == x`` bit for bit.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from bopbench.core.errors import DataError

_SCALARS = {"int": int, "float": float, "bool": bool, "str": str}


def to_arrays(rec) -> dict[str, np.ndarray]:
    out = {}
    for f in dataclasses.fields(rec):
        v = getattr(rec, f.name)
        out[f.name] = np.array(v) if f.type in _SCALARS else np.ascontiguousarray(v)
    return out


def from_arrays(cls, d: dict, source: str = "arrays"):
    kw = {}
    for f in dataclasses.fields(cls):
        if f.name not in d:
            raise DataError(f"{source}: missing array {f.name!r} for {cls.__name__}")
        v = d[f.name]
        kw[f.name] = _SCALARS[f.type](np.asarray(v).item()) if f.type in _SCALARS else np.asarray(v)
    return cls(**kw)


def records_equal(a, b) -> bool:
    if type(a) is not type(b):
        return False
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            x, y = np.asarray(x), np.asarray(y)
            if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
                return False
        elif x != y and not (isinstance(x, float) and np.isnan(x) and np.isnan(y)):
            return False
    return True


def save_npz(rec, path: str | Path) -> Path:
    """Write ``rec`` to exactly ``path`` as one uncompressed .npz (no pickled objects)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        np.savez(fh, **to_arrays(rec))
    return path


def load_npz(cls, path: str | Path):
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: {cls.__name__} file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: not a readable {cls.__name__} .npz ({exc})") from exc
    return from_arrays(cls, d, source=str(path))
