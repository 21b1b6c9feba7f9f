"""The file layout of each BOP dataset as it ships (the one place that knows folder and file names).

Per dataset, as the official toolkit's ``bop_toolkit_lib/dataset_params.py`` defines it
(``get_split_params``, ``get_model_params``, ``get_camera_params``) and the BOP site's archives
unpack: the test split folder (``test`` or ``test_<sensor>``: T-LESS and HB ``test_primesense``),
the camera file (``camera.json``; T-LESS and HB ``camera_primesense.json``, YCB-V
``camera_uw.json``), the image modality and extensions (ITODD gray ``.tif`` + depth ``.tif``,
HANDAL ``.jpg``), the model folders (the method renders ``models/``, T-LESS ``models_cad/``;
evaluation uses ``models_eval/``; ``models_<variant>/`` on request, e.g. T-LESS
``models_reconst``), the test image size and the VSD delta (ITODD 5 mm, else 15 mm).

The multi-camera BOP-Industrial / HOT3D layouts (``hot3d``, ``ipd``, ``xyzibd``, ``itoddmv``)
are refused with a clear "not supported yet". Any other name (the embedded ``synth`` dataset, a
folder of one's own) gets the classic generic layout: ``test/``, ``camera.json``, ``rgb/``,
``models/``.
"""
from __future__ import annotations

from dataclasses import dataclass

from bopbench.core.errors import DataError

# VSD visibility tolerance (mm): the toolkit's eval_bop19_pose.py ``vsd_deltas``.
DEFAULT_VSD_DELTA_MM = 15.0
# Targets files of the two BOP tasks, at the dataset root.
TARGETS_FILES = {"localization": "test_targets_bop19.json", "detection": "test_targets_bop24.json"}
# Per-scene annotation files of the classic BOP format.
SCENE_CAMERA_FILE = "scene_camera.json"
SCENE_GT_FILE = "scene_gt.json"
SCENE_GT_INFO_FILE = "scene_gt_info.json"
# Per-scene COCO ground truth of the visible masks (BOP22 tasks 5/6): amodal boxes, modal boxes.
SCENE_GT_COCO_FILE = "scene_gt_coco.json"
SCENE_GT_COCO_MODAL_FILE = "scene_gt_coco_modal.json"
# Folder of the default detections, at BOP_ROOT and inside a dataset folder.
DETECTIONS_DIR = "detections"
# Image extensions tried, in order, after the layout's own when looking for an image file.
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
DEPTH_EXTS = (".png", ".tif", ".tiff")
# The models folder of the evaluation (the toolkit's ``model_type = "eval"``).
EVAL_MODELS_DIR = "models_eval"
BASE_MODELS_DIR = "models"

# Multi-camera layouts (per-sensor image folders and annotation files) that bopbench does not read yet.
MULTI_CAMERA = {
    "hot3d": "HOT3D (Aria / Quest3 streams, per-modality annotations)",
    "ipd": "IPD (BOP-Industrial: photoneo + cam1-3 per-sensor folders)",
    "xyzibd": "XYZ-IBD (BOP-Industrial: xyz / realsense / photoneo per-sensor folders)",
    "itoddmv": "ITODD-MV (BOP-Industrial: 3dlong + cam0-2 per-sensor folders)",
}


@dataclass(frozen=True)
class DatasetLayout:
    """Where one BOP dataset keeps its test data and models, relative to ``BOP_ROOT/<name>``.

    Attributes:
        name: dataset folder name (``tless``).
        test_split: test split folder (``test_primesense``).
        camera_file: dataset-level camera file (``camera_primesense.json``).
        modality: ``"rgb"`` or ``"gray"`` (ITODD): the image folder of a scene.
        image_ext / depth_ext: extensions of the image and depth files (``.png``, ``.jpg``, ``.tif``).
        models_dir: the model folder the method renders (``models``; T-LESS ``models_cad``).
        image_size: ``(width, height)`` px of the test images.
        vsd_delta_mm: VSD visibility tolerance (ITODD 5).
        test_gt_public: False where the BOP site ships the test split without GT (ITODD, HB).
        known: False for the generic layout of a name the toolkit does not list.
    """

    name: str
    test_split: str = "test"
    camera_file: str = "camera.json"
    modality: str = "rgb"
    image_ext: str = ".png"
    depth_ext: str = ".png"
    models_dir: str = BASE_MODELS_DIR
    image_size: tuple[int, int] = (640, 480)
    vsd_delta_mm: float = DEFAULT_VSD_DELTA_MM
    test_gt_public: bool = True
    known: bool = True

    # -- names ------------------------------------------------------------------------------
    @property
    def split_type(self) -> str:
        """The split part of result and detection file names: ``test`` for ``test_primesense``."""
        return split_type(self.test_split)

    def split_folder_camera(self, split: str) -> str:
        """Camera file of a split: ``camera_<sensor>.json`` for ``<type>_<sensor>``, else this layout's."""
        parts = split.split("_", 1)
        if split != self.test_split and len(parts) == 2:
            return f"camera_{parts[1]}.json"
        return self.camera_file

    def models_folder(self, variant: str | None = None) -> str:
        """Model folder the method renders: this layout's, or ``models_<variant>`` (``reconst``,
        ``cad``, ``eval``; ``"base"`` = ``models``), as the toolkit's ``get_model_params``."""
        if variant in (None, ""):
            return self.models_dir
        if variant == "base":
            return BASE_MODELS_DIR
        return f"{BASE_MODELS_DIR}_{variant}"

    @staticmethod
    def targets_file(task: str) -> str:
        """``test_targets_bop19.json`` (localization) or ``test_targets_bop24.json`` (detection)."""
        try:
            return TARGETS_FILES[task]
        except KeyError:
            raise DataError(f"task {task!r}: unknown; expected one of {', '.join(TARGETS_FILES)}") from None

    def detection_prefix(self, segmenter: str) -> str:
        """``<segmenter>_<dataset>-<split type>``: the start of a default-detections file name."""
        return f"{segmenter}_{self.name}-{self.split_type}"

    def detection_file_name(self, segmenter: str, run_id: str | None = None) -> str:
        """``<segmenter>_<dataset>-test[_<run_id>].json``, as the challenge names default detections."""
        return self.detection_prefix(segmenter) + (f"_{run_id}" if run_id else "") + ".json"


def split_type(split: str) -> str:
    """The split name used in result/detection file names: ``test_primesense`` -> ``test``."""
    return split.split("_")[0]


# The seven core BOP datasets and the single-camera BOP-H3 ones (toolkit dataset_params.py).
LAYOUTS: dict[str, DatasetLayout] = {lay.name: lay for lay in (
    DatasetLayout("lm"),
    DatasetLayout("lmo"),
    DatasetLayout("tless", test_split="test_primesense", camera_file="camera_primesense.json",
                  models_dir="models_cad", image_size=(720, 540)),
    DatasetLayout("tudl"),
    DatasetLayout("icbin"),
    DatasetLayout("itodd", modality="gray", image_ext=".tif", depth_ext=".tif", image_size=(1280, 960),
                  vsd_delta_mm=5.0, test_gt_public=False),
    DatasetLayout("hb", test_split="test_primesense", camera_file="camera_primesense.json",
                  test_gt_public=False),
    DatasetLayout("ycbv", camera_file="camera_uw.json"),
    DatasetLayout("hopev2", image_size=(1920, 1080)),
    DatasetLayout("handal", image_ext=".jpg", image_size=(1920, 1440)),
)}
# The seven core datasets of the BOP challenge (the leaderboard's columns; ``bench --datasets core``).
CORE_DATASETS = ("lmo", "tless", "tudl", "icbin", "itodd", "hb", "ycbv")
# Names of the datasets ``bopbench synth --like`` can imitate (every known layout but LM: LM-O covers it).
LIKE_NAMES = tuple(n for n in LAYOUTS if n != "lm")


def check_supported(name: str) -> None:
    """DataError for the multi-camera layouts (naming the dataset and why)."""
    if name in MULTI_CAMERA:
        raise DataError(f"dataset {name!r}: not supported yet — {MULTI_CAMERA[name]} is a multi-camera layout; "
                        f"bopbench reads the classic single-camera BOP layout (supported: {', '.join(LAYOUTS)})")


def vsd_delta_mm(name: str) -> float:
    """VSD visibility tolerance (mm) of dataset ``name``: 15, ITODD 5 (the toolkit's ``vsd_deltas``)."""
    lay = LAYOUTS.get(name)
    return lay.vsd_delta_mm if lay is not None else DEFAULT_VSD_DELTA_MM


def layout_for(name: str) -> DatasetLayout:
    """The layout of dataset ``name`` (the generic classic layout for a name the toolkit does not list)."""
    check_supported(name)
    return LAYOUTS.get(name) or DatasetLayout(name, known=False)
