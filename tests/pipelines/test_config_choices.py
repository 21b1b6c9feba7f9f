"""Config choice fields are typed ``Literal[...]`` in stages/config.py; the valid choices of
an override or preset value are those types' arguments (one place), for every such field."""
from __future__ import annotations

import dataclasses
import typing

import pytest

from bopbench.core.errors import ConfigError
from bopbench.pipelines.config import apply_overrides, build_config, valid_keys
from bopbench.stages import config as stage_config
from bopbench.stages.config import MethodConfig


def _choice_fields() -> dict[str, tuple]:
    """Dotted key → choices, from the Literal annotations."""
    out = {}
    top = typing.get_type_hints(MethodConfig, vars(stage_config))
    for name, tp in top.items():
        if dataclasses.is_dataclass(tp):
            for f, ftp in typing.get_type_hints(tp, vars(stage_config)).items():
                if typing.get_origin(ftp) is typing.Literal:
                    out[f"{name}.{f}"] = typing.get_args(ftp)
        elif typing.get_origin(tp) is typing.Literal:
            out[name] = typing.get_args(tp)
    return out


def test_choice_fields_are_literals():
    got = _choice_fields()
    assert got["query.geo_source"] == ("views", "model")  # missed by the old hand-written table
    assert got["task"] == ("localization", "detection") and got["target.vis_rotations"] == (1, 2, 4)
    assert got["query.photometric"] == got["target.photometric"] == ("none", "standardize", "equalize")
    assert set(got) <= set(valid_keys())
    assert set(got) == _literal_fields_in_source()  # every choice field, found a second way


def _literal_fields_in_source() -> set[str]:
    """Dotted keys of the fields whose annotation in stages/config.py's source is ``Literal[...]``
    or a name assigned a ``Literal[...]`` there (read from the syntax tree, not from the types)."""
    import ast
    from pathlib import Path

    tree = ast.parse(Path(stage_config.__file__).read_text(encoding="utf-8"))
    is_lit = lambda node: isinstance(node, ast.Subscript) and getattr(node.value, "id", "") == "Literal"  # noqa: E731
    aliases = {t.id for n in tree.body if isinstance(n, ast.Assign) and is_lit(n.value) for t in n.targets}
    fields = {c.name: [(a.target.id, a.annotation) for a in c.body if isinstance(a, ast.AnnAssign)]
              for c in tree.body if isinstance(c, ast.ClassDef)}
    choice = lambda ann: is_lit(ann) or getattr(ann, "id", None) in aliases  # noqa: E731
    out = set()
    for name, ann in fields["MethodConfig"]:
        section = getattr(ann, "id", None)
        if section in fields:
            out |= {f"{name}.{f}" for f, a in fields[section] if choice(a)}
        elif choice(ann):
            out.add(name)
    return out


@pytest.mark.parametrize("key", sorted(_choice_fields()))
def test_every_choice_is_accepted_and_others_refused(key):
    choices = _choice_fields()[key]
    cfg = build_config()
    for c in choices:  # as an override string, as --set gives it
        got = apply_overrides(cfg, [f"{key}={c}"])
        sec, _, field = key.rpartition(".")
        assert (getattr(getattr(got, sec), field) if sec else getattr(got, field)) == c
    with pytest.raises(ConfigError, match=rf"\[{key}\]: .* is not one of {', '.join(map(str, choices))}"):
        apply_overrides(cfg, [f"{key}=bogus" if isinstance(choices[0], str) else f"{key}=3"])
