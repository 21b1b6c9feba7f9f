"""A stage is one declaration: :class:`StageSpec` (its function, named inputs, typed result, the config
fields its key hashes, its modules, unit and colour), collected in order in a :class:`Registry`.

Two executors run the same declarations:

- the DAG (``bopbench.pipelines.nodes.run_node``): one cached node per (stage, unit); the node's named
  inputs are loaded from the cache (upstream results, by key) or from the dataset;
- in memory (:func:`run_candidate`, :func:`run_image`): one process, the values passed in a dict
  (``bopbench.stages.pose_estimation.image_poses``: tests and benchmarks).

Both call :func:`call_stage`, which holds the one rule of skipping: an error that
:func:`is_candidate_error` accepts, raised by a stage declared ``skips=True``, skips that candidate (its
downstream stages skip too) instead of failing its image.

Named inputs (``StageSpec.needs``; a callable ``cfg -> names`` where the configuration decides):
``cfg`` (the MethodConfig), ``candidate`` (the Candidate), ``candidates`` (the image's ImageCandidates),
``image_rgb`` / ``depth_mm`` / ``K`` (the image), ``query`` (the candidate's object's QueryFeatures), ``obj`` (its
ObjectInfo), ``mesh`` / ``mesh_key`` (its model and a content key of it), ``visual`` / ``geometric`` (the
backends), ``seed`` (the candidate's RANSAC seed), ``segmenter`` / ``segmenter_detections`` / ``targets`` (ingestion),
or the name of an earlier stage: its result (for an image stage and a per-candidate upstream stage:
the list of its results in the candidates entry's order, None for a skipped candidate).

Key inputs (``StageSpec.inputs``, online stages, in the order they enter the key): ``image`` (the
image's rgb/depth/camera digest), ``candidate`` (the candidate mask's content digest), ``query`` (its
object's query key), ``candidates`` (the image's candidates entry: image stages), or the name of an
earlier online stage (its key; for an image stage, the keys of every candidate's node of that stage).
"""
from __future__ import annotations

import dataclasses
import time
from typing import Callable

from bopbench.core.errors import BackendError, DataError
from bopbench.core.stage_names import StageName

ONLINE_INPUTS = ("image", "candidate", "query", "candidates")


def is_candidate_error(exc: BaseException) -> bool:
    """Errors that skip one candidate (bad/empty mask, no valid depth) instead of failing its image."""
    return isinstance(exc, (DataError, ValueError)) and not isinstance(exc, BackendError)


def error_reason(exc: BaseException) -> str:
    """``<Type>: <first line of the message>`` (at most 500 characters)."""
    msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {msg}"[:500]


@dataclasses.dataclass(frozen=True)
class LazyType:
    """A stage's result type named by module and class, imported on first use (reading a registry imports
    no stage module)."""

    module: str
    name: str

    def type(self) -> type:
        import importlib

        return getattr(importlib.import_module(self.module), self.name)

    def from_arrays(self, d: dict):
        return self.type().from_arrays(d)


@dataclasses.dataclass(frozen=True)
class StageSpec:
    """One stage of the pipeline, declared once.

    Attributes:
        info: name, unit, timing metric and colour (:mod:`bopbench.core.stage_names`).
        fn: the pure stage function, called with its named inputs as keywords (None: a value the
            driver computes itself).
        needs: the named inputs of ``fn`` (see the module doc), or ``cfg -> names``.
        result: the result type: ``result.from_arrays(d)`` decodes a stored value, ``value.to_arrays()``
            encodes one; a value's ``node_meta()`` (if it has one) is recorded in its node's metadata.
        config: ``cfg -> dict`` of the config fields the stage reads (hashed into its keys).
        modules: the modules whose source (and bopbench imports) versions the stage's code.
        version: the pipeline's own version of the node's value layout (bump to invalidate).
        inputs: online stages: what the key hashes, in order (see the module doc).
        deps: online stages: the upstream stages whose nodes this one waits for.
        seeded: whether the run seed enters the key (the stage draws random numbers).
        skips: whether a candidate error raised by ``fn`` skips the candidate (else it fails the image).
    """

    info: StageName
    fn: Callable | None
    needs: tuple[str, ...] | Callable[[object], tuple[str, ...]]
    result: type | None
    config: Callable[[object], dict]
    modules: tuple[str, ...]
    version: str = "1"
    inputs: tuple[str, ...] = ()
    deps: tuple[str, ...] = ()
    seeded: bool = False
    skips: bool = False

    @property
    def name(self) -> str:
        return self.info.name

    def needs_for(self, cfg) -> tuple[str, ...]:
        """The named inputs ``fn`` takes under ``cfg``."""
        return tuple(self.needs(cfg)) if callable(self.needs) else tuple(self.needs)


@dataclasses.dataclass(frozen=True)
class Registry:
    """The stages of a pipeline, in order."""

    stages: tuple[StageSpec, ...]

    def __post_init__(self):
        names = [s.name for s in self.stages]
        if len(set(names)) != len(names):
            raise ValueError(f"stage registry: a stage is declared twice: {names}")
        for i, s in enumerate(self.stages):
            before = set(names[:i])
            for x in (*s.inputs, *s.deps):
                if x not in ONLINE_INPUTS and x not in before:
                    raise ValueError(f"stage {s.name!r}: input {x!r} is neither one of {ONLINE_INPUTS} nor an "
                                     f"earlier stage ({', '.join(names[:i]) or 'none'})")
            if s.fn is not None and s.result is None:
                raise ValueError(f"stage {s.name!r}: a stage with a function declares its result type")

    def spec(self, name: str) -> StageSpec:
        for s in self.stages:
            if s.name == name:
                return s
        raise KeyError(f"unknown stage {name!r}; known: {', '.join(self.names())}")

    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.stages)

    def stage_names(self) -> tuple[StageName, ...]:
        """The declarations reports/ read (order, metric, colour)."""
        return tuple(s.info for s in self.stages)

    def online(self) -> tuple[StageSpec, ...]:
        return tuple(s for s in self.stages if s.info.online)

    def per_candidate(self) -> tuple[StageSpec, ...]:
        """Online stages with one node per candidate mask, in order."""
        return tuple(s for s in self.online() if s.info.unit == "candidate")

    def per_image(self) -> tuple[StageSpec, ...]:
        """Online stages with one node per image (and ensemble), in order."""
        return tuple(s for s in self.online() if s.info.unit == "image")

    def final(self) -> str:
        """The stage whose value is an image's final poses (the last per-image stage)."""
        return self.per_image()[-1].name

    def with_stage(self, spec: StageSpec, after: str | None = None) -> "Registry":
        """A registry with ``spec`` added after stage ``after`` (default: at the end)."""
        stages = list(self.stages)
        at = len(stages) if after is None else self.names().index(after) + 1
        return Registry(tuple(stages[:at] + [spec] + stages[at:]))

    def replacing(self, name: str, **changes) -> "Registry":
        """A registry whose stage ``name`` has ``changes`` (``fn=``, ``needs=``, ``result=``...): stand-ins."""
        self.spec(name)  # KeyError naming the known stages
        return Registry(tuple(dataclasses.replace(s, **changes) if s.name == name else s for s in self.stages))


@dataclasses.dataclass(frozen=True)
class Skipped:
    """A candidate skipped by a stage (or upstream of it): ``reason`` says why."""

    reason: str


def call_stage(spec: StageSpec, get: Callable[[str], object], cfg) -> object:
    """``spec.fn`` called with its named inputs (``get(name)``); a :class:`Skipped` where the declaration
    lets a candidate error skip the candidate. Any other error propagates."""
    kwargs = {n: get(n) for n in spec.needs_for(cfg)}
    try:
        return spec.fn(**kwargs)
    except Exception as exc:
        if not (spec.skips and is_candidate_error(exc)):
            raise
        return Skipped(error_reason(exc))


def node_meta(value) -> dict:
    """The diagnostics a result records in its node's metadata (``value.node_meta()``; none by default)."""
    meta = getattr(value, "node_meta", None)
    return dict(meta()) if callable(meta) else {}


def run_candidate(registry: Registry, values: dict, cfg) -> tuple[dict, dict, str]:
    """The per-candidate stages of ``registry`` in one process, on the named inputs ``values``.

    Returns ``(results by stage, seconds by stage, skip reason)``: a stage that skips ends the
    chain (the stages after it do not run, as their nodes skip in the DAG; reason "" otherwise).
    """
    results, seconds = {}, {}
    for spec in registry.per_candidate():
        t0 = time.perf_counter()
        value = call_stage(spec, lambda n: _lookup(n, results, values), cfg)
        seconds[spec.name] = time.perf_counter() - t0
        if isinstance(value, Skipped):
            return results, seconds, value.reason
        results[spec.name] = value
    return results, seconds, ""


def run_image(registry: Registry, values: dict, per_candidate: dict[str, list], cfg) -> tuple[dict, dict]:
    """The per-image stages of ``registry`` in one process: ``values`` (``candidates``, ``cfg``, ...) and
    ``per_candidate`` (stage → its results in the candidates' order, None where skipped).
    Returns ``(results by stage, seconds by stage)``."""
    results, seconds = {}, {}
    for spec in registry.per_image():
        t0 = time.perf_counter()
        results[spec.name] = call_stage(spec, lambda n: _lookup(n, results, per_candidate, values), cfg)
        seconds[spec.name] = time.perf_counter() - t0
    return results, seconds


def _lookup(name: str, *tables: dict):
    """The named input ``name`` from the first of ``tables`` that has it (KeyError naming it otherwise)."""
    for t in tables:
        if name in t:
            return t[name]
    raise KeyError(f"no value for the named input {name!r}")
