"""Bootstrap confidence intervals of the BOP scores, and paired comparisons of two runs.

The unit of resampling is the target image: a resample draws ``N`` of the ``N`` target images
with replacement, i.e. gives image ``i`` a weight ``w_i`` (how often it was drawn,
:func:`resample_weights`). The scores of a resample are computed from the per-image matching
results (:mod:`.image_matches`) exactly as the evaluator computes them, with every count of
image ``i`` taken ``w_i`` times, and without any re-matching:

- BOP19: recall per threshold = sum_i w_i matched_i / sum_i w_i targets_i; AR_m = mean over m's
  thresholds; AR = mean over the metrics; per-object AR the same per object.
- BOP24: per object and threshold, the estimates keep the evaluator's ranking (score descending,
  ties in visiting order); each counts ``w`` times (its image's weight) as a true or false
  positive; the object's targets are sum_i w_i targets_i; COCO 101-point AP of that curve.
  Repeating an estimate ``w`` times in a row adds curve points that never change the
  interpolated precision, so this equals the AP of the explicitly repeated list.

With all weights 1 (:func:`identity_weights`) the scores are the evaluator's, bit for bit
(``tests/evaluation/test_bootstrap.py`` checks it on real evaluations).

Intervals are percentile intervals (level 95 % by default) over ``B = 1000`` resamples drawn
from ``numpy.random.default_rng(seed)``. A paired comparison (:func:`paired_difference`) scores
both runs on the same resamples and reports the interval of the difference and the fraction of
resamples whose difference does not have the observed sign.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bopbench.core.errors import ConfigError, DataError

from .image_matches import Bop19Matches, Bop24Matches

DEFAULT_N_BOOT = 1000
DEFAULT_LEVEL = 0.95
DEFAULT_SEED = 0
AP_RECALL_POINTS = np.linspace(0.0, 1.00, 101, endpoint=True)  # as matching.average_precision
_CHUNK = 250  # resamples scored at once (bounds the (B, T, P) arrays of BOP24)


@dataclass(frozen=True)
class BootstrapSettings:
    """How the intervals are drawn: ``n_boot`` resamples of the images from ``seed``, a
    percentile interval of coverage ``level``."""

    n_boot: int = DEFAULT_N_BOOT
    seed: int = DEFAULT_SEED
    level: float = DEFAULT_LEVEL

    def __post_init__(self):
        if int(self.n_boot) < 1:
            raise ConfigError(f"bootstrap n_boot (--bootstrap): expected >= 1 resamples, got {self.n_boot}")
        if not 0.0 < float(self.level) < 1.0:
            raise ConfigError(f"bootstrap level (--ci-level): expected a coverage in (0, 1), e.g. 0.95, got {self.level}")


def resample_weights(n_images: int, n_boot: int, seed: int) -> np.ndarray:
    """(n_boot, n_images) int64: how often each image is drawn in each resample (rows sum to
    ``n_images``). Reproducible: the same arguments give the same array."""
    rng = np.random.default_rng(int(seed))
    if n_images == 0:
        return np.zeros((n_boot, 0), dtype=np.int64)
    draws = rng.integers(0, n_images, size=(n_boot, n_images))
    flat = (draws + np.arange(n_boot)[:, None] * n_images).ravel()
    return np.bincount(flat, minlength=n_boot * n_images).reshape(n_boot, n_images).astype(np.int64)


def identity_weights(n_images: int) -> np.ndarray:
    """(1, n_images) weights of the original image set (every image once)."""
    return np.ones((1, n_images), dtype=np.int64)


# --------------------------------------------------------------------------- BOP19


def _bop19_scores(m: Bop19Matches, W: np.ndarray) -> dict:
    Wf = W.astype(np.float64)
    B, (N, O) = len(W), m.n_targets.shape
    n_obj = Wf @ m.n_targets.astype(np.float64)  # (B, O) targets per object
    total = n_obj.sum(axis=1) if O else np.zeros(B)
    ar, obj_ar = {}, []
    for metric in m.metrics:
        tp = m.tp[metric]
        T = tp.shape[2]
        s = (Wf @ tp.reshape(N, O * T).astype(np.float64)).reshape(B, O, T)  # exact: integer sums
        s_tot = s.sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            recall = np.where(total[:, None] > 0, s_tot / np.where(total > 0, total, 1.0)[:, None], 0.0)
            obj_ar.append(np.mean(s / n_obj[:, :, None], axis=2))  # (B, O), NaN without targets
        ar[metric] = np.mean(recall, axis=1)
    out = {f"AR_{k.upper()}": v for k, v in ar.items()}
    out["AR"] = np.mean(np.stack([ar[k] for k in m.metrics], axis=1), axis=1)
    per_obj = np.mean(np.stack(obj_ar, axis=2), axis=2)  # (B, O)
    present = m.n_targets.sum(axis=0) > 0
    out["per_object"] = {int(o): per_obj[:, k] for k, o in enumerate(m.obj_ids) if present[k]}
    return out


# --------------------------------------------------------------------------- BOP24


def _first_count_at_least(n: np.ndarray) -> np.ndarray:
    """(B, 101) int64: the least integer ``c`` with ``float(c / n_b) >= rt_k`` (rt: the AP
    recall points), exact in floating point; ``n`` (B,) > 0."""
    rt = AP_RECALL_POINTS[None, :]
    nf = n.astype(np.float64)[:, None]
    c0 = np.ceil(rt * nf).astype(np.int64)
    base = c0 - 2
    below = np.zeros_like(c0)
    for d in range(5):  # fl(c / n) is monotone in c: count the candidates still below rt
        below += ((base + d) / nf < rt)
    return base + below


@dataclass(frozen=True)
class _RankedCounts:
    """One object's ranked estimates under one score name, reduced to what the AP reads.

    Only true positives can carry the interpolated precision (a false positive's point is below
    the preceding true positive's at the same recall), so the curve is kept at the true
    positives: for threshold t and its j-th true positive (in rank order, padded to P columns
    by repeating the last one), ``tp[i, t, j]`` / ``fp[i, t, j]`` count the true / false
    positives of image i ranked up to it. A weighting W of the images gives the curve's counts
    as ``W @ tp``, ``W @ fp``.
    """

    col: int  # column of the object in n_targets
    tp: np.ndarray  # (N, T, P) int64
    fp: np.ndarray  # (N, T, P) int64


def _ranked_counts(m: Bop24Matches, name: str, k: int, oid: int) -> _RankedCounts:
    sel = np.flatnonzero(m.est_obj == oid)
    order = sel[np.argsort(-m.est_score[sel], kind="stable")]  # the evaluator's ranking
    img = m.est_img[order]
    st = m.status[name][order]  # (E, T)
    N, (E, T) = m.n_images, st.shape
    onehot = np.zeros((N, E), dtype=np.int64)
    onehot[img, np.arange(E)] = 1
    cols_tp, cols_fp = [], []
    for t in range(T):
        is_tp, is_fp = st[:, t] == 1, st[:, t] == 0
        c_tp = np.cumsum(onehot * is_tp[None, :], axis=1)  # (N, E): TPs of image i up to rank e
        c_fp = np.cumsum(onehot * is_fp[None, :], axis=1)
        pos = np.flatnonzero(is_tp)
        cols_tp.append(c_tp[:, pos])
        cols_fp.append(c_fp[:, pos])
    P = max([c.shape[1] for c in cols_tp] + [1])
    tp = np.zeros((N, T, P), dtype=np.int64)
    fp = np.zeros((N, T, P), dtype=np.int64)
    for t in range(T):
        n = cols_tp[t].shape[1]
        if n:
            tp[:, t, :n], fp[:, t, :n] = cols_tp[t], cols_fp[t]
            tp[:, t, n:], fp[:, t, n:] = cols_tp[t][:, -1:], cols_fp[t][:, -1:]
    return _RankedCounts(k, tp, fp)


def _weighted_ap(rc: _RankedCounts, W: np.ndarray, n_gt: np.ndarray, need: np.ndarray | None = None) -> np.ndarray:
    """COCO AP per resample and threshold of one object's ranked estimates.

    Args:
        rc: the object's ranked counts; W: (B, N) int64 image weights.
        n_gt: (B,) int64 targets of the object per resample (> 0).
        need: ``_first_count_at_least(n_gt)`` when already computed (it depends on n_gt only).
    Returns:
        (B, T) float64, equal to :func:`.gt_matching.average_precision` of the list in which each
        estimate is repeated as often as its image is drawn.
    """
    N, T, P = rc.tp.shape
    B = len(W)
    Wf = W.astype(np.float64)
    tp = (Wf @ rc.tp.reshape(N, T * P).astype(np.float64)).reshape(B, T, P)  # exact: integer sums
    fp = (Wf @ rc.fp.reshape(N, T * P).astype(np.float64)).reshape(B, T, P)
    with np.errstate(divide="ignore", invalid="ignore"):
        pre = tp / (tp + fp)
    pre[~np.isfinite(pre)] = 0.0
    suffix = np.ascontiguousarray(np.maximum.accumulate(pre[:, :, ::-1], axis=2)[:, :, ::-1])  # (B, T, P)
    need = _first_count_at_least(n_gt) if need is None else need  # (B, 101): recall >= rt_k <=> tp >= need_k
    # first point with tp >= need_k, as the count of points with tp < need_k (tp is
    # non-decreasing along P): a histogram of tp per (b, t) row, cumulated
    C = int(need.max(initial=0)) + 1
    tpi = np.minimum(tp.astype(np.int64), C)
    rows = np.arange(B * T, dtype=np.int64).reshape(B, T)
    hist = np.bincount((tpi + rows[:, :, None] * (C + 1)).ravel(), minlength=B * T * (C + 1)).reshape(B, T, C + 1)
    below = np.concatenate([np.zeros((B, T, 1), np.int64), np.cumsum(hist, axis=2)[:, :, :-1]], axis=2)
    pos = below.ravel()[rows[:, :, None] * (C + 1) + need[:, None, :]]  # (B, T, 101); need_0 = 0: pos 0
    vals = np.where(pos < P, suffix.ravel()[rows[:, :, None] * P + np.minimum(pos, P - 1)], 0.0)
    return np.mean(vals, axis=2)


def _bop24_design(m: Bop24Matches) -> dict:
    names = [n for n in ("mssd", "mssd_mm", "mspd") if n in m.status]
    present = m.n_targets.sum(axis=0) > 0
    return {n: [_ranked_counts(m, n, k, int(o)) for k, o in enumerate(m.obj_ids) if present[k]] for n in names}


def _bop24_scores(m: Bop24Matches, W: np.ndarray, design: dict | None = None) -> dict:
    design = design if design is not None else _bop24_design(m)
    B = len(W)
    n_obj = W @ m.n_targets  # (B, O) int64
    obj_aps = {n: np.full((B, len(m.obj_ids)), np.nan) for n in design}
    needs: dict[int, np.ndarray] = {}  # per object column: the AP recall points' counts
    for n, items in design.items():
        for rc in items:
            has = n_obj[:, rc.col] > 0
            if has.any():
                if rc.col not in needs:
                    needs[rc.col] = _first_count_at_least(n_obj[has, rc.col])
                obj_aps[n][has, rc.col] = np.mean(_weighted_ap(rc, W[has], n_obj[has, rc.col], needs[rc.col]), axis=1)
    ap = {n: _nanmean_rows(v) for n, v in obj_aps.items()}
    out: dict = {"AP_MSSD": ap.get("mssd"), "AP_MSPD": ap.get("mspd"), "AP_MSSD_mm": ap.get("mssd_mm")}
    out["AP"] = np.mean(np.stack([ap[k] for k in m.metrics], axis=1), axis=1)
    present = m.n_targets.sum(axis=0) > 0
    per = np.mean(np.stack([obj_aps[k] for k in m.metrics], axis=2), axis=2)
    out["per_object"] = {int(o): per[:, k] for k, o in enumerate(m.obj_ids) if present[k]}
    return {k: v for k, v in out.items() if v is not None}


def _nanmean_rows(a: np.ndarray) -> np.ndarray:
    """Row means over the non-NaN entries, each summed as np.mean sums it (so equal to the
    evaluator's mean over the objects that have targets); 0 for a row without any (as the
    evaluator's AP of no object)."""
    out = np.zeros(len(a))
    for b in range(len(a)):
        row = a[b][~np.isnan(a[b])]
        if len(row):
            out[b] = np.mean(row)
    return out


# --------------------------------------------------------------------------- public API


def scores_of_weights(matches: Bop19Matches | Bop24Matches, W: np.ndarray) -> dict:
    """Scores of each weighting of the images, as the evaluator computes them.

    Args:
        matches: per-image matching results of one evaluation.
        W: (B, N) int64 image weights (rows of :func:`resample_weights`, or
            :func:`identity_weights`).
    Returns:
        ``{"AR", "AR_VSD", "AR_MSSD", "AR_MSPD"}`` (BOP19, the evaluated metrics) or
        ``{"AP", "AP_MSSD", "AP_MSPD", "AP_MSSD_mm"}`` (BOP24): (B,) float64 each, and
        ``"per_object"``: ``{obj_id: (B,) float64}`` (NaN in resamples without a target of it).
    """
    W = np.asarray(W, dtype=np.int64)
    if W.ndim != 2 or W.shape[1] != matches.n_images:
        raise ConfigError(f"bootstrap weights: expected shape (B, {matches.n_images}), got {W.shape}")
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1, user_api="blas"):  # small products: threads only contend
        return _scores_of_weights(matches, W)


def _scores_of_weights(matches, W: np.ndarray) -> dict:
    if isinstance(matches, Bop19Matches):
        parts = [_bop19_scores(matches, W[s:s + _CHUNK]) for s in range(0, len(W), _CHUNK)]
    else:
        design = _bop24_design(matches)
        parts = [_bop24_scores(matches, W[s:s + _CHUNK], design) for s in range(0, len(W), _CHUNK)]
    if not parts:
        return {}
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k != "per_object"}
    out["per_object"] = {o: np.concatenate([p["per_object"][o] for p in parts]) for o in parts[0]["per_object"]}
    return out


def dataset_seed_offset(dataset: str) -> int:
    """The seed offset of a dataset's resamples where several datasets are resampled together (each on its
    own: they are independent); stable across runs, benches and reports, so two runs of one dataset
    still share their resamples."""
    import zlib

    return zlib.crc32(dataset.encode()) % 100_003


def percentile_interval(values: np.ndarray, level: float = DEFAULT_LEVEL) -> tuple[float, float]:
    """``(low, high)`` percentile interval of the finite ``values`` (NaN when none is finite)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return float("nan"), float("nan")
    a = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(v, [a, 100.0 - a])
    return float(lo), float(hi)


def score_intervals(matches: Bop19Matches | Bop24Matches,
                    settings: BootstrapSettings | None = None) -> dict:
    """Percentile intervals of every score of one evaluation (JSON-serialisable).

    Returns:
        ``{"<score>_ci_low": float, "<score>_ci_high": float}`` for each score (``AR``,
        ``AR_VSD``, ... or ``AP``, ``AP_MSSD``, ...) and ``"ci"``: ``{"level", "n_boot",
        "seed", "unit": "image", "n_images", "per_object": {obj_id: [low, high]}}``.
    """
    settings = settings or BootstrapSettings()
    W = resample_weights(matches.n_images, int(settings.n_boot), int(settings.seed))
    boot = scores_of_weights(matches, W)
    out: dict = {}
    for k, v in boot.items():
        if k == "per_object":
            continue
        out[f"{k}_ci_low"], out[f"{k}_ci_high"] = _json_interval(percentile_interval(v, settings.level))
    out["ci"] = {"level": float(settings.level), "n_boot": int(settings.n_boot), "seed": int(settings.seed),
                 "unit": "image", "n_images": matches.n_images,
                 "per_object": {int(o): _json_interval(percentile_interval(v, settings.level))
                                for o, v in boot.get("per_object", {}).items()}}
    return out


def _json_interval(iv: tuple[float, float]) -> list[float | None]:
    """``[low, high]``, None for an undefined end (no resample held a target of the object)."""
    return [x if np.isfinite(x) else None for x in iv]


def score_draws(matches: Bop19Matches | Bop24Matches, score: str, settings: BootstrapSettings | None = None,
                seed_offset: int = 0) -> tuple[float, np.ndarray]:
    """``(observed score, (B,) scores of the resamples)`` of one score name (``AR``, ``AP_MSSD``,
    ...). The resamples depend only on the number of images, B and ``seed + seed_offset``: two
    evaluations of the same images get the same resamples, so ``draws_a - draws_b`` is the
    paired bootstrap of their difference (independent datasets: distinct ``seed_offset``)."""
    settings = settings or BootstrapSettings()
    W = resample_weights(matches.n_images, int(settings.n_boot), int(settings.seed) + int(seed_offset))
    one = scores_of_weights(matches, identity_weights(matches.n_images))
    if score not in one or score == "per_object":
        raise ConfigError(f"score {score!r}: not among this evaluation's scores "
                          f"({', '.join(k for k in one if k != 'per_object')})")
    return float(one[score][0]), scores_of_weights(matches, W)[score]


@dataclass(frozen=True)
class PairedDifference:
    """Score of run A minus score of run B on the same images, with its paired bootstrap.

    Attributes:
        score_name: ``AR``, ``AR_MSSD``, ``AP``, ...
        a, b: the two runs' scores; diff: ``a - b``.
        low, high: percentile interval of the difference over the resamples.
        flip_fraction: fraction of resamples whose difference does not have the sign of
            ``diff`` (zero counts as no sign; with ``diff == 0``: the resamples with a non-zero
            difference).
        excludes_zero: the interval lies strictly on one side of 0.
        n_images, n_boot, level, seed: how it was drawn.
    """

    score_name: str
    a: float
    b: float
    diff: float
    low: float
    high: float
    flip_fraction: float
    n_images: int
    n_boot: int
    level: float
    seed: int

    @property
    def excludes_zero(self) -> bool:
        return bool(self.low > 0.0 or self.high < 0.0)

    def as_dict(self) -> dict:
        return {"score": self.score_name, "a": self.a, "b": self.b, "diff": self.diff, "ci_low": self.low,
                "ci_high": self.high, "flip_fraction": self.flip_fraction, "excludes_zero": self.excludes_zero,
                "n_images": self.n_images, "n_boot": self.n_boot, "level": self.level, "seed": self.seed}


def check_paired(a: Bop19Matches | Bop24Matches, b: Bop19Matches | Bop24Matches,
                 names: tuple[str, str] = ("A", "B")) -> None:
    """Raise :class:`DataError` unless ``a`` and ``b`` were evaluated on the same targets."""
    na, nb = names
    if a.task != b.task:
        raise DataError(f"{na} is a {a.task} evaluation, {nb} a {b.task} one: compare runs of one task")
    if a.dataset != b.dataset:
        raise DataError(f"{na} is on dataset {a.dataset!r}, {nb} on {b.dataset!r}: a paired comparison needs "
                        "the same images")
    ka, kb = {tuple(k) for k in a.image_keys.tolist()}, {tuple(k) for k in b.image_keys.tolist()}
    if a.image_keys.shape != b.image_keys.shape or not np.array_equal(a.image_keys, b.image_keys):
        only_a, only_b = sorted(ka - kb)[:3], sorted(kb - ka)[:3]
        raise DataError(f"{na} and {nb} were evaluated on different images ({len(ka)} vs {len(kb)} target images; "
                        f"only in {na}: {only_a or 'none'}, only in {nb}: {only_b or 'none'}, as (scene_id, im_id)); "
                        "rerun both with the same --limit-images / targets")
    if not (np.array_equal(a.obj_ids, b.obj_ids) and np.array_equal(a.n_targets, b.n_targets)):
        raise DataError(f"{na} and {nb} have different GT targets on the same images: they were evaluated on "
                        "different versions of the dataset")
    if tuple(a.metrics) != tuple(b.metrics):
        raise DataError(f"{na} was scored with {','.join(a.metrics)}, {nb} with {','.join(b.metrics)}: "
                        "compare runs evaluated with the same --metrics")


def paired_difference(a: Bop19Matches | Bop24Matches, b: Bop19Matches | Bop24Matches,
                      settings: BootstrapSettings | None = None, scores: tuple[str, ...] | None = None,
                      names: tuple[str, str] = ("A", "B")) -> list[PairedDifference]:
    """Paired bootstrap of ``score(a) - score(b)``: both scored on the same resamples of images.

    Args:
        a, b: matching results of two runs on the same images (:func:`check_paired`).
        scores: the score names to compare (default: every score of the task, main first).
    """
    settings = settings or BootstrapSettings()
    check_paired(a, b, names)
    W = resample_weights(a.n_images, int(settings.n_boot), int(settings.seed))
    one = identity_weights(a.n_images)
    pa, pb = scores_of_weights(a, one), scores_of_weights(b, one)
    ba, bb = scores_of_weights(a, W), scores_of_weights(b, W)
    keys = scores or (a.score_name,) + tuple(k for k in pa if k not in ("per_object", a.score_name))
    out = []
    for k in keys:
        if k not in pa:
            raise ConfigError(f"score {k!r}: not among this evaluation's scores ({', '.join(x for x in pa if x != 'per_object')})")
        d_obs = float(pa[k][0] - pb[k][0])
        d = ba[k] - bb[k]
        lo, hi = percentile_interval(d, settings.level)
        flip = float(np.mean(np.sign(d) != np.sign(d_obs)))
        out.append(PairedDifference(k, float(pa[k][0]), float(pb[k][0]), d_obs, lo, hi, flip, a.n_images,
                                    int(settings.n_boot), float(settings.level), int(settings.seed)))
    return out
