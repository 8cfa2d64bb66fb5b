"""Shared test setup: offscreen MuJoCo rendering, and timm imported before any EGL context exists.

On Mesa's EGL, importing timm (which loads triton and its own LLVM) after MuJoCo has rendered crashes the
process; importing it first is safe. Entry points that do both (robot.pick, the benchmarks) do the same.
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import timm  # noqa: E402,F401  (see the docstring)
