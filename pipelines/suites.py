"""Configs side by side: ``bopbench bench --configs a,b,...`` and named suites (``--suite ablations``,
``--suite deviations``).

A suite is a list of presets. ``ablations`` is the tables' reference ``abl-ref`` (``freezev2`` with one
hypothesis per mask) and the ablations of the paper's Tables 4–5 (``pipelines/presets/abl-*.toml``; each
``extends = "abl-ref"`` and changes only the fields its row of the paper names). ``deviations`` is the base
config (``freezev2``, or ``--config``) and, one at a time, the base with one of its deviations from the
paper reverted to ``freezev2-paper``'s values (``paper_recipe.DEVIATIONS``; named ``revert-<name>``, with
``@<base>`` on another base), then all of them reverted (``revert-all``); a deviation the base does not
have is left out. On a base config other than ``freezev2`` (``--config
freezev2-fast``, what ``bench`` uses on the synthetic dataset) every preset's changes to
``freezev2`` are applied to that base instead, and the config is named ``<preset>@<base>``
(``abl-k1@freezev2-fast``), so that an ablation costs what the base costs and differs from it
exactly as in the paper.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from bopbench.core.errors import ConfigError
from bopbench.pipelines.config import (DEFAULT_PRESET, apply_overrides, build_config, config_flat, list_presets,
                                       load_preset)
from bopbench.stages.config import MethodConfig

SUITES: dict[str, tuple[str, ...]] = {
    "ablations": ("abl-ref",
                  # Table 4: RANSAC score, final-score weights, top-k matching
                  "abl-ransac-inliers-a0b0g1", "abl-ransac-inliers-a1b1g1", "abl-score-a1b0g0", "abl-score-a0b1g0",
                  "abl-score-a1b1g0", "abl-score-a0b0g1", "abl-k1",
                  # Table 5: candidate masks per target
                  "abl-m-n", "abl-m-n2"),
}
"""Named suites of ``bench --suite``: the presets they run, the reference config first."""

DEVIATION_SUITE = "deviations"
REVERT = "revert-"
"""Config names of the deviations suite: ``revert-<deviation>`` (``revert-all``), ``@<base>`` on another base."""
BASE_TOKEN = "@base"

BASE_SEPARATOR = "@"


def preset_changes(preset: str | Path, reference: str = DEFAULT_PRESET) -> dict[str, object]:
    """The config fields (dotted keys) where ``preset`` differs from ``reference``, with its values.

    ``preset_changes("abl-k1") == {"matching.k": 1}``; the name is not a change.
    """
    ref, cfg = config_flat(load_preset(reference)), config_flat(load_preset(preset))
    return {k: v for k, v in cfg.items() if k != "name" and ref.get(k) != v}


def suite_presets(configs: str | None, suite: str | None) -> list[str]:
    """The presets of ``--configs a,b`` or ``--suite NAME`` (one or the other); [] when neither."""
    if configs and suite:
        raise ConfigError("--configs and --suite: give one or the other")
    if suite:
        if suite == DEVIATION_SUITE:
            from bopbench.pipelines.paper_recipe import DEVIATIONS

            return [BASE_TOKEN] + [REVERT + d for d in DEVIATIONS] + [REVERT + "all"]
        if suite not in SUITES:
            known = ", ".join(sorted([*SUITES, DEVIATION_SUITE]))
            raise ConfigError(f"--suite {suite!r}: unknown; known suites: {known}")
        return list(SUITES[suite])
    if not configs:
        return []
    names = [c.strip() for c in configs.split(",") if c.strip()]
    if not names:
        raise ConfigError(f"--configs {configs!r}: no config named; e.g. --configs freezev2,abl-k1 "
                          f"(presets: {', '.join(list_presets())})")
    if len(set(names)) != len(names):
        raise ConfigError(f"--configs {configs!r}: a config is listed twice")
    return names


def suite_configs(presets: list[str], base: str | None, overrides: list[str] | None,
                  task: str | None) -> list[MethodConfig]:
    """One config per preset: the preset itself (base None or ``freezev2``), else the base with the
    preset's changes to ``freezev2`` (named ``<preset>@<base>``); then ``--set`` and ``--task``."""
    if presets and presets[0] == BASE_TOKEN:
        return _named_once(deviation_configs(presets[1:], base or DEFAULT_PRESET, overrides, task))
    out = []
    for preset in presets:
        if base is None or base == DEFAULT_PRESET:
            cfg = build_config(preset, overrides, task)
        else:
            cfg = apply_overrides(load_preset(base), preset_changes(preset))
            cfg = apply_overrides(cfg, overrides)
            if task is not None:
                cfg = apply_overrides(cfg, {"task": task})
            cfg = dataclasses.replace(cfg, name=f"{Path(str(preset)).stem}{BASE_SEPARATOR}{Path(str(base)).stem}")
        out.append(cfg)
    return _named_once(out)


def _named_once(out: list[MethodConfig]) -> list[MethodConfig]:
    """``out``, unless two configs have the same name (ConfigError)."""
    names = [c.name for c in out]
    if len(set(names)) != len(names):
        raise ConfigError(f"configs {', '.join(names)}: two have the same name; give each preset a distinct 'name'")
    return out


def reverted_fields(base: MethodConfig, deviation: str) -> dict[str, object]:
    """The fields of ``deviation`` (``paper_recipe.DEVIATIONS``; ``"all"``: every one) where ``base`` differs from
    ``freezev2-paper``, with the paper preset's values: what reverting it changes ({} when ``base`` has not got it)."""
    from bopbench.pipelines.paper_recipe import DEVIATIONS, PAPER_PRESET

    if deviation != "all" and deviation not in DEVIATIONS:
        raise ConfigError(f"deviation {deviation!r}: unknown; known: {', '.join(DEVIATIONS)}, all")
    keys = [k for d in (DEVIATIONS if deviation == "all" else (deviation,)) for k in DEVIATIONS[d]]
    paper, have = config_flat(load_preset(PAPER_PRESET)), config_flat(base)
    return {k: paper[k] for k in keys if have[k] != paper[k]}


def deviation_configs(tokens: list[str], base: str, overrides: list[str] | None,
                      task: str | None) -> list[MethodConfig]:
    """The deviations suite on ``base``: the base itself, then per ``revert-<name>`` token the base with that
    deviation reverted (left out when the base has not got it), each with ``--set`` and ``--task`` last."""
    ref = load_preset(base)
    stem = Path(str(base)).stem
    suffix = "" if base == DEFAULT_PRESET else f"{BASE_SEPARATOR}{stem}"

    def finish(cfg: MethodConfig, name: str) -> MethodConfig:
        cfg = apply_overrides(cfg, overrides)
        cfg = apply_overrides(cfg, {"task": task}) if task is not None else cfg
        return dataclasses.replace(cfg, name=name)

    out = [finish(ref, stem)]
    for token in tokens:
        changes = reverted_fields(ref, token.removeprefix(REVERT))
        if changes:
            out.append(finish(apply_overrides(ref, changes), token + suffix))
    return out
