"""The content-addressed on-disk cache of stage results.

Layout (``root`` defaults to ``.bopbench-cache/``)::

    root/<stage>/<key>.npz         the value (numpy arrays, loaded with allow_pickle=False)
    root/<stage>/<key>.json        the node's metadata (seconds, counts, ...), written LAST

A key is ``"<stage>-<hex digest>"`` (:func:`node_key`); it is also the node's Dask key. An
entry exists once its ``.json`` exists: values are written first, each file to a temporary
name in the same folder then ``os.replace``-d into place, so a reader never sees a partial
file and several processes may write the same key at once (the last rename wins; both
wrote the same content). Nothing is pickled: values are npz / JSON only.

Integrity: the metadata records the value file's size and SHA-256 (``value_file``); values are
written with fixed zip timestamps, so equal values are equal bytes. :meth:`Cache.has` checks an
entry before it counts as a hit: a truncated or corrupt entry (disk fault, partial copy of a
shared cache) is evicted with one warning line and its node recomputes. :meth:`Cache.verify`
checks the whole cache (``bopbench cache verify [--fix]``).
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import shutil
import tempfile
import threading
import zipfile
from pathlib import Path

import numpy as np

from bopbench.core.digest import json_default, digest  # noqa: F401  (digest re-exported: the cache keys' digest)
from bopbench.core.errors import CacheWriteError, DataError

DEFAULT_CACHE_DIR = ".bopbench-cache"
# Metadata field holding the value file's {"bytes": size, "sha256": digest}.
VALUE_FILE_FIELD = "value_file"
LOCKS_DIR = ".locks"
"""Folder of the writers' lock files (``<stripe>.lock``): two processes that write one entry take turns."""
LOCK_STRIPES = 256
# Fixed timestamp of the zip members of a value file (np.savez stamps the current time).
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)

log = logging.getLogger(__name__)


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


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """The bytes of an ``.npz`` of ``arrays`` (what ``np.savez`` writes, less its timestamps):
    equal arrays give equal bytes. Object arrays are refused (nothing is pickled)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, value in arrays.items():
            with zf.open(zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME), "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)
    return buf.getvalue()


def stage_of(key: str) -> str:
    """``"matching-3fa2..."`` → ``"matching"``."""
    return key.rsplit("-", 1)[0]


class Cache:
    """A folder of content-addressed node values (npz) and metadata (JSON)."""

    def __init__(self, root: Path | str = DEFAULT_CACHE_DIR):
        self.root = Path(root)
        self._written: dict[tuple[str, int], bytes] = {}  # (key, thread) → the value put_arrays wrote

    def __repr__(self) -> str:
        return f"Cache({str(self.root)!r})"

    # -- paths -------------------------------------------------------------------------------
    def _path(self, key: str, ext: str) -> Path:
        return self.root / stage_of(key) / f"{key}{ext}"

    def has(self, key: str) -> bool:
        """True once the entry's metadata (written last) exists and the entry is intact.

        A truncated or corrupt entry (see :meth:`problem`) is evicted with one warning line and
        reported absent, so that its node recomputes it.
        """
        if not self._path(key, ".json").exists():
            return False
        why = self.problem(key)
        if why is None:
            return True
        self.evict(key)
        log.warning("cache: corrupt entry %s (%s): evicted, it is recomputed", self._path(key, ".json"), why)
        return False

    # -- atomic writes -----------------------------------------------------------------------
    def _atomic_write(self, path: Path, data: bytes) -> None:
        """Write ``data`` to a temporary file beside ``path``, then rename it into place.

        A failed write (no space left, file-size limit, read-only folder) removes the temporary
        file and raises :class:`CacheWriteError` naming the folder: ``path`` is then either
        absent or the complete file an earlier write left there, never a partial one.
        """
        tmp = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException as exc:
            if tmp is not None:
                try:
                    os.unlink(tmp)
                except FileNotFoundError:
                    pass
            if isinstance(exc, OSError):
                raise CacheWriteError(f"cannot write to the cache folder {path.parent}: "
                                      f"{exc.strerror or type(exc).__name__} (writing {path.name}, "
                                      f"{len(data)} bytes); free space there or give another --cache") from exc
            raise

    @contextlib.contextmanager
    def _writing(self, key: str):
        """Hold the lock of ``key``'s stripe (``fcntl.flock`` on ``.locks/<stripe>.lock``: across processes,
        threads and hosts of a shared file system that supports it) while an entry is written."""
        import fcntl

        stripe = int(hashlib.sha256(key.encode()).hexdigest()[:8], 16) % LOCK_STRIPES
        path = self.root / LOCKS_DIR / f"{stripe:03d}.lock"
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fh = open(path, "a+")
        except OSError as exc:
            raise CacheWriteError(f"cannot write to the cache folder {self.root}: {exc.strerror or type(exc).__name__} "
                                  f"(lock file {path.name}); give another --cache") from exc
        with fh:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
            yield

    def _committed(self, key: str) -> bool:
        """An intact entry is there already (content-addressed: another writer's is as good; keep it)."""
        return self._path(key, ".json").is_file() and self.problem(key) is None

    def put(self, key: str, arrays: dict[str, np.ndarray] | None, meta: dict) -> None:
        """Store a node's value (``arrays``, may be None) then its metadata (commit point).

        With ``arrays=None`` a value written before (:meth:`put_arrays`) is
        the entry's value. The metadata file also records the value file's size and digest.
        Writers of one key take turns (:meth:`_writing`), and an intact entry another writer
        committed is kept: two processes writing the same entries never leave a value with
        another's metadata.
        """
        mine = self._written.pop((key, threading.get_ident()), None) if arrays is None else None
        with self._writing(key):
            if not self._committed(key):
                self._put(key, arrays, meta, mine)

    def _put(self, key: str, arrays: dict[str, np.ndarray] | None, meta: dict, mine: bytes | None) -> None:
        data = None
        if arrays is not None:
            data = npz_bytes(arrays)
            self._atomic_write(self._path(key, ".npz"), data)
        elif mine is not None:  # this writer's value, written again if another writer's replaced it meanwhile
            data = mine
            path = self._path(key, ".npz")
            if not path.is_file() or hashlib.sha256(path.read_bytes()).digest() != hashlib.sha256(mine).digest():
                self._atomic_write(path, mine)
        else:
            try:
                data = self._path(key, ".npz").read_bytes()
            except FileNotFoundError:
                data = None
        record = dict(meta)
        if data is not None:
            record[VALUE_FILE_FIELD] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        try:
            self._atomic_write(self._path(key, ".json"),
                               json.dumps(record, sort_keys=True, default=json_default).encode())
        except CacheWriteError:
            if arrays is not None:  # the value this call wrote: no orphan without its metadata
                self._path(key, ".npz").unlink(missing_ok=True)
            raise

    def put_arrays(self, key: str, arrays: dict[str, np.ndarray]) -> None:
        """Store a value without metadata of its own (then call :meth:`put` with ``arrays=None``);
        nothing when an intact entry of ``key`` is committed already."""
        data = npz_bytes(arrays)
        with self._writing(key):
            if not self._committed(key):
                self._atomic_write(self._path(key, ".npz"), data)
                self._written[(key, threading.get_ident())] = data

    def value_path(self, key: str) -> Path:
        """Where the npz value of ``key`` lives (the cache tests damage it there)."""
        return self._path(key, ".npz")

    # -- reads -------------------------------------------------------------------------------
    def meta(self, key: str) -> dict:
        p = self._path(key, ".json")
        try:
            return json.loads(p.read_text())
        except FileNotFoundError:
            raise DataError(f"{p}: cache entry missing (key {key}); rerun to recompute it") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DataError(f"{p}: corrupt cache metadata ({exc}); run `bopbench cache verify --fix`") from None

    def arrays(self, key: str) -> dict[str, np.ndarray]:
        p = self._path(key, ".npz")
        try:
            with np.load(p, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise DataError(f"{p}: cache value missing (key {key}); rerun to recompute it") from None
        except (zipfile.BadZipFile, ValueError, EOFError, OSError) as exc:
            raise DataError(f"{p}: corrupt cache value ({type(exc).__name__}: {exc}); run "
                            "`bopbench cache verify --fix`, then rerun to recompute it") from None

    # -- integrity ---------------------------------------------------------------------------
    def problem(self, key: str) -> str | None:
        """Why the committed entry ``key`` is unusable (truncated, corrupt, value missing), or None.

        An entry whose metadata records its value file (:data:`VALUE_FILE_FIELD`) is checked by
        size and SHA-256; an older one (no record) by reading every member of its zip (CRC).
        """
        mp, vp = self._path(key, ".json"), self._path(key, ".npz")
        try:
            meta = json.loads(mp.read_bytes())
        except FileNotFoundError:
            return None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            return f"metadata is not valid JSON ({exc})"
        if not isinstance(meta, dict):
            return "metadata is not a JSON object"
        rec = meta.get(VALUE_FILE_FIELD)
        if rec is None:
            if not vp.exists():
                return None
            try:
                with zipfile.ZipFile(vp) as zf:
                    bad = zf.testzip()
                return None if bad is None else f"value member {bad} fails its CRC"
            except (zipfile.BadZipFile, OSError, EOFError) as exc:
                return f"value file unreadable ({type(exc).__name__}: {exc})"
        try:
            data = vp.read_bytes()
        except FileNotFoundError:
            return "value file missing"
        if len(data) != rec.get("bytes"):
            return f"value file has {len(data)} bytes, its metadata says {rec.get('bytes')} (truncated?)"
        if hashlib.sha256(data).hexdigest() != rec.get("sha256"):
            return "value file's SHA-256 differs from its metadata (corrupt)"
        return None

    def evict(self, key: str) -> None:
        """Remove an entry (metadata first: the entry ends at once), then its value."""
        for ext in (".json", ".npz"):
            try:
                self._path(key, ext).unlink()
            except FileNotFoundError:
                pass

    def keys(self) -> list[str]:
        """Every committed key (a ``.json`` in a stage folder), sorted."""
        if not self.root.is_dir():
            return []
        return sorted(f.stem for d in self.root.iterdir() if d.is_dir()
                      for f in d.glob("*.json") if not f.name.startswith("."))

    def verify(self, fix: bool = False) -> dict:
        """Check every entry; with ``fix`` remove the bad ones and the orphans.

        Returns ``{"checked": n, "bad": {key: reason}, "orphans": [paths]}``; orphans are value
        files without metadata and temporary files that crashed writers left behind.
        """
        bad: dict[str, str] = {}
        keys = self.keys()
        for k in keys:
            why = self.problem(k)
            if why is not None:
                bad[k] = why
                if fix:
                    self.evict(k)
        committed = set(keys)
        orphans = []
        if self.root.is_dir():
            for d in sorted(p for p in self.root.iterdir() if p.is_dir()):
                for f in sorted(d.iterdir()):
                    if f.is_file() and (".tmp" in f.name or (f.suffix == ".npz" and f.stem not in committed)):
                        orphans.append(f)
                        if fix:
                            f.unlink(missing_ok=True)
        return {"checked": len(keys), "bad": bad, "orphans": [str(p) for p in orphans]}

    # -- maintenance -------------------------------------------------------------------------
    def info(self) -> dict[str, dict[str, int]]:
        """``{stage: {"entries": n, "bytes": b}}`` for every stage folder."""
        out: dict[str, dict[str, int]] = {}
        if not self.root.is_dir():
            return out
        for d in sorted(p for p in self.root.iterdir() if p.is_dir() and p.name != LOCKS_DIR):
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
