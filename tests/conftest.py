"""Shared test setup: offscreen MuJoCo rendering, and timm imported before any EGL context exists.

On Mesa's EGL, importing timm (which loads triton and its own LLVM) after MuJoCo has rendered crashes the
process; importing it first is safe. Entry points that do both (robot.pick, the benchmarks) do the same.
"""
import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import timm  # noqa: E402,F401  (see the docstring)


@pytest.fixture(scope="session", autouse=True)
def okp_cache(tmp_path_factory):
    """One fresh prototype cache for the whole run ($ANYOKP_SERVO_CACHE, inherited by the CLI subprocesses):
    nothing is read from the user's cache, and each object's prototypes are learned once, not once per test."""
    old = os.environ.get("ANYOKP_SERVO_CACHE")
    if os.environ.get("PYTEST_XDIST_WORKER"):  # pytest-xdist, if used: the workers of one run share it (atomic writes)
        folder = tmp_path_factory.getbasetemp().parent / "okp_cache"
        folder.mkdir(exist_ok=True)
    else:
        folder = tmp_path_factory.mktemp("okp_cache")
    os.environ["ANYOKP_SERVO_CACHE"] = str(folder)
    yield folder
    if old is None:
        os.environ.pop("ANYOKP_SERVO_CACHE", None)
    else:
        os.environ["ANYOKP_SERVO_CACHE"] = old


@pytest.fixture(scope="module")
def sim_pick_okp():
    """An effnet_lite0 model for sim picks (prototypes in the session's cache)."""
    from anyokp import AnyOKP

    return AnyOKP(backbone="effnet_lite0")
