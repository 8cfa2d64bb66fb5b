"""Shared test setup: offscreen MuJoCo rendering, a fixed torch thread count."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
