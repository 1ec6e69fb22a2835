"""Offscreen MuJoCo rendering without a display: pick a working ``MUJOCO_GL`` backend before the first frame.

Gymnasium's MuJoCo renderer reads ``MUJOCO_GL`` when it opens its first context, so setting it after ``import mujoco``
works as long as PyOpenGL has not been imported yet (it binds its platform once).
"""

from __future__ import annotations

import os
import subprocess
import sys

# Backend -> the Debian package that provides it.
BACKENDS = {"egl": "libegl1", "osmesa": "libosmesa6"}
_PROBE = "import mujoco; c = mujoco.GLContext(16, 16); c.make_current(); c.free()"


class RenderingError(RuntimeError):
    """No offscreen OpenGL backend works on this machine."""


def backend_works(backend: str, timeout: float = 60.0) -> tuple[bool, str]:
    """Whether MuJoCo can open an offscreen context with ``backend``; probed in a fresh interpreter because
    MuJoCo binds its backend at import time. Returns (works, the probe's last error line)."""
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        probe = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return False, f"timed out after {timeout:.0f} s"
    lines = probe.stderr.strip().splitlines()
    return probe.returncode == 0, (lines[-1] if lines else "")


def choose_mujoco_gl() -> str:
    """Set ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) to the first working backend, EGL first, then OSMesa.

    A ``MUJOCO_GL`` the user already set is kept as is. Raises :class:`RenderingError` naming the Debian
    packages to install when neither backend works.
    """
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if "OpenGL" in sys.modules:
        raise RenderingError("choose_mujoco_gl() must run before PyOpenGL is imported; set MUJOCO_GL=egl (or osmesa) instead.")
    failures = []
    for backend, package in BACKENDS.items():
        works, error = backend_works(backend)
        if works:
            os.environ["MUJOCO_GL"] = os.environ["PYOPENGL_PLATFORM"] = backend
            return backend
        failures.append(f"  {backend}: {error or 'failed'} (Debian package {package})")
    raise RenderingError(
        "No offscreen OpenGL backend works, so videos cannot be recorded:\n"
        + "\n".join(failures)
        + "\nInstall one: `sudo apt-get install libegl1` (EGL, preferred) or `sudo apt-get install libosmesa6` (OSMesa)."
    )
