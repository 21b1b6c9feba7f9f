"""BOP22 segmentation / 2D detection: the official toolkit's recorded scores files (``coco_answers/``,
recorded by ``coco_answers.py``) are what ``bopbench eval --eval-path`` writes, byte for byte, on the
same stored inputs (the toolkit's GT COCO files, the targets, the detections files)."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from bopbench.evaluation.coco_eval import scores_file_name
from bopbench.pipelines.cli import main

HERE = Path(__file__).parent
DOC = json.loads((HERE / "coco_answers.json").read_text())
RUNS = [("segm", "amodal"), ("bbox", "amodal"), ("bbox", "modal")]
TASK_OF = {"segm": "segmentation", "bbox": "detection2d"}
CASES = [(case, f.name, ann, bt) for case in sorted(DOC["cases"])
         for f in sorted((HERE / "coco_answers" / case / "results").glob("*.json")) for ann, bt in RUNS]


@pytest.mark.parametrize("case", sorted(DOC["cases"]))
def test_inputs_are_the_recorded_ones(case):
    base = HERE / "coco_answers" / case
    files = {str(p.relative_to(base)): hashlib.sha256(p.read_bytes()).hexdigest()
             for p in sorted(base.rglob("*")) if p.is_file()}
    assert files == DOC["cases"][case]["files"]


def test_the_ignored_case_has_ignored_gt():
    anns = [a for p in (HERE / "coco_answers" / "synth-default-ignored").rglob("scene_gt_coco.json")
            for a in json.loads(p.read_text())["annotations"]]
    assert any(a["ignore"] for a in anns)  # the case exercises the fork's ignore flags


@pytest.mark.parametrize("case, results, ann, bbox_type", CASES)
def test_scores_file_equals_the_toolkits(case, results, ann, bbox_type, tmp_path, capsys):
    base = HERE / "coco_answers" / case
    code = main(["eval", "--bop-root", str(base / "root"), "--task", TASK_OF[ann], "--bbox-type", bbox_type,
                 "--results", str(base / "results" / results), "--eval-path", str(tmp_path)])
    assert code == 0, capsys.readouterr().err
    name = Path(results).name.split(".")[0]
    ours = (tmp_path / name / scores_file_name(ann, bbox_type)).read_text()
    assert ours == (base / "toolkit" / name / scores_file_name(ann, bbox_type)).read_text()
