"""``bopbench submit``: the synthetic stand-ins' submission passes the toolkit's checker; broken files are refused.

The valid submission's files are compared byte for byte (SHA-256) with the ones the official
``scripts/check_results_bop19.py`` was run on (``submission_verdict.json``, made by
``submission_case.py`` with the toolkit commit it names), whose verdict on each was "OK".
"""
from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import pytest
from submission_case import CONFIG, DATASETS, ENSEMBLE, VERDICT_FILE, bench_like_outputs, sha256

from bopbench.core.errors import DataError
from bopbench.datasets.bop import BopDataset
from bopbench.datasets.submission import check_submission_csv
from bopbench.pipelines.cli import main
from bopbench.pipelines.submit import make_submission


@pytest.fixture(scope="module")
def bench_out(like_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bench") / "out"
    bench_like_outputs(like_root, out)
    return out


def test_submission_passes_the_toolkits_checker(like_root, bench_out, tmp_path):
    sub = make_submission(like_root, list(DATASETS), bench_out, CONFIG, ENSEMBLE, tmp_path / "sub")
    method = "freezev2-fast-tight+bloated"
    assert sub.archive == tmp_path / "sub" / f"{method}_bop19-submission.zip"
    with zipfile.ZipFile(sub.archive) as zf:
        names = sorted(zf.namelist())
        zf.extractall(tmp_path / "files")
    assert names == sorted(f"{method}_{d}-test.csv" for d in DATASETS)
    record = json.loads(VERDICT_FILE.read_text())
    assert record["toolkit_commit"] == "cea62d651c7e395b2e1962b9749e4e89693c6ac4"
    assert sorted(record["files"]) == names
    for n in names:  # the very files the toolkit's checker said OK to
        assert record["files"][n] == {"sha256": sha256(tmp_path / "files" / n), "check_msg": "OK"}
    summary = json.loads(sub.summary.read_text())
    for f in summary["files"]:
        ds = BopDataset.open(like_root, f["dataset"])
        targets = ds.targets("localization")
        assert f["target_images"] == len({(t.scene_id, t.im_id) for t in targets}) == f["images"]
        assert f["rows"] == sum(t.inst_count for t in targets)


def _broken(bench_out: Path, tmp_path: Path, edit) -> tuple[Path, Path]:
    """A copy of the bench outputs whose LM-O CSV ``edit(lines)`` changed; (out folder, the CSV)."""
    out = tmp_path / "out"
    shutil.copytree(bench_out, out)
    csv = next((out / "lmo").rglob("*.csv"))
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join(edit(lines)) + "\n")
    return out, csv


def _refusal(like_root, out: Path, tmp_path: Path) -> str:
    with pytest.raises(DataError) as e:
        make_submission(like_root, list(DATASETS), out, CONFIG, ENSEMBLE, tmp_path / "sub")
    assert not (tmp_path / "sub").exists()  # nothing written before every file passed
    return str(e.value)


def test_a_missing_image_is_refused(like_root, bench_out, tmp_path):
    def drop_first_image(lines):
        first = lines[1].split(",")[:2]
        return [ln for ln in lines if ln.split(",")[:2] != first]
    out, csv = _broken(bench_out, tmp_path, drop_first_image)
    msg = _refusal(like_root, out, tmp_path)
    original = next((bench_out / "lmo").rglob("*.csv")).read_text().splitlines()
    sc, im = (int(v) for v in original[1].split(",")[:2])
    assert str(csv) in msg and f"scene {sc} image {im}" in msg and "have no row" in msg


def test_nan_is_refused_naming_the_line(like_root, bench_out, tmp_path):
    def nan_score(lines):
        f = lines[3].split(",")
        f[3] = "nan"
        return lines[:3] + [",".join(f)] + lines[4:]
    out, csv = _broken(bench_out, tmp_path, nan_score)
    msg = _refusal(like_root, out, tmp_path)
    assert str(csv) in msg and "line 4" in msg


def test_a_duplicated_line_is_refused_naming_both(like_root, bench_out, tmp_path):
    out, csv = _broken(bench_out, tmp_path, lambda lines: lines[:6] + [lines[2]] + lines[6:])
    msg = _refusal(like_root, out, tmp_path)
    assert str(csv) in msg and "line 7: repeats line 3" in msg


def test_times_differing_within_an_image_are_refused(like_root, bench_out, tmp_path):
    def change_time(lines):
        key = lines[1].split(",")[:2]
        j = next(i for i in range(2, len(lines)) if lines[i].split(",")[:2] == key)  # the image's second row
        f = lines[j].split(",")
        f[6] = str(float(f[6]) + 0.5)
        return lines[:j] + [",".join(f)] + lines[j + 1:], j + 1
    holder = {}

    def edit(lines):
        new, holder["line"] = change_time(lines)
        return new
    out, csv = _broken(bench_out, tmp_path, edit)
    msg = _refusal(like_root, out, tmp_path)
    assert str(csv) in msg and f"line {holder['line']}: time" in msg


def test_a_file_named_for_another_dataset_is_refused(like_root, bench_out):
    csv = next((bench_out / "tless").rglob("*.csv"))
    with pytest.raises(DataError, match="dataset 'tless'.*freezev2-fast-tight\\+bloated_lmo-test.csv"):
        check_submission_csv(csv, BopDataset.open(like_root, "lmo"))


def test_submit_command(like_root, bench_out, tmp_path, capsys):
    rc = main(["submit", "--datasets", ",".join(DATASETS), "--bop-root", str(like_root), "--out", str(bench_out),
               "--config", CONFIG, "--ensemble", ",".join(ENSEMBLE), "--method", "fzv2", "--dest", str(tmp_path)])
    text = capsys.readouterr().out
    assert rc == 0 and (tmp_path / "fzv2_bop19-submission.zip").is_file()
    assert "fzv2_hb-test.csv" in text and "target images present" in text
    rc = main(["submit", "--datasets", "lmo", "--bop-root", str(like_root), "--out", str(tmp_path / "none"),
               "--config", CONFIG, "--ensemble", "tight"])
    assert rc == 2 and "not found" in capsys.readouterr().err
