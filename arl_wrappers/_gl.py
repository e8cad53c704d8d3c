"""Rendering housekeeping shared by the MuJoCo tasks and the replay renderer."""

from __future__ import annotations

__all__ = ["release_gl_import_frames"]


def release_gl_import_frames() -> bool:
    """Free the call stack that PyOpenGL's first import pinned (idempotent, cheap).

    PyOpenGL (4.x, without ``OpenGL_accelerate``) keeps the ``ImportError`` of its
    optional accelerator in ``OpenGL._dispatch._IMPORT_ERROR``. The error's traceback
    holds every frame that was on the stack when OpenGL was first imported, with their
    local variables, for the life of the process: when that import happens inside an
    env's first ``render()`` (MuJoCo and gymnasium import their GL backend lazily), the
    env stays alive until interpreter teardown, and its GL context's ``__del__`` then
    runs after ``mujoco.osmesa``'s globals are gone (``Exception ignored in ...
    'NoneType' object has no attribute 'OSMesaDestroyContext'``). Dropping the
    traceback (the exception and its message stay) releases those frames.

    Returns:
        True if a pinned traceback was dropped.
    """
    import sys

    err = getattr(sys.modules.get("OpenGL._dispatch"), "_IMPORT_ERROR", None)
    if isinstance(err, BaseException) and err.__traceback__ is not None:
        err.__traceback__ = None
        return True
    return False
