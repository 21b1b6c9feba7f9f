"""`bopbench report`: writes the page from a store; bad input gives a clear message and no page."""
from __future__ import annotations

from bopbench.pipelines.cli import main


def test_report_command_writes_the_page(logged, tmp_path, capsys):
    out = tmp_path / "rep"
    rc = main(["report", "--tracking-uri", logged.uri, "--experiment", logged.experiment, "--out", str(out),
               "--runs", "tags.dataset = 'synth'", "--overlays", "0"])
    assert rc == 0
    assert f"wrote {out / 'index.html'}" in capsys.readouterr().out
    page = (out / "index.html").read_text()
    assert "6 runs" in page and "filter <code>tags.dataset = &#x27;synth&#x27;</code>" in page
    assert (out / "figures" / "scatter.png").exists()


def test_report_command_bad_input(logged, tmp_path, capsys):
    out = tmp_path / "rep"
    rc = main(["report", "--tracking-uri", logged.uri, "--out", str(out), "--runs", "tags.dataset = 'nope'"])
    err = capsys.readouterr().err
    assert rc == 2 and "bopbench report: error:" in err and "no child runs match --runs" in err
    assert not out.exists()

    missing = tmp_path / "nowhere" / "mlflow.db"
    rc = main(["report", "--tracking-uri", f"sqlite:///{missing}", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and f"{missing} does not exist" in err and "make bench" in err
    assert not missing.exists() and not out.exists()  # no empty store created, no empty report
