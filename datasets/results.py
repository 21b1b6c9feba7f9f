"""The BOP results CSV: ``scene_id,im_id,obj_id,score,R,t,time``.

One row per pose estimate. ``R``: 9 numbers, space-separated, row-major (model -> camera);
``t``: 3 numbers, mm; ``time``: seconds spent on the whole image (the same on every row of an
image; -1 if unknown). File names follow ``<method>_<dataset>-<split>.csv`` where the method
name has no underscore (the BOP server splits names on ``_``).

Reading is vectorised (one all-numeric pandas C parse; a slower string parse runs only to
locate an error): 100k rows in well under a second. Every bad
row raises :class:`DataError` naming the file and its 1-based line number (header = line 1).

What is accepted is what the official BOP toolkit's ``inout.load_bop_results`` accepts (and
evaluates): an R that is not exactly orthonormal (published results and GT-derived files round
R to a few digits) is kept exactly as given, with one warning line counting such rows; a
negative ``time`` means "unknown", as any negative time does for the toolkit; a file without a
header line is read in the toolkit's column order. Rejected is only what the toolkit cannot
evaluate or what is meaningless: wrong number of fields or of values in R / t, non-numbers,
NaN/Inf, an R with det <= 0 (a reflection or a degenerate matrix), unknown obj_ids.
"""
from __future__ import annotations

import io
import logging
import re
from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from bopbench.core.errors import ConfigError, DataError
from bopbench.datasets.types import Estimate

COLUMNS = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")
# Largest |R^T R - I| element (or |det R - 1|) of an R counted as a rotation without a warning:
# R written with ~8 significant digits passes; R rounded to 3 decimals (|R^T R - I| up to ~1e-2)
# is evaluated as given, as the toolkit does, and counted in one warning line.
ROT_ORTHO_TOL = 1e-3
# Largest allowed time difference (s) between the rows of one image (the toolkit's 0.001).
TIME_TOL = 1e-3

log = logging.getLogger(__name__)


# Characters a name part may not hold: the toolkit's parse_result_filename splits the base name
# on "." (extension) and "_" (method | dataset-split | optional id), the dataset part on "-", and
# its scripts split --result_filenames on ","; "/" and spaces do not belong in a file name.
_BAD_NAME_CHARS = re.compile(r"[_.,/\\\s]")


class ResultName(NamedTuple):
    """A results file name as the toolkit's ``inout.parse_result_filename`` reads it.

    ``<method>_<dataset>-<split>[-<split_type>][_<optional id>].<ext>``; ``name`` is the base
    name up to the first ``.`` (the toolkit's result name: its folder under the eval path).
    """

    name: str
    method: str
    dataset: str
    split: str
    split_type: str | None
    ext: str


def check_name_part(value: str, what: str) -> str:
    """``value`` if it can be the method part of a results file name, else ConfigError.

    ``what`` names the source in the message (e.g. ``"config name"``, ``"segmenter name"``).
    """
    if not value or _BAD_NAME_CHARS.search(value):
        raise ConfigError(f"{what} {value!r}: must be non-empty and contain none of '_', '.', ',', '/' or spaces: "
                          "it goes into the results file name <method>_<dataset>-<split>.csv, which the BOP "
                          "toolkit splits on '_' and '.' (use '-' instead)")
    return value


def results_filename(method: str, dataset: str, split: str = "test") -> str:
    """``<method>_<dataset>-<split>.csv`` (BOP naming); ConfigError for a name the toolkit would misread."""
    check_name_part(method, "method name")
    if not dataset or _BAD_NAME_CHARS.search(dataset) or "-" in dataset:
        raise ConfigError(f"dataset name {dataset!r}: must be non-empty, without '_', '-', '.' or ','")
    if not split or _BAD_NAME_CHARS.search(split) or "-" in split:
        raise ConfigError(f"split {split!r}: must be non-empty (e.g. 'test'), without '_', '-', '.' or ','")
    return f"{method}_{dataset}-{split}.csv"


def parse_results_filename(name: str | Path) -> ResultName:
    """The toolkit's reading of a results file name (``inout.parse_result_filename``).

    ``'m_tless-test.csv' -> ResultName('m_tless-test', 'm', 'tless', 'test', None, 'csv')``;
    ``'m_tless-test-primesense_1a2b.csv'`` gives split type ``'primesense'`` (the id is dropped).
    Raises DataError where the toolkit would fail (no ``_`` or no ``-<split>`` part).
    """
    base = Path(name).name
    parts = base.split(".")
    result_name, ext = parts[0], ".".join(parts[1:])
    info = result_name.split("_")
    ds_info = info[1].split("-") if len(info) > 1 else []
    if len(ds_info) < 2 or not info[0] or not ds_info[0] or not ds_info[1]:
        raise DataError(f"{name}: a results file name must be <method>_<dataset>-<split>[_<id>].csv "
                        "(the BOP toolkit's format, e.g. freezev2_tless-test.csv); rename it, or pass "
                        "--dataset (and --split)")
    return ResultName(result_name, info[0], ds_info[0], ds_info[1], ds_info[2] if len(ds_info) > 2 else None, ext)


def dataset_split(rn: ResultName) -> str | None:
    """The split folder the toolkit evaluates for a parsed name (None: the dataset's default).

    ``test`` + split type ``primesense`` -> ``test_primesense``; a plain ``test`` is the dataset's
    default test split (T-LESS and HB: ``test_primesense``, as the toolkit's dataset_params).
    """
    from bopbench.datasets.bop import DATASET_SPLITS

    if rn.split_type:
        return f"{rn.split}_{rn.split_type}"
    return None if DATASET_SPLITS.get(rn.dataset, "test").split("_")[0] == rn.split else rn.split


def results_files(paths: Iterable[Path | str], pattern: str = "*.csv") -> list[Path]:
    """The results files of ``--results``: files as given, a folder's ``pattern`` files (sorted;
    ``*.json`` for detections files).

    Raises DataError for a path that does not exist, an empty folder, or the same file twice.
    """
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(f for f in p.glob(pattern) if f.is_file())
            if not found:
                raise DataError(f"{p}: no results file ({pattern}) in this folder")
            out += found
        elif p.is_file():
            out.append(p)
        else:
            raise DataError(f"{p}: results file not found")
    seen: dict[str, Path] = {}
    for f in out:
        key = str(f.resolve())
        if key in seen:
            raise DataError(f"{f}: given twice in --results")
        seen[key] = f
    return out


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------

def _fail(path: Path, line: int, msg: str):
    raise DataError(f"{path} line {line}: {msg}")


def _header(path: Path, text: str) -> list[str] | None:
    """The columns of the header line, or None when line 1 is already data (the toolkit then
    reads the columns in its order, :data:`COLUMNS`)."""
    first = text.split("\n", 1)[0].strip("\r\ufeff ")
    if not first:
        _fail(path, 1, f"empty header; expected '{','.join(COLUMNS)}'")
    cols = [c.strip() for c in first.split(",")]
    if re.fullmatch(r"[-+0-9.eE]+", cols[0]):
        return None
    seen = set()
    for c in cols:
        if c in seen:
            _fail(path, 1, f"duplicate column '{c}'")
        seen.add(c)
    unknown = [c for c in cols if c not in COLUMNS]
    if unknown:
        _fail(path, 1, f"unknown column(s) {', '.join(repr(c) for c in unknown)}; "
                       f"expected '{','.join(COLUMNS)}'")
    missing = [c for c in COLUMNS if c not in seen]
    if missing:
        _fail(path, 1, f"missing column(s) {', '.join(missing)}; expected '{','.join(COLUMNS)}'")
    return cols


def _numeric(path: Path, col: pd.Series, lines: np.ndarray, name: str, integer: bool) -> np.ndarray:
    vals = pd.to_numeric(col.str.strip(), errors="coerce").to_numpy(dtype=np.float64)
    bad = ~np.isfinite(vals)
    if bad.any():
        i = int(np.argmax(bad))
        raw = col.iloc[i]
        if raw.strip() == name:
            _fail(path, int(lines[i]), "a second header line (files concatenated?); keep only the first")
        what = "NaN/Inf" if raw.strip().lower().lstrip("+-") in ("nan", "inf", "infinity") else "not a number"
        _fail(path, int(lines[i]), f"column '{name}' value {raw!r} is {what}")
    if integer:
        bad = vals != np.round(vals)
        if bad.any():
            i = int(np.argmax(bad))
            _fail(path, int(lines[i]), f"column '{name}' value {col.iloc[i]!r} is not an integer")
        return vals.astype(np.int64)
    return vals


def _vectors(path: Path, col: pd.Series, lines: np.ndarray, name: str, n: int) -> np.ndarray:
    parts = col.str.split()
    counts = parts.str.len().to_numpy()
    bad = counts != n
    if bad.any():
        i = int(np.argmax(bad))
        _fail(path, int(lines[i]), f"column '{name}' has {counts[i]} numbers, expected {n} "
                                   f"(space-separated{', row-major' if n == 9 else ''})")
    try:
        flat = np.array(" ".join(col.tolist()).split(), dtype=np.float64)
    except ValueError:
        for i, toks in enumerate(parts):
            for tok in toks:
                try:
                    float(tok)
                except ValueError:
                    _fail(path, int(lines[i]), f"column '{name}' value {tok!r} is not a number")
        raise
    arr = flat.reshape(len(col), n)
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        _fail(path, int(lines[i]), f"column '{name}' contains NaN/Inf: {col.iloc[i]!r}")
    return arr


def _parse_fast(text: str, cols: list[str], header: bool = True) -> dict[str, np.ndarray] | None:
    """All-numeric C parse of a well-formed file (R/t split on spaces); None if anything is off.

    Only used when the whole file parses cleanly; any irregularity (blank lines, quotes,
    wrong counts, non-numeric or non-finite values) returns None and the slow path reports it.
    ``header``: line 1 is the header (else the rows start at line 1).
    """
    body = (text.split("\n", 1)[1] if "\n" in text else "") if header else text
    body = body.rstrip("\n")
    if not body or "\n\n" in body or '"' in body or "\r" in body or "\t" in body:
        return None
    # every line must have exactly 9 values in R and 3 in t (a row with 8 in R and 4 in t would
    # otherwise shift silently into the right total count)
    field = r"[^, ]+"
    parts = [f"{field}(?: {field}){{8}}" if c == "R" else f"{field}(?: {field}){{2}}" if c == "t" else field
             for c in cols]
    if len(re.findall("(?m)^" + ",".join(parts) + "$", body)) != body.count("\n") + 1:
        return None
    names = []
    for c in cols:
        names += [f"R{i}" for i in range(9)] if c == "R" else [f"t{i}" for i in range(3)] if c == "t" else [c]
    try:
        df = pd.read_csv(io.StringIO(body.replace(" ", ",")), header=None, names=names, dtype=np.float64,
                         engine="c", skip_blank_lines=False, na_filter=False)
    except (ValueError, pd.errors.ParserError):
        return None
    arr = {c: df[c].to_numpy() for c in names}
    if len(df) != body.count("\n") + 1 or not all(np.isfinite(a).all() for a in arr.values()):
        return None
    first = 2 if header else 1
    out: dict[str, np.ndarray] = {"line": np.arange(first, len(df) + first, dtype=np.int64)}
    for name in ("scene_id", "im_id", "obj_id"):
        if (arr[name] != np.round(arr[name])).any():
            return None
        out[name] = arr[name].astype(np.int64)
    out["score"], out["time"] = arr["score"], arr["time"]
    out["R"] = np.stack([arr[f"R{i}"] for i in range(9)], axis=1).reshape(-1, 3, 3)
    out["t"] = np.stack([arr[f"t{i}"] for i in range(3)], axis=1)
    return out


def _parse_slow(path: Path, text: str, cols: list[str], header: bool = True) -> dict[str, np.ndarray]:
    """String-level parse that locates and names the first bad line."""
    try:
        df = pd.read_csv(io.StringIO(text), dtype=str, keep_default_na=False, skip_blank_lines=False,
                         skipinitialspace=True, engine="c", header=0 if header else None,
                         names=None if header else list(cols))
    except pd.errors.ParserError as e:
        m = re.search(r"line (\d+), saw (\d+)", str(e))
        if m:
            _fail(path, int(m.group(1)), f"{m.group(2)} fields, expected {len(cols)} ({','.join(cols)})")
        raise DataError(f"{path}: cannot parse CSV: {e}") from None
    first = 2 if header else 1
    lines = np.arange(first, len(df) + first)
    blank = (df == "").all(axis=1).to_numpy() if len(df) else np.zeros(0, bool)
    if blank.any():
        df = df[~blank].reset_index(drop=True)
        lines = lines[~blank]
    empty = (df == "").to_numpy()
    if empty.any():
        r, c = np.argwhere(empty)[0]
        _fail(path, int(lines[r]), f"column '{df.columns[c]}' is empty (too few fields?)")
    out: dict[str, np.ndarray] = {"line": lines.astype(np.int64)}
    for name in ("scene_id", "im_id", "obj_id"):
        out[name] = _numeric(path, df[name], lines, name, integer=True)
    for name in ("score", "time"):
        out[name] = _numeric(path, df[name], lines, name, integer=False)
    out["R"] = _vectors(path, df["R"], lines, "R", 9).reshape(-1, 3, 3)
    out["t"] = _vectors(path, df["t"], lines, "t", 3)
    return out


def read_results_table(path: Path | str, obj_ids: Iterable[int] | None = None,
                       rot_tol: float = ROT_ORTHO_TOL) -> dict[str, np.ndarray]:
    """Read and validate a results CSV into column arrays.

    Returns:
        ``{"scene_id", "im_id", "obj_id": (N,) int64, "score": (N,) float64,
        "R": (N, 3, 3) float64, "t": (N, 3) float64 mm, "time": (N,) float64 s,
        "line": (N,) int64 (1-based line of each row)}``.
    Raises:
        DataError naming the file and line: missing/duplicate/unknown columns, wrong field
        count, non-numeric values, NaN/Inf, R or t with the wrong number of values, R with
        det <= 0, obj_id not in ``obj_ids`` (when given).
    Warns:
        one ``logging`` warning line (logger ``bopbench.datasets.results``) counting the rows
        whose R is off a rotation by more than ``rot_tol`` (|R^T R - I| or |det R - 1|); those
        R are kept exactly as given, as the BOP toolkit evaluates them.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError(f"{path}: results file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: cannot read results file as UTF-8 text ({e})") from None
    cols = _header(path, text)
    header = cols is not None
    cols = cols if header else list(COLUMNS)
    out = _parse_fast(text, cols, header)
    if out is None:
        out = _parse_slow(path, text, cols, header)
    lines, R = out["line"], out["R"]
    if len(R):
        det = np.linalg.det(R)
        bad = ~(det > 0)
        if bad.any():
            i = int(np.argmax(bad))
            _fail(path, int(lines[i]), f"R has det = {det[i]:.4g} <= 0: a reflection or a degenerate matrix, "
                                       "not a rotation (R is row-major, model to camera)")
        dev = np.maximum(np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2)), np.abs(det - 1.0))
        off = dev > rot_tol
        if off.any():
            i = int(np.argmax(dev))
            log.warning("%s: %d of %d rows have an R that is not exactly a rotation (max |R^T R - I| = %.2e, "
                        "line %d); evaluated as given, as the BOP toolkit does", path, int(off.sum()), len(R),
                        float(dev[i]), int(lines[i]))
    if obj_ids is not None:
        known = np.array(sorted(int(o) for o in obj_ids), dtype=np.int64)
        bad = ~np.isin(out["obj_id"], known)
        if bad.any():
            i = int(np.argmax(bad))
            _fail(path, int(lines[i]), f"obj_id {out['obj_id'][i]} is not an object of the dataset "
                                       f"(known: {', '.join(map(str, known[:20]))}{' ...' if len(known) > 20 else ''})")
    return out


def read_results_csv(path: Path | str, obj_ids: Iterable[int] | None = None,
                     rot_tol: float = ROT_ORTHO_TOL) -> list[Estimate]:
    """Read and validate a BOP results CSV into :class:`Estimate` records (file order).

    See :func:`read_results_table` for the checks; ``obj_ids`` (e.g. ``ds.obj_ids``)
    additionally rejects unknown objects.
    """
    tab = read_results_table(path, obj_ids, rot_tol)
    sc, im, ob = tab["scene_id"].tolist(), tab["im_id"].tolist(), tab["obj_id"].tolist()
    score, time = tab["score"].tolist(), tab["time"].tolist()
    R, t = tab["R"], tab["t"]
    return [Estimate(scene_id=sc[i], im_id=im[i], obj_id=ob[i], score=score[i], R=R[i], t=t[i], time=time[i])
            for i in range(len(sc))]


# ---------------------------------------------------------------------------------------------
# Writing / checks
# ---------------------------------------------------------------------------------------------

def write_results_csv(path: Path | str, estimates: Iterable[Estimate]) -> Path:
    """Write estimates as a BOP results CSV (floats in shortest round-trip form; file order kept).

    Raises DataError for NaN/Inf values or R/t of the wrong size, naming the estimate index.
    """
    path = Path(path)
    est = list(estimates)
    ids = np.array([[e.scene_id, e.im_id, e.obj_id] for e in est], dtype=np.int64).reshape(-1, 3)
    vals = np.empty((len(est), 14), dtype=np.float64)
    for i, e in enumerate(est):
        R = np.asarray(e.R, dtype=np.float64).reshape(-1)
        t = np.asarray(e.t, dtype=np.float64).reshape(-1)
        if R.size != 9 or t.size != 3:
            raise DataError(f"{path}: estimate {i}: R must have 9 values and t 3, got {R.size} and {t.size}")
        vals[i, :9], vals[i, 9:12], vals[i, 12], vals[i, 13] = R, t, e.score, e.time
    bad = ~np.isfinite(vals).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        e = est[i]
        raise DataError(f"{path}: estimate {i} (scene {e.scene_id}, im {e.im_id}, obj {e.obj_id}) "
                        "has NaN/Inf in score, R, t or time")
    rows = [",".join(COLUMNS)]
    for (sc, im, ob), v in zip(ids.tolist(), vals.tolist()):
        r = " ".join(map(repr, v[:9]))
        t = " ".join(map(repr, v[9:12]))
        rows.append(f"{sc},{im},{ob},{v[12]!r},{r},{t},{v[13]!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")
    return path


def check_times(estimates: Iterable[Estimate], path: object = "results") -> dict[tuple[int, int], float]:
    """Check that all estimates of one image carry the same ``time``; return ``{(scene, im): time}``.

    Raises DataError naming the image (and ``path``) when two rows of an image differ by more
    than ``TIME_TOL`` seconds.
    """
    times: dict[tuple[int, int], float] = {}
    for e in estimates:
        key = (int(e.scene_id), int(e.im_id))
        prev = times.setdefault(key, float(e.time))
        if abs(prev - float(e.time)) > TIME_TOL:
            raise DataError(f"{path}: scene {key[0]} image {key[1]} has different times on its rows "
                            f"({prev} and {e.time}); BOP needs one time per image (the whole image's run time)")
    return times
