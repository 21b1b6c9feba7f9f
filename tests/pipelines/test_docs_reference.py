"""The documentation site: its generated references agree with the code (every option of every command's
--help, every config key and preset), its link checker finds broken internal links, and the site builds
strictly."""
from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from bopbench.pipelines.cli import build_parser
from bopbench.pipelines.config import list_presets, valid_keys
from bopbench.pipelines.docs_reference import cli_reference, configuration_reference, field_comments

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "docs" / "_hooks"))

from linkcheck import broken_links  # noqa: E402

OPTION = re.compile(r"(?<![\w-])(--?[a-zA-Z][\w-]*)")
COMMANDS = sorted(next(a for a in build_parser()._actions if hasattr(a, "choices") and a.dest == "command").choices)


def _help_options(*argv: str) -> set[str]:
    exe = Path(sys.executable).parent / "bopbench"
    out = subprocess.run([str(exe), *argv, "--help"], capture_output=True, text=True, check=True).stdout
    options = out[out.find("\noptions:"):]
    # the definition column of each option line: "  -v, --verbose  say more..." / "  --out OUT"
    heads = [m.group(1) for m in re.finditer(r"^ {2}(-\S+(?:,? -?-?\S+)*?)(?: {2,}|$)", options, re.M)]
    return {tok for h in heads for tok in OPTION.findall(h)}


@pytest.mark.parametrize("command", [None, *COMMANDS])
def test_every_help_option_is_in_the_cli_reference(command):
    ref = cli_reference()
    section = ref if command is None else ref.split(f"## bopbench {command}\n", 1)[1].split("\n## bopbench ", 1)[0]
    options = _help_options(*([command] if command else []))
    assert options, f"no option parsed from bopbench {command} --help"
    missing = sorted(o for o in options if f"`{o}`" not in section)
    assert not missing, f"bopbench {command or ''} --help options missing from the CLI reference: {missing}"


def test_cli_reference_holds_every_command():
    ref = cli_reference()
    assert {"bench", "doctor", "eval", "run", "presets"} <= set(COMMANDS)
    assert [c for c in COMMANDS if f"## bopbench {c}\n" not in ref] == []


def test_configuration_reference_holds_every_key_and_preset():
    ref = configuration_reference()
    assert [k for k in valid_keys() if "." in k and f"`{k}`" not in ref] == []
    assert [p for p in list_presets() if f"| `{p}` |" not in ref] == []
    assert "| `backends.device` | str | `'cpu'` |" in ref  # key, type, default


def test_field_comments_read_the_line_and_the_lines_above():
    from bopbench.stages.config import MatchingConfig, NMSConfig

    assert field_comments(NMSConfig)["dist_rel"] == "suppress if translations closer than this x diameter"
    assert field_comments(MatchingConfig)["ransac_min_valid"].startswith("top-up: while fewer than ransac_min_valid")


def test_link_checker_finds_broken_files_and_anchors(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "index.html").write_text('<a href="sub/page.html#here">ok</a> <a href="missing.html">x</a> '
                                         '<a href="sub/page.html#nowhere">y</a> <a href="/sub/">root</a> '
                                         '<img src="img/gone.png"> <a href="https://example.org/x">ext</a> '
                                         '<a href="#top">self</a><h1 id="top">t</h1>')
    (tmp_path / "sub" / "page.html").write_text('<h2 id="here">h</h2><a href="../index.html">back</a>')
    (tmp_path / "sub" / "index.html").write_text("<p>folder page</p>")
    bad = sorted((page, link) for page, link, _ in broken_links(tmp_path))
    assert bad == [("index.html", "img/gone.png"), ("index.html", "missing.html"),
                   ("index.html", "sub/page.html#nowhere")]


@pytest.mark.skipif(importlib.util.find_spec("mkdocs") is None, reason="mkdocs is not installed (the docs extra)")
def test_site_builds_strictly(tmp_path):
    res = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--quiet", "--site-dir",
                          str(tmp_path / "site")], cwd=REPO, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert res.returncode == 0, res.stdout + res.stderr
    for page in ("index.html", "reference/cli.html", "configuration.html", "troubleshooting.html"):
        assert (tmp_path / "site" / page).is_file()
    assert "bopbench doctor" in (tmp_path / "site" / "reference" / "cli.html").read_text(encoding="utf-8")
