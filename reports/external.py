"""Runs of other methods tracked with ``bopbench track`` (tag ``bopbench.external=true``).

They have a score, a time per image (from their CSV's ``time`` column) and intervals, but no
stage breakdown: the report says so where stage times are drawn.
"""
from __future__ import annotations

import html

from bopbench.core.run_record import EXTERNAL_TAG
from bopbench.reports.runs import RunRecord, unique_labels


def external_runs(runs: list[RunRecord]) -> list[RunRecord]:
    """The runs tracked from another method's results file."""
    return [r for r in runs if r.tags.get(EXTERNAL_TAG) == "true"]


def external_note_html(runs: list[RunRecord]) -> str:
    """A note naming the external runs (no stage breakdown), or "" when there are none."""
    ext = external_runs(runs)
    if not ext:
        return ""
    labels = unique_labels(runs)
    names = "; ".join(html.escape(labels[r.run_id]) for r in ext)
    return (f'<p class="note">External runs (results files of other methods tracked with <code>bopbench track</code>; '
            f'their time is the CSV\'s <code>time</code> column, with no stage breakdown): {names}.</p>')
