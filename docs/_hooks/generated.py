"""MkDocs hooks of the bopbench site: the generated pages, and a check of every internal link of the
built HTML (a broken one fails the build)."""
from __future__ import annotations

import logging
import sys
from pathlib import Path

from mkdocs.exceptions import PluginError
from mkdocs.structure.files import File

sys.path.insert(0, str(Path(__file__).resolve().parent))

from linkcheck import broken_links  # noqa: E402

log = logging.getLogger("mkdocs.hooks.bopbench")

GENERATED = {
    "reference/cli.md": "cli_reference",
    "configuration.md": "configuration_reference",
}


def on_files(files, config):
    """Add the pages generated from the code (see bopbench.pipelines.docs_reference)."""
    from bopbench.pipelines import docs_reference

    for path, fn in GENERATED.items():
        files.append(File.generated(config, path, content=getattr(docs_reference, fn)()))
    return files


def on_post_build(config):
    """Every internal href/src of the built site points at a file that exists, and its #anchor at an id."""
    bad = broken_links(Path(config["site_dir"]))
    for page, link, why in bad:
        log.error("broken link in %s: %s (%s)", page, link, why)
    if bad:
        raise PluginError(f"{len(bad)} broken internal link(s) in the built site")
