"""A platform that cannot render offscreen is a BackendError naming the platform and the mend, not a
traceback from inside pyrender (in a child process: PyOpenGL binds its platform once per process)."""
import os
import subprocess
import sys

PROBE = """
from bopbench.core.errors import BackendError
from bopbench.core.renderer import Renderer
try:
    Renderer(32, 32)
except BackendError as exc:
    print("BackendError:", exc)
"""


def test_unknown_platform_is_a_backend_error_with_the_fix():
    env = {**os.environ, "PYOPENGL_PLATFORM": "nosuchplatform"}
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=120).stdout
    assert out.startswith("BackendError: offscreen rendering failed with PYOPENGL_PLATFORM='nosuchplatform'"), out
    assert "EGL_PLATFORM=surfaceless" in out and "OSMESA=1" in out and "bopbench doctor" in out
