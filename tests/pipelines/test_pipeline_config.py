"""Run configuration: presets, typed overrides, errors that list the valid keys."""
from __future__ import annotations

import dataclasses

import pytest

from bopbench.core.errors import ConfigError
from bopbench.pipelines.config import (build_config, config_flat, list_presets, load_preset, parse_overrides,
                                       valid_keys)
from bopbench.stages.config import MethodConfig


class TestPresets:
    def test_freezev2_has_the_papers_hyper_parameters(self):
        c = load_preset("freezev2")
        assert isinstance(c, MethodConfig)
        assert (c.matching.k, c.matching.ransac_iterations, c.query.n_points, c.target.n_dense_points) == (10, 10000, 5000, 3000)
        assert (c.backends.visual, c.backends.geometric) == ("xfeat", "fpfh")
        assert c.ingestion.extra_masks == 1 and c.target.mode == "sparse"

    def test_every_preset_loads_and_names_itself(self):
        names = list_presets()
        assert {"freezev2", "freezev2-dinov2-gedi", "abl-k1", "abl-m-n", "abl-m-n2", "abl-target-dense",
                "abl-ransac-inliers-a0b0g1"} <= set(names)
        for n in names:
            assert load_preset(n).name == n
            assert "_" not in n  # BOP method names may not contain '_'

    def test_ablations_differ_from_base_only_where_they_say(self):
        def diff(p, base="abl-ref"):
            ref = config_flat(load_preset(base))
            return {k for k, v in config_flat(load_preset(p)).items() if ref[k] != v}

        assert diff("abl-ref", "freezev2") == {"name", "matching.n_hypotheses"}  # one hypothesis per mask
        assert diff("abl-k1") == {"name", "matching.k"}
        assert diff("abl-m-n2") == {"name", "ingestion.extra_masks"}
        assert diff("abl-target-dense", "freezev2") == {"name", "target.mode"}
        # Table 4 row 1 names the RANSAC inlier score and a=0, b=0, g=1 (the fine score's kind has no effect then)
        assert diff("abl-ransac-inliers-a0b0g1") == {"name", "matching.score", "refinement.alpha", "refinement.beta"}
        assert diff("freezev2-dinov2-gedi", "freezev2-paper") == {"name"}  # the former name of freezev2-paper

    def test_config_is_frozen(self):
        c = load_preset("freezev2")
        with pytest.raises(dataclasses.FrozenInstanceError):
            c.matching.k = 3  # type: ignore[misc]
        with pytest.raises(dataclasses.FrozenInstanceError):
            c.matching = None  # type: ignore[misc]

    def test_unknown_preset_lists_shipped(self):
        with pytest.raises(ConfigError, match="freezev2-dinov2-gedi"):
            load_preset("nope")

    def test_preset_file_with_extends_and_bad_key(self, tmp_path):
        p = tmp_path / "mine.toml"
        p.write_text('extends = "abl-k1"\n[refinement]\nalpha = 0.5\n')
        c = load_preset(p)
        assert (c.name, c.matching.k, c.refinement.alpha) == ("mine", 1, 0.5)
        p.write_text('[matching]\nkk = 1\n')
        with pytest.raises(ConfigError, match=r"unknown config key 'matching.kk'.*matching\.k,"):
            load_preset(p)
        p.write_text('[matching\n')
        with pytest.raises(ConfigError, match="invalid TOML"):
            load_preset(p)


class TestOverrides:
    def test_typed_parse(self):
        c = build_config("freezev2", ["matching.k=1", "refinement.alpha=0", "query.geo_scales=0.2,0.5",
                                      "target.mode=dense", "seed=3"])
        assert c.matching.k == 1 and isinstance(c.matching.k, int)
        assert c.refinement.alpha == 0.0 and isinstance(c.refinement.alpha, float)
        assert c.query.geo_scales == (0.2, 0.5)
        assert c.target.mode == "dense" and c.seed == 3

    def test_task_override(self):
        assert build_config(task="detection").task == "detection"

    @pytest.mark.parametrize("item,match", [
        ("matching.kk=1", "unknown config key 'matching.kk'"),
        ("nosection.k=1", "unknown config key 'nosection.k'"),
        ("matching=1", "unknown config key 'matching'"),
        ("matching.k=1.5", r"\[matching.k\]: cannot use '1.5' as int"),
        ("refinement.alpha=abc", "as float"),
        ("target.mode=sparsest", "not one of sparse, dense"),
        ("matching.k", "expected key=value"),
    ])
    def test_errors(self, item, match):
        with pytest.raises(ConfigError, match=match):
            build_config("freezev2", [item])

    def test_unknown_key_lists_all_valid(self):
        with pytest.raises(ConfigError) as e:
            build_config("freezev2", ["x.y=1"])
        for k in valid_keys():
            assert k in str(e.value)

    def test_parse_overrides(self):
        assert parse_overrides(["a.b=1", "c=x=y"]) == {"a.b": "1", "c": "x=y"}
