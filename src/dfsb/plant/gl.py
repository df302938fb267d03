"""Headless OpenGL for MuJoCo's renderer, chosen before ``mujoco`` is imported.

MuJoCo reads ``MUJOCO_GL`` once, when it is first imported; its default (GLFW) needs a display.
On Linux without ``DISPLAY``/``WAYLAND_DISPLAY`` and without a ``MUJOCO_GL`` of the user's,
:func:`choose_backend` sets ``MUJOCO_GL`` to the first headless backend whose library loads:
EGL (``libEGL.so.1``; GPU drivers or Mesa's software EGL), then OSMesa (``libOSMesa``); a
``PYOPENGL_PLATFORM`` of egl or osmesa picks that one. A user's ``MUJOCO_GL`` always wins.
``dfsb.plant`` calls it on import, before any of its modules imports MuJoCo.
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys

__all__ = ["USER_CHOICE", "choose_backend", "describe"]

#: the user's own MUJOCO_GL (None: not set), as found before dfsb chose anything
USER_CHOICE: str | None = os.environ.get("MUJOCO_GL") or None

_LIBRARIES = {"egl": ("libEGL.so.1", "libEGL.so"),
              "osmesa": ("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so")}
_chosen: str | None = None
_too_late = False
_tried: list[str] = []


def loadable(backend: str) -> bool:
    """Whether the shared library of a headless backend loads in this process."""
    for name in _LIBRARIES[backend]:
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


def choose_backend() -> str | None:
    """MUJOCO_GL as it will be when MuJoCo is imported (None: MuJoCo's default)."""
    global _chosen, _too_late
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if "mujoco" in sys.modules:
        _too_late = _chosen is None
        return None
    if (platform.system() != "Linux"
            or os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return None
    wanted = os.environ.get("PYOPENGL_PLATFORM", "").lower()
    for backend in ([wanted] if wanted in _LIBRARIES else ["egl", "osmesa"]):
        _tried.append(backend)
        if loadable(backend):
            os.environ["MUJOCO_GL"] = _chosen = backend
            return backend
    return None


def describe() -> str:
    """How the backend of this process was chosen, for error messages."""
    gl = os.environ.get("MUJOCO_GL")
    if USER_CHOICE:
        return f"MUJOCO_GL={USER_CHOICE} (set by the user)"
    if _chosen:
        return f"MUJOCO_GL={_chosen} (chosen by dfsb: no display)"
    if gl:
        return f"MUJOCO_GL={gl}"
    if _too_late:
        return "MUJOCO_GL=(default): mujoco was imported before dfsb.plant could choose a headless backend"
    if "DISPLAY" in os.environ or "WAYLAND_DISPLAY" in os.environ:
        return "MUJOCO_GL=(default, GLFW on the display)"
    if _tried:
        libs = " nor ".join(f"{b} ({_LIBRARIES[b][0]})" for b in _tried)
        return f"MUJOCO_GL=(default): no display, and neither {libs} loads" if len(_tried) > 1 else \
            f"MUJOCO_GL=(default): no display, and {libs} does not load"
    return "MUJOCO_GL=(default)"
