"""The generated pages of the documentation site: the CLI reference (from the argparse parsers) and the
configuration reference (from the config dataclasses, their source comments, and the shipped presets).

The site's build (``docs/_hooks/generated.py``, a MkDocs hook) writes these pages on every build, so
they cannot go stale; ``tests/pipelines/test_docs_reference.py`` checks them against ``--help``.
"""
from __future__ import annotations

import argparse
import ast
import contextlib
import dataclasses
import inspect
import os
import typing

_ENV_DEFAULTS = ("BOP_ROOT", "BOP_PATH", "MLFLOW_TRACKING_URI")
"""Variables some defaults are read from when the parser is built: left out, so the page shows the
defaults a user without them gets."""


@contextlib.contextmanager
def _clean_env():
    saved = {k: os.environ.pop(k) for k in _ENV_DEFAULTS if k in os.environ}
    try:
        yield
    finally:
        os.environ.update(saved)


def _cell(text: object) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _option_rows(p: argparse.ArgumentParser) -> list[str]:
    rows = ["| option | default | description |", "|---|---|---|"]
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            continue
        names = ", ".join(f"`{s}`" for s in a.option_strings) or f"`{a.metavar or a.dest}`"
        if a.choices and not isinstance(a, argparse._SubParsersAction):
            names += " {" + ", ".join(str(c) for c in a.choices) + "}"
        default = a.default
        shown = "" if default in (None, False, argparse.SUPPRESS, []) or a.nargs == 0 else f"`{default}`"
        rows.append(f"| {names} | {_cell(shown)} | {_cell((a.help or '') % vars(a) if a.help else '')} |")
    return rows


def cli_reference(parser: argparse.ArgumentParser | None = None) -> str:
    """Markdown: the top-level usage, then per sub-command its description, usage and every option."""
    from bopbench.pipelines.cli import build_parser

    with _clean_env():
        ap = parser or build_parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    lines = ["# Command line reference", "",
             "Generated from the `bopbench` argument parsers when the site is built; "
             "`bopbench COMMAND --help` prints the same.", "",
             "```text", ap.format_usage().strip(), "```", "", ap.description or "", "", *_option_rows(ap), ""]
    helps = {a.dest: a.help for a in sub._choices_actions}
    for name, p in sub.choices.items():
        summary = helps.get(name) or ""
        lines += [f"## bopbench {name}", "", summary[:1].upper() + summary[1:] + ".", "", p.description or "", "",
                  "```text", p.format_usage().strip(), "```", "", *_option_rows(p), ""]
    return "\n".join(lines)


def field_comments(cls: type) -> dict[str, str]:
    """``{field: comment}`` from the source of a dataclass: the comment on the field's line, after the
    comment lines just above it."""
    src_lines, _ = inspect.getsourcelines(cls)
    tree = ast.parse("".join(src_lines))  # a module-level class: its source parses as it is
    out = {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    for node in body:
        if not isinstance(node, ast.AnnAssign) or not isinstance(node.target, ast.Name):
            continue
        i = node.lineno - 1
        above = []
        j = i - 1
        while j >= 0 and src_lines[j].strip().startswith("#"):
            above.insert(0, src_lines[j].strip().lstrip("#").strip())
            j -= 1
        inline = src_lines[i].split("  # ", 1)[1].strip() if "  # " in src_lines[i] else ""
        out[node.target.id] = " ".join(t for t in (*above, inline) if t)
    return out


def _type_name(tp: object) -> str:
    if typing.get_origin(tp) is typing.Literal:
        return " \\| ".join(repr(v) for v in typing.get_args(tp))
    return getattr(tp, "__name__", str(tp))


def _section_rows(name: str, cls: type) -> list[str]:
    hints = typing.get_type_hints(cls)
    notes = field_comments(cls)
    default = cls()
    rows = [f"### `[{name}]`", "", (cls.__doc__ or "").strip(), "", "| key | type | default | meaning |",
            "|---|---|---|---|"]
    for f in dataclasses.fields(cls):
        rows.append(f"| `{name}.{f.name}` | {_cell(_type_name(hints[f.name]))} | `{getattr(default, f.name)!r}` | "
                    f"{_cell(notes.get(f.name, ''))} |")
    return rows + [""]


def _preset_rows() -> list[str]:
    from bopbench.pipelines.config import DEFAULT_PRESET, PRESET_DIR, build_config, config_flat, list_presets

    base = config_flat(build_config(DEFAULT_PRESET))
    rows = ["| preset | what it is | fields that differ from `freezev2` |", "|---|---|---|"]
    for name in list_presets():
        text = (PRESET_DIR / f"{name}.toml").read_text(encoding="utf-8").splitlines()
        head = next((i for i, ln in enumerate(text) if not ln.startswith("#")), len(text))
        about = " ".join(ln.lstrip("# ").strip() for ln in text[:head])  # the leading comment block
        flat = config_flat(build_config(name))
        diff = ", ".join(f"`{k}={flat[k]!r}`" for k in sorted(flat) if k != "name" and flat[k] != base.get(k))
        rows.append(f"| `{name}` | {_cell(about)} | {_cell(diff or '—')} |")
    return rows


def configuration_reference() -> str:
    """Markdown: how a config is chosen, every section and field with its type, default and meaning,
    and the shipped presets with what each changes."""
    from bopbench.stages.config import MethodConfig

    top = [f for f in dataclasses.fields(MethodConfig) if f.default_factory is dataclasses.MISSING]
    sections = [f for f in dataclasses.fields(MethodConfig) if f.default_factory is not dataclasses.MISSING]
    lines = ["# Configuration and presets", "",
             "Generated from the config dataclasses (`stages/config.py`) and the shipped presets "
             "(`pipelines/presets/*.toml`) when the site is built.", "",
             "A run's method config is a preset (`--config NAME`; `bopbench presets` lists them) or a TOML file "
             "of your own (`extends = \"freezev2\"`, then the tables to change), with `--set section.key=value` "
             "overrides on top. An unknown key is an error listing the valid ones. Each stage reads only its "
             "own section, and only the fields it reads enter its cache key.", "",
             "## Presets", "", *_preset_rows(), "", "## Fields", "",
             "Top level: " + ", ".join(f"`{f.name}` (default `{f.default!r}`)" for f in top) + ".", ""]
    for f in sections:
        lines += _section_rows(f.name, f.default_factory)
    return "\n".join(lines)
