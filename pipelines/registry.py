"""The stage registry the pipeline runs: :data:`REGISTRY`, the FreeZeV2 declarations of
:mod:`bopbench.stages.pose_estimation`, from which the DAG, the cache keys, the tracking and the report
derive theirs.

A stage is one :class:`StageSpec` (:mod:`bopbench.stages.stage_registry`): its function, named inputs,
typed result, the config fields its key hashes, its modules, unit and colour. One generic node runner
(:func:`bopbench.pipelines.nodes.run_node`) turns every declaration into nodes. A test may build another
registry (:meth:`Registry.with_stage`, :meth:`Registry.replacing`) and pass it to
:class:`~bopbench.pipelines.run.RunOptions`.
"""
from __future__ import annotations

from bopbench.core.stage_names import STAGE_NAMES
from bopbench.stages.pose_estimation import REGISTRY, backend_fields  # noqa: F401  (the pipeline's names)
from bopbench.stages.stage_registry import ONLINE_INPUTS, Registry, StageSpec  # noqa: F401

if REGISTRY.stage_names() != STAGE_NAMES:  # one order, one set of names
    raise AssertionError("stages.pose_estimation.REGISTRY and core.stage_names.STAGE_NAMES disagree")
