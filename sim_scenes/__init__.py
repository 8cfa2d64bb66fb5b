"""MuJoCo table scenes with duplicated objects, offscreen rendering with ground truth, and datasets.

Without a display, rendering goes offscreen through EGL; this must be chosen before mujoco is first imported.
"""
import os as _os

if not _os.environ.get("DISPLAY"):
    _os.environ.setdefault("MUJOCO_GL", "egl")
    _os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
