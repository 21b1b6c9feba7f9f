"""The command line answers --version, --help and presets without importing the heavy libraries
(torch, Open3D, MLflow, Dask, numba): they are imported where a command uses them."""
import json
import subprocess
import sys

import pytest

HEAVY = ("torch", "open3d", "mlflow", "dask", "numba", "pyrender", "matplotlib")

PROBE = """
import contextlib, io, json, sys
from bopbench.pipelines.cli import main
buf = io.StringIO()
with contextlib.redirect_stdout(buf):
    try:
        rc = main(sys.argv[1:])
    except SystemExit as exc:  # argparse's --help / --version
        rc = exc.code
print(json.dumps({"rc": rc, "out": buf.getvalue(), "loaded": sorted(sys.modules)}))
"""


@pytest.mark.parametrize("argv", [["--version"], ["--help"], ["presets"], ["bench", "--help"], ["run", "--help"],
                                  ["doctor", "--help"]])
def test_light_commands_import_no_heavy_library(argv):
    res = subprocess.run([sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, check=True)
    probe = json.loads(res.stdout.splitlines()[-1])
    assert probe["rc"] in (0, None) and probe["out"].strip()
    loaded = {m.split(".")[0] for m in probe["loaded"]}
    assert not loaded & set(HEAVY), f"bopbench {' '.join(argv)} imported {sorted(loaded & set(HEAVY))}"


def test_heavy_libraries_are_detected_when_imported():
    """The probe above sees a heavy import where a command needs one (so its silence means something)."""
    code = PROBE.replace("from bopbench.pipelines.cli import main", "import numba\nfrom bopbench.pipelines.cli import main")
    res = subprocess.run([sys.executable, "-c", code, "--version"], capture_output=True, text=True, check=True)
    assert "numba" in json.loads(res.stdout.splitlines()[-1])["loaded"]
