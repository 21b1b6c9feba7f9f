"""The report opened from disk in headless Chromium: figures render, no errors, one mark per run.

Chromium (Debian package ``chromium``) is installed with apt-get when missing and we are root;
the tests skip, saying why, only when it cannot be installed.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from reports_fixtures import MISSING_AR

# Headless, and off the network: no name resolves, every proxied request goes to a closed
# port, and the background services that phone home are disabled.
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--host-resolver-rules=MAP * ~NOTFOUND", "--proxy-server=http://127.0.0.1:9",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-domain-reliability", "--disable-client-side-phishing-detection", "--no-pings",
                  "--disable-default-apps", "--disable-extensions", "--hide-scrollbars", "--mute-audio")
VIRTUAL_TIME_MS = 20000
TIMEOUT_S = 120


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    return "/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None


@pytest.fixture(scope="module")
def chromium() -> str:
    path = _chromium()
    if path is None and hasattr(os, "geteuid") and os.geteuid() == 0 and shutil.which("apt-get"):
        proc = subprocess.run(["apt-get", "install", "-y", "--no-install-recommends", "chromium"],
                              capture_output=True, text=True, timeout=900,
                              env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"})
        path = _chromium()
        if path is None:
            pytest.skip(f"SKIPPED browser test: Chromium is not installed and `apt-get install -y chromium` "
                        f"failed (rc={proc.returncode}): {proc.stderr.strip()[-300:]}")
    if path is None:
        pytest.skip("SKIPPED browser test: Chromium is not installed (/usr/bin/chromium missing) and cannot be "
                    "installed here (needs root and apt-get); install it with `apt-get install -y chromium`")
    return path


def run_chromium(chromium: str, url: str, tmp: Path, *extra: str) -> subprocess.CompletedProcess:
    profile = tmp / f"profile-{len(list(tmp.glob('profile-*')))}"
    profile.mkdir()
    cmd = [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0",
           f"--virtual-time-budget={VIRTUAL_TIME_MS}", *extra, url]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S)


def selftest(dom: str) -> dict:
    m = re.search(r'<pre id="bopbench-selftest">(.*?)</pre>', dom, re.S)
    assert m and m.group(1).strip(), "the page's self-test did not run (no JSON in #bopbench-selftest)"
    return json.loads(m.group(1).replace("&quot;", '"').replace("&amp;", "&"))


def console_errors(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if ":CONSOLE" in line and re.search(r"Uncaught|Error", line)]


def test_report_renders_in_chromium(chromium, logged, report_dir, tmp_path):
    url = (report_dir / "index.html").as_uri()
    proc = run_chromium(chromium, url, tmp_path, "--dump-dom")
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = selftest(proc.stdout)
    assert result["errors"] == [], result["errors"]
    assert result["requests"] == [], result["requests"]  # self-contained: nothing fetched
    assert console_errors(proc.stderr) == []
    # scatter, ensembles, stage times, recall per object, and the leaderboard's (the runs span two datasets)
    assert result["figures"] == result["rendered"] == 5
    # one scatter mark per run that has AR and FPS (all but the run without AR)
    assert result["scatter_points"] == len(logged.metrics) - 1
    # error bars: every plotted run logged its AR interval, and so did every ensemble's bar
    assert result["scatter_error_bars"] == result["scatter_points"]
    assert result["ensemble_error_bars"] > 0
    assert logged.by_key[MISSING_AR]  # that run is listed under the figure instead
    assert "tless · bloated · full (AR not logged)" in proc.stdout

    shot = tmp_path / "report.png"
    proc = run_chromium(chromium, url, tmp_path, "--window-size=1400,5200", f"--screenshot={shot}")
    assert proc.returncode == 0 and shot.exists(), proc.stderr[-2000:]
    assert shot.stat().st_size > 50_000  # a rendered page, not a blank one
    keep = os.environ.get("BOPBENCH_REPORT_SCREENSHOT")
    if keep:
        shutil.copy(shot, keep)


def test_selftest_catches_script_errors(chromium, report_dir, tmp_path):
    """The check above can fail: a page with a broken script is reported as such."""
    page = (report_dir / "index.html").read_text()
    broken = tmp_path / "broken.html"
    png = (report_dir / "figures" / "scatter.png").as_uri()
    broken.write_text(page.replace("</main>", "<script>undefinedFunctionOfTheReport();</script>"
                                              f'<img src="{png}"></main>'))
    proc = run_chromium(chromium, broken.as_uri(), tmp_path, "--dump-dom")
    result = selftest(proc.stdout)
    assert any("undefinedFunctionOfTheReport" in e for e in result["errors"]), result
    assert [u.rsplit("/", 1)[-1] for u in result["requests"]] == ["scatter.png"], result  # not self-contained
