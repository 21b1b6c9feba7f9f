"""The pipeline's stages by name: their order, unit, timing metric and colour.

This is the part of the stage registry every layer may read (reports/ included, which must not
import pipelines/ or stages/). The pipelines side (``bopbench.pipelines.registry``) pairs each
:class:`StageName` with its node function, the config sections it reads and its modules; the
DAG keys, the tracked ``sec_per_image_<stage>`` metrics, the progress metrics and the report's
stage-time figure are all derived from these declarations, so adding a stage is one entry here
and one there.

Units: ``segmenter`` (one node per detection file), ``image`` (one entry / node per image and
ensemble), ``object`` (one node per object model, offline), ``candidate`` (one node per candidate
mask). Timing: ``per_image`` stages are tracked as ``sec_per_image_<name>`` and stacked in the
report's stage-time figure; ``per_object`` as ``sec_per_object_<name>`` (offline, shown apart);
``None``: not timed (the candidates entry, written by the driver).
"""
from __future__ import annotations

import dataclasses
from typing import Literal

Unit = Literal["segmenter", "image", "object", "candidate"]
Timing = Literal["per_image", "per_object"]


@dataclasses.dataclass(frozen=True)
class StageName:
    """One stage as the tracking and the reports see it.

    Attributes:
        name: the stage's name (= the name of what it produces; the prefix of its cache keys).
        unit: what one node of it computes (see the module doc).
        timing: how its seconds are tracked (``per_image``, ``per_object``) or None.
        color: its colour in the stage-time figure ("#rrggbb").
        online: whether it runs per target image (after the offline stages).
    """

    name: str
    unit: Unit
    timing: Timing | None
    color: str
    online: bool

    @property
    def metric(self) -> str | None:
        """The tracked seconds metric: ``sec_per_image_<name>`` / ``sec_per_object_<name>`` (None: not timed)."""
        return None if self.timing is None else f"sec_{self.timing}_{self.name}"


STAGE_NAMES: tuple[StageName, ...] = (
    StageName("ingestion", "segmenter", "per_image", "#8DA0CB", online=False),
    StageName("candidates", "image", None, "#CCCCCC", online=False),
    StageName("query_caching", "object", "per_object", "#B3B3B3", online=False),
    StageName("target_features", "candidate", "per_image", "#66C2A5", online=True),
    StageName("matching", "candidate", "per_image", "#FC8D62", online=True),
    StageName("refinement", "candidate", "per_image", "#E78AC3", online=True),
    StageName("nms", "image", "per_image", "#A6D854", online=True),
)
"""Every stage, in pipeline order (the default registry)."""


def per_image_stages(stages: tuple[StageName, ...] = STAGE_NAMES) -> tuple[StageName, ...]:
    """The stages timed in seconds per image, in order (the stacked bars of the stage-time figure)."""
    return tuple(s for s in stages if s.timing == "per_image")


def stage_name(name: str, stages: tuple[StageName, ...] = STAGE_NAMES) -> StageName:
    """The declaration of ``name`` (KeyError naming the known stages otherwise)."""
    for s in stages:
        if s.name == name:
            return s
    raise KeyError(f"unknown stage {name!r}; known: {', '.join(s.name for s in stages)}")
