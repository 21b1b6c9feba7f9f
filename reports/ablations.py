"""Ablation tables laid out like FreeZeV2's Tables 4–5: the paper's ablations, and our deviations from the paper.

The paper's ablations: runs of the ablation presets (``bopbench bench --suite ablations``; config tags
``abl-k1`` or ``abl-k1@<base>``) are grouped by dataset × task × ensemble × base; a group with the reference
config (``abl-ref`` or ``abl-ref@<base>``) and at least one ablation becomes one table. Per row: the paper's
row and label, what our config changes (from the runs' params), our score with its 95 % bootstrap interval
(``<score>_ci_low`` / ``_ci_high`` metrics; a dash while absent), our seconds per image, our change against
the reference with its paired bootstrap interval (both runs scored on the same resampled images, as
``bopbench compare``), the paper's mean AR and change, and a verdict: "agrees" (our interval excludes 0 on the
paper's side), "opposite" (it excludes 0 on the other side), "within noise" (it holds 0).

Our deviations (``bopbench bench --suite deviations``; configs ``revert-<deviation>`` or
``revert-<deviation>@<base>``, reference = the base config itself): one table per dataset × task × ensemble ×
base, one row per deviation reverted to the paper's value (and all of them), with the same columns except
the paper's, and a verdict on the deviation: "helps" (reverting it lowers the score beyond the noise),
"hurts" (reverting it raises the score beyond the noise), "within noise".
"""
from __future__ import annotations

import html
from dataclasses import dataclass

from bopbench.reports.paper_ablations import (CITATION, DATASETS, REFERENCE_PRESET, REFERENCE_ROW, ROWS,
                                              PaperRow, row_of)
from bopbench.reports.runs import MISSING, RunRecord, fmt, latest_per_key

BASE_SEPARATOR = "@"  # as bopbench.pipelines.suites names a preset run on another base
REVERT_PREFIX = "revert-"  # as bopbench.pipelines.suites names the deviations suite's configs
DEFAULT_BASE = "freezev2"
_NOT_CONFIG = ("version.",)


@dataclass(frozen=True)
class AblationRow:
    """One config of an ablation table (our run beside the paper's row; ``paper`` None for a deviation row)."""

    config: str
    paper: PaperRow | None
    run_id: str
    changed: tuple[str, ...]  # "matching.k: 10 → 1", from the params against the reference run
    score: float | None
    ci_low: float | None
    ci_high: float | None
    seconds: float | None
    delta: float | None  # our score minus the reference's (same units as score)
    delta_low: float | None = None  # paired bootstrap interval of delta (None: no matching results to pair)
    delta_high: float | None = None
    is_reference: bool = False

    @property
    def paper_delta(self) -> float | None:
        """The paper's change of mean AR against its reference row (fraction, like our scores)."""
        return None if self.paper is None else (self.paper.mean_ar - REFERENCE_ROW.mean_ar) / 100.0

    @property
    def within_noise(self) -> bool | None:
        """Our paired interval holds 0 (None: no paired interval)."""
        if self.delta_low is None or self.delta_high is None:
            return None
        return self.delta_low <= 0.0 <= self.delta_high

    @property
    def verdict(self) -> str | None:
        """Paper rows: "agrees" / "opposite" / "within noise"; deviation rows: "helps" / "hurts" / "within noise"
        (reverting the deviation lowers / raises the score beyond the noise); "no change" when the difference is
        0 on every resample; None for the reference row or without a paired interval."""
        if self.is_reference or self.within_noise is None:
            return None
        if self.delta_low == self.delta_high == 0.0:  # the same score on every resample: no pose changed the score
            return "no change"
        if self.within_noise:
            return "within noise"
        if self.paper is None:
            return "helps" if self.delta < 0 else "hurts"
        return "agrees" if (self.delta > 0) == (self.paper_delta > 0) else "opposite"

    @property
    def agrees(self) -> bool | None:
        """Our change has the paper's sign beyond the noise (True), the opposite sign beyond it (False), or
        neither / unknown (None)."""
        return {"agrees": True, "opposite": False}.get(self.verdict or "")


@dataclass(frozen=True)
class AblationTable:
    dataset: str
    task: str
    ensemble: str
    base: str
    score_name: str
    rows: tuple[AblationRow, ...]
    kind: str = "paper"  # "paper" (Tables 4-5) | "deviations"


def split_config(config: str) -> tuple[str, str]:
    """``"abl-k1@freezev2-fast"`` → ``("abl-k1", "freezev2-fast")``; ``"abl-k1"`` → ``("abl-k1", "freezev2")``."""
    preset, _, base = config.partition(BASE_SEPARATOR)
    return preset, base or DEFAULT_BASE


def _config_params(r: RunRecord) -> dict[str, str]:
    return {k: v for k, v in r.params.items() if "." in k and not k.startswith(_NOT_CONFIG)}


def _changes(run: RunRecord, ref: RunRecord) -> tuple[str, ...]:
    a, b = _config_params(ref), _config_params(run)
    return tuple(f"{k}: {a.get(k, MISSING)} → {b.get(k, MISSING)}" for k in sorted(set(a) | set(b))
                 if a.get(k) != b.get(k))


def _paired(run: RunRecord, ref: RunRecord, matches: dict, score_name: str) -> tuple[float | None, float | None]:
    """The paired bootstrap interval of ``score(run) - score(ref)`` from their matching results, or (None, None)."""
    from bopbench.core.errors import BopbenchError
    from bopbench.evaluation.bootstrap import paired_difference

    a, b = matches.get(run.run_id), matches.get(ref.run_id)
    if a is None or b is None or run.run_id == ref.run_id:
        return None, None
    try:
        (d,) = paired_difference(a, b, scores=(score_name,))
    except BopbenchError:  # other images or metrics: no pairing
        return None, None
    return d.low, d.high


def _row(r: RunRecord, ref: RunRecord, paper: PaperRow | None, matches: dict, is_reference: bool) -> AblationRow:
    name = ref.score_name
    score = r.metrics.get(name)
    delta = None if score is None or ref.score is None else score - ref.score
    lo, hi = _paired(r, ref, matches, name)
    return AblationRow(r.config, paper, r.run_id, _changes(r, ref), score, r.metrics.get(f"{name}_ci_low"),
                       r.metrics.get(f"{name}_ci_high"), r.sec_per_image, delta, lo, hi, is_reference)


def _groups(runs: list[RunRecord], keep) -> dict[tuple, dict[str, RunRecord]]:
    """Runs by (dataset, task, ensemble, base) → {preset: run}, for the configs ``keep(preset, base)`` accepts."""
    groups: dict[tuple, dict[str, RunRecord]] = {}
    for r in latest_per_key(runs):
        preset, base = split_config(r.config)
        if keep(preset, base):
            groups.setdefault((r.dataset, r.task, r.ensemble, base), {})[preset] = r
    return groups


def ablation_tables(runs: list[RunRecord], matches: dict | None = None) -> list[AblationTable]:
    """The paper-ablation tables of ``runs`` (latest run per combination); [] when no ablation was run.

    ``matches``: ``{run_id: matching results}`` (``reports.runs.download_matches``) for the paired intervals.
    """
    matches = matches or {}
    tables = []
    for (dataset, task, ensemble, base), by_preset in sorted(_groups(runs, lambda p, b: row_of(p) is not None).items()):
        ref = by_preset.get(REFERENCE_PRESET)
        if ref is None or len(by_preset) < 2:
            continue
        rows = [_row(by_preset[p.preset], ref, p, matches, p.preset == REFERENCE_PRESET)
                for p in sorted(ROWS, key=lambda p: (p.preset != REFERENCE_PRESET, p.table, p.row))
                if p.preset in by_preset]
        tables.append(AblationTable(dataset, task, ensemble, base, ref.score_name, tuple(rows)))
    return tables


def deviation_tables(runs: list[RunRecord], matches: dict | None = None) -> list[AblationTable]:
    """The deviation tables of ``runs`` (``bench --suite deviations``): per group, the base run first, then each
    ``revert-*`` run; [] when none was run."""
    matches = matches or {}
    ref_runs = {(r.dataset, r.task, r.ensemble, r.config): r for r in latest_per_key(runs)}
    tables = []
    for (dataset, task, ensemble, base), by_preset in sorted(
            _groups(runs, lambda p, b: p.startswith(REVERT_PREFIX)).items()):
        ref = ref_runs.get((dataset, task, ensemble, base))
        if ref is None:
            continue
        rows = [_row(ref, ref, None, matches, True)] + [_row(by_preset[p], ref, None, matches, False)
                                                        for p in sorted(by_preset, key=_revert_order)]
        tables.append(AblationTable(dataset, task, ensemble, base, ref.score_name, tuple(rows), "deviations"))
    return tables


def _revert_order(preset: str) -> tuple[bool, str]:
    return preset == REVERT_PREFIX + "all", preset


def _signed(v: float | None, digits: int = 3) -> str:
    return MISSING if v is None else f"{v:+.{digits}f}"


_VERDICT_CLASS = {"agrees": "agree", "helps": "agree", "opposite": "disagree", "hurts": "disagree",
                  "within noise": "noise", "no change": "noise"}


def _verdict_cell(a: AblationRow) -> str:
    if a.is_reference:
        return "<td class='ref'>reference</td>"
    if a.verdict is None:
        return f"<td class='missing'>{MISSING if a.delta is None else 'no paired interval'}</td>"
    text = f"<b>{a.verdict}</b>" if a.verdict in ("opposite", "hurts") else a.verdict
    return f"<td class='{_VERDICT_CLASS[a.verdict]}'>{text}</td>"


def _delta_cells(a: AblationRow) -> list[str]:
    if a.is_reference:
        return ["", ""]
    iv = MISSING if a.delta_low is None else f"[{a.delta_low:+.3f}, {a.delta_high:+.3f}]"
    return [_signed(a.delta), iv]


def _row_html(t: AblationTable, a: AblationRow) -> str:
    esc = html.escape
    nothing = "—" if a.is_reference else "<span class='note'>nothing?</span>"
    changed = "<br>".join(esc(c) for c in a.changed) or nothing
    ci = MISSING if a.ci_low is None or a.ci_high is None else f"[{a.ci_low:.3f}, {a.ci_high:.3f}]"
    if t.kind == "paper":
        where = f"T{a.paper.table} r{a.paper.row}" + (" = T5 r2" if a.is_reference else "")
        lead = [esc(where), f"{esc(a.paper.configuration)}<br><code>{esc(a.config)}</code>"]
        tail = [f"{a.paper.mean_ar:.1f}", "" if a.is_reference else _signed(a.paper_delta * 100, 1),
                fmt(a.paper.seconds, 1)]
    else:
        lead, tail = [f"<code>{esc(a.config)}</code>"], []
    cells = lead + [changed, fmt(a.score), ci, fmt(a.seconds), *_delta_cells(a), *tail]
    first_num = len(lead) + 1
    tds = "".join(f"<td class='{'num' if i >= first_num else ''}{' missing' if c == MISSING else ''}'>{c}</td>"
                  for i, c in enumerate(cells))
    return f"<tr data-config='{esc(a.config)}'>{tds}{_verdict_cell(a)}</tr>"


def table_html(t: AblationTable) -> str:
    esc = html.escape
    ours = [t.score_name, "95 % interval", "s / image", f"Δ {t.score_name}", "paired 95 % interval of Δ"]
    if t.kind == "paper":
        head = ["paper", "configuration (paper)", "what our config changes", *ours, "paper AR (mean)", "paper Δ AR",
                "paper s / image", "verdict"]
    else:
        head = ["config", "what reverting changes", *ours, "the deviation"]
    ths = "".join(f"<th>{esc(h)}</th>" for h in head)
    rows = "".join(_row_html(t, a) for a in t.rows)
    counts = {v: sum(1 for a in t.rows if a.verdict == v) for v in _VERDICT_CLASS}
    known = ", ".join(f"{n} {v}" for v, n in counts.items() if n)
    title = "" if t.kind == "paper" else "deviations from the paper reverted one at a time — "
    return (f"<h3>{esc(title)}{esc(t.dataset)} · {esc(t.ensemble)} · base <code>{esc(t.base)}</code> — "
            f"{esc(t.task)}</h3><table class='bop-table ablations'><thead><tr>{ths}</tr></thead>"
            f"<tbody>{rows}</tbody></table>"
            f"<p class='note'>Verdicts from the paired interval: {esc(known) or 'none yet (no paired intervals)'}.</p>")


def ablations_html(tables: list[AblationTable]) -> str:
    body = "".join(table_html(t) for t in tables)
    if not any(t.kind == "paper" for t in tables):
        return body
    return body + (f"<p class='note'>Paper: {html.escape(CITATION)} Its AR is the mean over "
                   f"{', '.join(DATASETS)} (CNOS masks, DINOv2 + GeDi features); ours is on the dataset named "
                   f"above, so compare directions of change, not values.</p>")


def ablations_data(tables: list[AblationTable]) -> list[dict]:
    """JSON-ready form of the tables (embedded in the page's data)."""
    def row(a: AblationRow) -> dict:
        paper = {} if a.paper is None else {"paper_table": a.paper.table, "paper_row": a.paper.row,
                                            "paper_mean_ar": a.paper.mean_ar, "paper_delta": a.paper_delta}
        return {"config": a.config, "run_id": a.run_id, "changed": list(a.changed), "score": a.score,
                "ci": [a.ci_low, a.ci_high], "seconds": a.seconds, "delta": a.delta,
                "delta_ci": [a.delta_low, a.delta_high], "verdict": a.verdict, **paper}

    return [{"kind": t.kind, "dataset": t.dataset, "task": t.task, "ensemble": t.ensemble, "base": t.base,
             "score_name": t.score_name, "rows": [row(a) for a in t.rows]} for t in tables]
