"""`bopbench doctor`: passes on this install; fails, naming the cause and the fix, with headless rendering
unavailable, a BOP_ROOT in no BOP layout, and a detections file that does not parse."""
from __future__ import annotations

import shutil

from bopbench.pipelines.cli import main
from bopbench.pipelines.doctor import bop_root_checks, format_checks, rendering


def _lines(out: str, status: str) -> list[str]:
    return [ln for ln in out.splitlines() if ln.startswith(status)]


def test_doctor_passes_on_this_install(tiny_synth_root, tmp_path, capsys):
    rc = main(["doctor", "--bop-root", str(tiny_synth_root), "--tracking-uri", f"sqlite:///{tmp_path / 'mlflow.db'}"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert _lines(out, "FAIL") == []
    names = [ln.split()[1] for ln in _lines(out, "ok")]
    for check in ("rendering", "torch", "numba", "xfeat", "open3d", "BOP_ROOT", "dataset", "mlflow"):
        assert check in names, out
    for seg in ("tight", "bloated", "noisy", "oracle"):  # every simulated segmenter's file, parsed
        assert any(f"detections {seg}" in ln and "detections" in ln.split(":")[-1] for ln in _lines(out, "ok")), out
    assert "triangle rendered" in out and out.rstrip().endswith("checks passed")


def test_rendering_fails_naming_the_platform(monkeypatch):
    monkeypatch.setenv("PYOPENGL_PLATFORM", "nosuchplatform")
    c = rendering()
    assert not c.ok and "PYOPENGL_PLATFORM=nosuchplatform" in c.detail and "Unsupported PyOpenGL platform" in c.detail
    assert "EGL" in c.fix and "OSMesa" in c.fix


def test_bop_root_in_no_bop_layout(tmp_path):
    (tmp_path / "stuff").mkdir()
    (tmp_path / "stuff" / "notes.txt").write_text("not a dataset")
    checks = bop_root_checks(tmp_path, explicit=True)
    bad = [c for c in checks if not c.ok]
    assert [c.name for c in bad] == ["dataset stuff"]
    assert str(tmp_path / "stuff") in bad[0].detail and "split folder not found" in bad[0].detail
    assert "fix:" in format_checks(checks)


def test_bop_root_one_level_too_deep_and_missing(tiny_synth_root, tmp_path):
    deep = bop_root_checks(tiny_synth_root / "synth", explicit=True)
    assert not deep[0].ok and f"BOP_ROOT={tiny_synth_root.resolve()}" in deep[0].fix
    assert not bop_root_checks(tmp_path / "nope", explicit=True)[0].ok
    assert bop_root_checks(tmp_path / "nope", explicit=False)[0].ok  # no BOP_ROOT set: the synthetic bench runs


def test_doctor_fails_on_a_detections_file_that_does_not_parse(tiny_synth_root, tmp_path, capsys):
    shutil.copytree(tiny_synth_root / "synth", tmp_path / "synth")
    bad = tmp_path / "synth" / "detections" / "noisy" / "noisy_synth-test.json"
    bad.write_text('[{"scene_id": 1, "image_id": 0, "category_id": 1, "score": 0.9')  # truncated
    rc = main(["doctor", "--bop-root", str(tmp_path), "--tracking-uri", f"sqlite:///{tmp_path / 'mlflow.db'}"])
    out = capsys.readouterr().out
    assert rc == 1
    fails = _lines(out, "FAIL")
    assert len(fails) == 1 and "detections noisy" in fails[0] and str(bad) in fails[0], out
    assert "1 failed" in out.splitlines()[-1]
