"""The paper's recipe and every deviation from it: ``freezev2-paper`` applies the paper's recorded values
(``pipelines/paper_recipe.py``); each shipped preset differs from it exactly in the fields docs/deviations.md
names for it (or for the preset it extends), with the values written there; every field the paper is silent on
has its row; the deviations suite reverts each deviation of ``freezev2``."""
from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

from bopbench.pipelines.config import PRESET_DIR, config_flat, list_presets, load_preset, valid_keys
from bopbench.pipelines.paper_recipe import DEVIATIONS, PAPER_PRESET, RECIPE, RUN_FIELDS, paper_values
from bopbench.pipelines.suites import reverted_fields, suite_configs, suite_presets

DOC = Path(__file__).resolve().parents[2] / "docs" / "deviations.md"
ROW = re.compile(r"^\|\s*`(?P<field>[a-z_]+(?:\.[a-z_0-9]+)?)`\s*\|(?P<rest>.*)\|\s*$")
VALUE = re.compile(r"`(?P<preset>[a-z0-9-]+) = (?P<value>[^`]+)`")


def doc_rows() -> dict[str, dict[str, object]]:
    """docs/deviations.md's table: field → {preset: value} of its 'values' cell (the third column)."""
    rows: dict[str, dict[str, object]] = {}
    for line in DOC.read_text().splitlines():
        m = ROW.match(line)
        if not m:
            continue
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", m["rest"])]  # "\|" is a pipe inside a cell
        assert m["field"] not in rows, f"docs/deviations.md: two rows for {m['field']}"
        rows[m["field"]] = {v["preset"]: tomllib.loads(f"x = {v['value']}")["x"] for v in VALUE.finditer(cells[1])}
    return rows


def parent(preset: str) -> str | None:
    return tomllib.loads((PRESET_DIR / f"{preset}.toml").read_text()).get("extends")


def lineage(preset: str) -> list[str]:
    """The preset and the presets it extends, nearest first."""
    out = [preset]
    while (p := parent(out[-1])) is not None:
        out.append(p)
    return out


METHOD_KEYS = sorted(k for k in valid_keys() if k not in RUN_FIELDS)


def test_the_record_covers_every_method_field_once():
    assert sorted(RECIPE) == METHOD_KEYS, "every config field (but the run's) has its paper record"
    assert all(re.fullmatch(r"L\d+(-\d+)?(, L\d+(-\d+)?)*", r.line) for r in RECIPE.values())


def test_freezev2_paper_is_the_papers_recipe():
    flat = config_flat(load_preset(PAPER_PRESET))
    wrong = {k: (flat[k], v) for k, v in paper_values().items() if flat[k] != v}
    assert not wrong, f"freezev2-paper differs from the paper's recorded values (preset, paper): {wrong}"
    assert parent(PAPER_PRESET) is None
    assert lineage("freezev2") == ["freezev2", PAPER_PRESET]


def test_every_field_the_paper_is_silent_on_has_its_row_naming_freezev2_paper():
    rows = doc_rows()
    silent = [k for k, r in RECIPE.items() if r.silent]
    missing = [k for k in silent if PAPER_PRESET not in rows.get(k, {})]
    assert not missing, f"docs/deviations.md: no row naming {PAPER_PRESET}'s value for these silent fields: {missing}"


@pytest.mark.parametrize("preset", list_presets())
def test_each_preset_differs_from_the_paper_exactly_where_its_rows_say(preset):
    """A preset's value of a field is the value the field's row gives for it or the nearest preset it extends,
    else the paper's: so a difference from the paper without a row, or a row that says otherwise, fails."""
    rows, flat = doc_rows(), config_flat(load_preset(preset))
    paper = config_flat(load_preset(PAPER_PRESET))
    for key in METHOD_KEYS:
        named = [rows.get(key, {})[p] for p in lineage(preset) if p in rows.get(key, {})]
        expected = named[0] if named else paper[key]
        if isinstance(expected, int) and not isinstance(expected, bool) and isinstance(flat[key], float):
            expected = float(expected)
        assert flat[key] == expected, (
            f"{preset}: {key} = {flat[key]!r}, but docs/deviations.md gives "
            f"{'no row for it (the paper: ' + repr(paper[key]) + ')' if not named else repr(expected)}")


def test_the_doc_names_only_shipped_presets_and_known_fields():
    rows = doc_rows()
    assert set(rows) <= set(METHOD_KEYS)
    assert {p for r in rows.values() for p in r} <= set(list_presets())


def test_deviations_suite_reverts_each_deviation_of_freezev2():
    base = load_preset("freezev2")
    paper = config_flat(load_preset(PAPER_PRESET))
    for name, keys in DEVIATIONS.items():
        changes = reverted_fields(base, name)
        assert changes and set(changes) <= set(keys) and all(paper[k] == v for k, v in changes.items()), name
    cfgs = suite_configs(suite_presets(None, "deviations"), None, None, None)
    assert [c.name for c in cfgs] == ["freezev2"] + [f"revert-{d}" for d in DEVIATIONS] + ["revert-all"]
    # all reverted = freezev2-strict: the paper's method with the offline backends
    strict = config_flat(load_preset("freezev2-strict"))
    assert {k: v for k, v in config_flat(cfgs[-1]).items() if strict[k] != v} == {"name": "revert-all"}
    # on another base: only what that base has
    fast = suite_configs(suite_presets(None, "deviations"), "freezev2-fast", ["matching.k=5"], "detection")
    assert fast[0].name == "freezev2-fast" and all(c.matching.k == 5 and c.task == "detection" for c in fast)
    by_name = {c.name: c for c in fast}
    assert by_name["revert-icp-cost@freezev2-fast"].refinement.icp_source_stride == 1  # freezev2-fast's own
    assert by_name["revert-icp-cost@freezev2-fast"].refinement.icp_relative_change == 1e-6
