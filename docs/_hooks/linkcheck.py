"""A link checker over a built static site (no network): every relative ``href`` / ``src`` must name
a file of the site (a folder: its ``index.html``), and a ``#fragment`` an ``id`` in that file.

Run alone: ``python docs/_hooks/linkcheck.py SITE_DIR`` (exit status 1 when a link is broken).
"""
from __future__ import annotations

import sys
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit


class _Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.links: list[str] = []
        self.ids: set[str] = set()

    def handle_starttag(self, tag, attrs):
        for k, v in attrs:
            if k == "id" and v:
                self.ids.add(v)
            elif k in ("href", "src") and v and tag != "base":
                self.links.append(v)


def _parse(path: Path) -> _Page:
    p = _Page()
    p.feed(path.read_text(encoding="utf-8", errors="replace"))
    return p


def _target(site: Path, page: Path, path: str) -> Path:
    """The file a link's path names: relative to the page, or to the site's root when it starts with ``/``."""
    base = site if path.startswith("/") else page.parent
    t = (base / unquote(path.lstrip("/"))).resolve() if path else page
    return t / "index.html" if t.is_dir() else t


def broken_links(site: Path) -> list[tuple[str, str, str]]:
    """``[(page, link, why)]`` for each internal link of the HTML pages under ``site`` that is broken."""
    site = Path(site).resolve()
    pages = {p: _parse(p) for p in site.rglob("*.html")}
    bad = []
    for page, parsed in pages.items():
        for link in parsed.links:
            u = urlsplit(link)
            if u.scheme or u.netloc or link.startswith(("mailto:", "javascript:", "data:")):
                continue  # external: not checked (the site is built offline)
            target = _target(site, page, u.path)
            rel = str(page.relative_to(site))
            if not target.is_file() or not target.is_relative_to(site):
                bad.append((rel, link, "no such file in the site"))
            elif u.fragment and target.suffix == ".html":
                ids = pages[target].ids if target in pages else _parse(target).ids
                if unquote(u.fragment) not in ids:
                    bad.append((rel, link, f"no id {u.fragment!r} in {target.relative_to(site)}"))
    return bad


if __name__ == "__main__":
    found = broken_links(Path(sys.argv[1]))
    for page, link, why in found:
        print(f"{page}: {link}: {why}")
    print(f"{len(found)} broken internal link(s)")
    sys.exit(1 if found else 0)
