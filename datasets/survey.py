"""What a folder of BOP datasets (``BOP_ROOT``) holds, as ``bopbench doctor`` reports it.

Every question is put to :class:`~bopbench.datasets.bop.BopDataset` (the layouts, the GT files, the
detection file names and folders stay there and in :mod:`~bopbench.datasets.layouts`); this module only
walks ``BOP_ROOT`` and collects the answers, one :class:`DatasetSurvey` per dataset folder.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from bopbench.core.errors import BopbenchError, DataError
from bopbench.datasets.bop import BopDataset
from bopbench.datasets.detections import read_detections
from bopbench.datasets.layouts import DETECTIONS_DIR


@dataclass(frozen=True)
class DetectionsSurvey:
    """One default-detections file: ``n_detections`` when it parses, else ``problem`` (the reader's message)."""

    segmenter: str
    path: Path
    n_detections: int = 0
    problem: str | None = None


@dataclass(frozen=True)
class DatasetSurvey:
    """One folder under BOP_ROOT.

    Attributes:
        name: the folder's name (the dataset name, e.g. ``tless``); path: ``BOP_ROOT/name``.
        problem: why the folder is not a BOP dataset bopbench can read (None: it is).
        split: the test split found; n_scenes / n_objects: what it holds.
        no_gt: why the split cannot be evaluated (None: every scene has its GT files).
        detections: every default-detections file found, per segmenter.
    """

    name: str
    path: Path
    problem: str | None = None
    split: str | None = None
    n_scenes: int = 0
    n_objects: int = 0
    no_gt: str | None = None
    detections: tuple[DetectionsSurvey, ...] = field(default_factory=tuple)


def dataset_folders(root: Path) -> list[Path]:
    """The folders under ``root`` that may be datasets (not the shared ``detections/`` folder, not hidden)."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and p.name != DETECTIONS_DIR and not p.name.startswith("."))


def looks_like_dataset_folder(path: Path) -> bool:
    """True if ``path`` itself holds a dataset's folders (a split of scene folders): a BOP_ROOT set one
    level too deep, at ``BOP_ROOT/<name>`` instead of ``BOP_ROOT``."""
    try:
        return bool(BopDataset.open(Path(path).parent, Path(path).name).scene_ids)
    except BopbenchError:
        return False


def survey_detections(ds) -> tuple[DetectionsSurvey, ...]:
    """Every default-detections file of every segmenter found for ``ds``, each read and checked."""
    out = []
    for seg in ds.find_segmenters():
        for path in ds.detection_files(seg):
            try:
                out.append(DetectionsSurvey(seg, path, n_detections=len(read_detections(path))))
            except BopbenchError as exc:
                out.append(DetectionsSurvey(seg, path, problem=str(exc)))
    return tuple(out)


def survey_dataset(root: Path, name: str) -> DatasetSurvey:
    """Open ``root/name`` as a BOP dataset and say what it holds, or why it cannot be read."""
    path = Path(root) / name
    try:
        ds = BopDataset.open(root, name)
        if not ds.scene_ids:
            raise DataError(f"{ds.split_dir}: no scene folders (000001/, ...) in the split folder")
        n_objects = len(ds.objects)
        ds.models_dir  # noqa: B018  (the folder of the models the method renders must exist)
    except BopbenchError as exc:
        return DatasetSurvey(name, path, problem=str(exc))
    return DatasetSurvey(name, path, split=ds.split, n_scenes=len(ds.scene_ids), n_objects=n_objects,
                         no_gt=ds.no_gt_reason(), detections=survey_detections(ds))


def survey_root(root: Path) -> list[DatasetSurvey]:
    """One :class:`DatasetSurvey` per folder under ``root`` (see :func:`dataset_folders`)."""
    return [survey_dataset(root, p.name) for p in dataset_folders(root)]
