"""The content-addressed on-disk cache of stage results.

Layout (``root`` defaults to ``.bopbench-cache/``)::

    root/<stage>/<key>.npz         the value (numpy arrays, loaded with allow_pickle=False)
    root/<stage>/<key>.json        the node's metadata (seconds, counts, ...), written LAST

A key is ``"<stage>-<hex digest>"`` (:func:`node_key`); it is also the node's Dask key. An
entry exists once its ``.json`` exists: values are written first, each file to a temporary
name in the same folder then ``os.replace``-d into place, so a reader never sees a partial
file and several processes may write the same key at once (the last rename wins; both
wrote the same content). Nothing is pickled: values are npz / JSON only.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from bopbench.core.errors import DataError

DEFAULT_CACHE_DIR = ".bopbench-cache"


def digest(obj: object) -> str:
    """Stable SHA-256 hex digest of a JSON-serialisable object (keys sorted)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)
    return hashlib.sha256(text.encode()).hexdigest()


def _json_default(o: object) -> object:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    raise TypeError(f"cannot hash {type(o).__name__} in a cache key")


def node_key(stage: str, version: str, config: object, inputs: list[str] | tuple, seed: int | None = None) -> str:
    """Cache (and Dask) key of one node.

    ``hash(stage, stage code version, the config fields the stage reads, input keys, seed)``;
    ``inputs`` are the keys (or content digests) of everything the node reads.
    """
    h = digest({"stage": stage, "version": version, "config": config, "inputs": list(inputs), "seed": seed})
    return f"{stage}-{h[:32]}"


def file_digest(path: Path, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes (content addressing of dataset files)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def stage_of(key: str) -> str:
    """``"matching-3fa2..."`` → ``"matching"``."""
    return key.rsplit("-", 1)[0]


class Cache:
    """A folder of content-addressed node values (npz) and metadata (JSON)."""

    def __init__(self, root: Path | str = DEFAULT_CACHE_DIR):
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"Cache({str(self.root)!r})"

    # -- paths -------------------------------------------------------------------------------
    def _path(self, key: str, ext: str) -> Path:
        return self.root / stage_of(key) / f"{key}{ext}"

    def has(self, key: str) -> bool:
        """True once the entry's metadata (written last) exists."""
        return self._path(key, ".json").exists()

    # -- atomic writes -----------------------------------------------------------------------
    def _atomic_write(self, path: Path, data: bytes) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            raise

    def put(self, key: str, arrays: dict[str, np.ndarray] | None, meta: dict) -> None:
        """Store a node's value (``arrays``, may be None) then its metadata (commit point)."""
        if arrays is not None:
            buf = io.BytesIO()
            np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
            self._atomic_write(self._path(key, ".npz"), buf.getvalue())
        self._atomic_write(self._path(key, ".json"), json.dumps(meta, sort_keys=True, default=_json_default).encode())

    def put_arrays(self, key: str, arrays: dict[str, np.ndarray]) -> None:
        """Store a value without metadata of its own (then call :meth:`put` with ``arrays=None``)."""
        buf = io.BytesIO()
        np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
        self._atomic_write(self._path(key, ".npz"), buf.getvalue())

    def value_path(self, key: str) -> Path:
        """Where the npz value of ``key`` lives (for stage types with their own ``save``)."""
        return self._path(key, ".npz")

    def write_via(self, key: str, save) -> None:
        """Atomically write a value with a ``save(path)`` callable (e.g. ``QueryFeatures.save``)."""
        path = self._path(key, ".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp.npz", dir=path.parent)
        os.close(fd)
        try:
            save(Path(tmp))
            os.replace(tmp, path)
        except BaseException:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            raise

    # -- reads -------------------------------------------------------------------------------
    def meta(self, key: str) -> dict:
        p = self._path(key, ".json")
        try:
            return json.loads(p.read_text())
        except FileNotFoundError:
            raise DataError(f"{p}: cache entry missing (key {key}); rerun to recompute it") from None
        except json.JSONDecodeError as exc:
            raise DataError(f"{p}: corrupt cache metadata ({exc}); run `bopbench cache clear`") from None

    def arrays(self, key: str) -> dict[str, np.ndarray]:
        p = self._path(key, ".npz")
        try:
            with np.load(p, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise DataError(f"{p}: cache value missing (key {key}); rerun to recompute it") from None

    # -- maintenance -------------------------------------------------------------------------
    def info(self) -> dict[str, dict[str, int]]:
        """``{stage: {"entries": n, "bytes": b}}`` for every stage folder."""
        out: dict[str, dict[str, int]] = {}
        if not self.root.is_dir():
            return out
        for d in sorted(p for p in self.root.iterdir() if p.is_dir()):
            files = [f for f in d.iterdir() if f.is_file() and not f.name.startswith(".")]
            out[d.name] = {
                "entries": sum(1 for f in files if f.suffix == ".json"),
                "bytes": sum(f.stat().st_size for f in files),
            }
        return out

    def clear(self, stage: str | None = None) -> int:
        """Delete every entry (or one stage's); returns the number of entries removed."""
        info = self.info()
        stages = [stage] if stage else list(info)
        n = 0
        for s in stages:
            if s in info:
                n += info[s]["entries"]
                shutil.rmtree(self.root / s, ignore_errors=True)
        return n
