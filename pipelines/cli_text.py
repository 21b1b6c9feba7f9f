"""The CLI's text: parsing the ensemble arguments (``--segmentation``, ``--ensembles``, a bench's
subsets) and the tables printed after a run (:func:`results_table`, :func:`failure_summary`)."""
from __future__ import annotations

import itertools
import re
from collections import Counter

from bopbench.core.errors import ConfigError
from bopbench.pipelines.ensembles import MAX_ENSEMBLE_SEGMENTERS


def parse_ensembles(segmentation: str | None, ensembles: str | None) -> list[tuple[str, ...]]:
    """``--segmentation a,b`` → ``[("a","b")]``; ``--ensembles "a;b;a,b"`` → three ensembles."""
    if segmentation and ensembles:
        raise ConfigError("--segmentation and --ensembles: give one or the other")
    text = ensembles if ensembles else segmentation
    if not text:
        raise ConfigError("no segmentation given: use --segmentation a,b or --ensembles 'a;b;a,b'")
    out = []
    for part in text.split(";"):
        names = tuple(n.strip() for n in part.split(",") if n.strip())
        if not names:
            raise ConfigError(f"--ensembles {text!r}: empty ensemble")
        if len(set(names)) != len(names):
            raise ConfigError(f"ensemble {part!r}: a segmenter is listed twice")
        if names not in out:
            out.append(names)
    return out


def every_ensemble(segmenters: tuple[str, ...], all_ensembles: bool = False) -> tuple[list[tuple[str, ...]], str | None]:
    """Every non-empty subset of ``segmenters`` (2^K - 1), singles first, then pairs, ..., the union.

    A union of segmenters that already ran costs only its NMS (its masks' nodes are the
    members' nodes), so by default a bench compares them all. Above
    :data:`MAX_ENSEMBLE_SEGMENTERS` segmenters (unless ``all_ensembles``) only the singles and
    the full union are returned, with a note saying so (second item; None otherwise).

    ``("a", "b", "c")`` -> ``[(a,), (b,), (c,), (a, b), (a, c), (b, c), (a, b, c)]``.
    """
    names = tuple(dict.fromkeys(segmenters))
    k = len(names)
    if k > MAX_ENSEMBLE_SEGMENTERS and not all_ensembles:
        note = (f"{k} segmenters would make {2 ** k - 1} ensembles (every non-empty subset); running each "
                f"alone and their union ({k + 1} ensembles). Pass --all-ensembles to run every subset, or "
                f"--ensembles 'a;b;a,b' to pick them.")
        return [(s,) for s in names] + [names], note
    return [c for size in range(1, k + 1) for c in itertools.combinations(names, size)], None


def failure_summary(run) -> str:
    """Readable lines: how many images failed, and why (grouped by reason)."""
    lines = []
    for r in run.results:
        if not r.failed and not r.skipped_candidates:
            continue
        # group by the reason with its numbers and candidate provenance masked
        reasons = Counter(re.sub(r"\d+", "#", reason.split(" [candidate")[0])[:200] for reason in r.failed.values())
        lines.append(f"{r.label}: {len(r.failed)} of {r.n_images} images failed"
                     + (f", {r.skipped_candidates} candidates skipped" if r.skipped_candidates else ""))
        for reason, count in reasons.most_common(8):
            lines.append(f"    {count} x {reason}")
    return "\n".join(lines)


def results_table(run) -> str:
    """The ensemble comparison table: AR (or AP) and FPS per ensemble."""
    detection = any("AP" in r.metrics for r in run.results)
    cols = ["AP", "AP_MSSD", "AP_MSPD"] if detection else ["AR", "AR_VSD", "AR_MSSD", "AR_MSPD"]
    main = cols[0]
    if any("segAP" in r.metrics for r in run.results):  # the masks' BOP22 segmentation AP
        cols.append("segAP")
    head = f"{'ensemble':<28} {'images':>6} {'failed':>6} " + " ".join(f"{c:>8}" for c in cols) + \
           f" {main + ' 95% CI':>15} {'time/img':>9} {'p90':>7} {'max':>7} {'FPS':>7}"
    lines = [head, "-" * len(head)]
    for r in run.results:
        vals = " ".join(f"{r.metrics[c]:8.3f}" if c in r.metrics else f"{'-':>8}" for c in cols)
        lo, hi = r.metrics.get(f"{main}_ci_low"), r.metrics.get(f"{main}_ci_high")
        ci = f"[{lo:.3f}, {hi:.3f}]" if lo is not None and hi is not None else "-"
        lines.append(f"{r.label:<28} {r.n_images:6d} {len(r.failed):6d} {vals} {ci:>15} "
                     f"{r.metrics['mean_time']:9.3f} {r.metrics.get('time_p90', 0.0):7.3f} "
                     f"{r.metrics.get('time_max', 0.0):7.3f} {r.metrics['fps']:7.2f}")
    if any(f"{main}_ci_low" in r.metrics for r in run.results):
        lines.append(f"({main} 95% CI: percentile bootstrap over the images; time/img: mean seconds per image "
                     "(FPS = 1 / it), p90 / max over the images)")
    return "\n".join(lines)
