"""Procedural textures (wood grain, cloth weave, fractal noise) written as PNG files for MjSpec materials.

MuJoCo cannot export textures built from numpy arrays, so every texture is written once into an asset folder
(named by a hash of its pixels, so identical textures are shared and different ones never collide) and the
material refers to the file.
"""
from __future__ import annotations

import atexit
import hashlib
import shutil
import tempfile
from pathlib import Path

import cv2
import mujoco
import numpy as np

from anyokp.errors import AnyOKPError
from anyokp.fileio import atomic_write_image

TABLE_KINDS = ("wood", "cloth", "noise")

_DEFAULT_ASSET_DIR: Path | None = None


def default_asset_dir() -> Path:
    """A per-process cache folder for texture PNGs (created on first use, removed when the process exits: a
    compiled model holds its textures, so the files are needed only while scenes are built)."""
    global _DEFAULT_ASSET_DIR
    if _DEFAULT_ASSET_DIR is None or not _DEFAULT_ASSET_DIR.is_dir():
        _DEFAULT_ASSET_DIR = Path(tempfile.mkdtemp(prefix="sim_scenes_assets_"))
        atexit.register(shutil.rmtree, _DEFAULT_ASSET_DIR, True)
    return _DEFAULT_ASSET_DIR


def fractal_noise(rng: np.random.Generator, shape: tuple[int, int], octaves: int = 5,
                  base_cells: int = 4, persistence: float = 0.5) -> np.ndarray:
    """Smooth value noise in [0, 1] of the given (H, W): random grids upsampled bicubically and summed by octave."""
    h, w = shape
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = base_cells * 2 ** o
        grid = rng.random((cells + 3, cells + 3)).astype(np.float32)
        up = cv2.resize(grid, (w + 3 * w // cells, h + 3 * h // cells), interpolation=cv2.INTER_CUBIC)
        out += amp * up[h // cells: h // cells + h, w // cells: w // cells + w]
        total += amp
        amp *= persistence
    out /= total
    lo, hi = float(out.min()), float(out.max())
    return (out - lo) / max(hi - lo, 1e-6)


def _colorize(t: np.ndarray, c0, c1) -> np.ndarray:
    """Blend two RGB colours (0..255) by t in [0, 1] into an HxWx3 uint8 image."""
    c0 = np.asarray(c0, np.float32)
    c1 = np.asarray(c1, np.float32)
    img = c0 + (c1 - c0) * t[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def wood(rng: np.random.Generator, size: int = 512, planks: int | None = None) -> np.ndarray:
    """Wood planks: growth rings warped by noise, fine fibres along the grain, per-plank tone (grain along x)."""
    planks = int(rng.integers(3, 7)) if planks is None else planks
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    warp = cv2.resize(fractal_noise(rng, (size, size // 4), octaves=4, base_cells=2), (size, size),
                      interpolation=cv2.INTER_CUBIC)
    plank = np.minimum((y * planks).astype(np.int32), planks - 1)
    offsets = rng.random(planks).astype(np.float32)
    ring_freq = rng.uniform(18, 40)
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (ring_freq * (y + 0.06 * warp + 0.01 * x) + 7 * offsets[plank]))
    rings = rings ** rng.uniform(1.5, 3.0)
    fibre_rows = rng.random((size, 1)).astype(np.float32)
    fibres = cv2.resize(fibre_rows, (size, size), interpolation=cv2.INTER_LINEAR)
    fibres = cv2.GaussianBlur(fibres, (0, 0), sigmaX=size / 64, sigmaY=0.7)
    t = 0.55 * rings + 0.25 * fibres + 0.2 * offsets[plank]
    light = np.array([rng.uniform(170, 215), rng.uniform(120, 160), rng.uniform(70, 105)])
    dark = light * rng.uniform(0.45, 0.65)
    img = _colorize(np.clip(t, 0, 1), light, dark)
    seams = (np.abs(y * planks - np.round(y * planks)) < 0.006) & (y > 0.01) & (y < 0.99)
    img[seams] = (img[seams] * 0.45).astype(np.uint8)
    return img


def cloth(rng: np.random.Generator, size: int = 512, threads: int | None = None) -> np.ndarray:
    """Woven cloth: two thread colours in a plain or twill weave, with fibre noise and soft folds."""
    threads = int(rng.integers(60, 140)) if threads is None else threads
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) * (threads / size)
    twill = bool(rng.random() < 0.5)
    cell = (np.floor(x) + (np.floor(y) if not twill else np.floor(y) * 2)).astype(np.int32)
    warp_on_top = (cell % 2 == 0) if not twill else (cell % 4 < 2)
    fx, fy = np.abs(np.sin(np.pi * x)), np.abs(np.sin(np.pi * y))
    shade = np.where(warp_on_top, 0.55 + 0.45 * fy, 0.55 + 0.45 * fx)
    hue = rng.random(3) * 200 + 30
    c_warp = hue
    c_weft = np.clip(hue * rng.uniform(0.6, 1.2, 3) + rng.uniform(-30, 30, 3), 0, 255)
    base = np.where(warp_on_top[..., None], c_warp, c_weft).astype(np.float32)
    folds = fractal_noise(rng, (size, size), octaves=3, base_cells=2)
    fuzz = fractal_noise(rng, (size, size), octaves=2, base_cells=64)
    img = base * (shade * (0.75 + 0.25 * folds) * (0.9 + 0.1 * fuzz))[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def noise(rng: np.random.Generator, size: int = 512, speckle: float | None = None) -> np.ndarray:
    """Speckled stone/linoleum: coloured fractal noise plus sparse flecks in two accent colours."""
    speckle = rng.uniform(0.01, 0.05) if speckle is None else speckle
    t = fractal_noise(rng, (size, size), octaves=6, base_cells=4, persistence=0.6)
    c0 = rng.random(3) * 180 + 40
    c1 = np.clip(c0 * rng.uniform(0.4, 0.8) + rng.uniform(-40, 40, 3), 0, 255)
    img = _colorize(t, c0, c1).astype(np.float32)
    flecks = rng.random((size, size)) < speckle
    accents = np.stack([rng.random(3) * 255, rng.random(3) * 255])
    which = rng.integers(0, 2, (size, size))
    img[flecks] = accents[which[flecks]]
    img = cv2.GaussianBlur(img, (3, 3), 0.6)
    return np.clip(img, 0, 255).astype(np.uint8)


def paper(rng: np.random.Generator, size: int = 256, tint: tuple[float, float, float] | None = None) -> np.ndarray:
    """A clean, nearly uniform light surface with faint fibres (the support image's plain background)."""
    tint = np.array(tint if tint is not None else rng.uniform(205, 240) + rng.uniform(-8, 8, 3))
    t = fractal_noise(rng, (size, size), octaves=5, base_cells=8)
    img = tint[None, None, :] * (0.94 + 0.06 * t[..., None])
    return np.clip(img, 0, 255).astype(np.uint8)


def table_texture(rng: np.random.Generator, kind: str | None = None, size: int = 512) -> tuple[str, np.ndarray]:
    """A random table-top texture of one of `TABLE_KINDS` (random kind when None); returns (kind, image)."""
    if kind is None:
        kind = TABLE_KINDS[int(rng.integers(0, len(TABLE_KINDS)))]
    makers = {"wood": wood, "cloth": cloth, "noise": noise}
    if kind not in makers:
        raise AnyOKPError(f"unknown table texture '{kind}': use one of {', '.join(TABLE_KINDS)}")
    return kind, makers[kind](rng, size)


def save_texture(image: np.ndarray, asset_dir: Path | None, stem: str) -> Path:
    """Write an HxWx3 uint8 texture as `<stem>_<hash>.png` in asset_dir (once) and return its path."""
    img = np.ascontiguousarray(np.asarray(image, np.uint8))
    if img.ndim != 3 or img.shape[2] != 3:
        raise AnyOKPError(f"texture '{stem}' has shape {img.shape}: expected HxWx3 uint8")
    folder = Path(asset_dir) if asset_dir is not None else default_asset_dir()
    folder.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha1(img.tobytes() + str(img.shape).encode()).hexdigest()[:16]
    path = folder / f"{stem}_{digest}.png"
    if not path.is_file():
        atomic_write_image(path, img)
    return path


def add_textured_material(spec: mujoco.MjSpec, name: str, image: np.ndarray, asset_dir: Path | None,
                          texrepeat: tuple[float, float] = (1.0, 1.0), texuniform: bool = False,
                          specular: float = 0.2, shininess: float = 0.3,
                          rgba: tuple[float, float, float, float] = (1, 1, 1, 1)) -> mujoco.MjsMaterial:
    """Add a 2D texture (written as PNG) and a material using it to the spec; both named after `name`."""
    path = save_texture(image, asset_dir, name)
    spec.add_texture(name=f"{name}_tex", type=mujoco.mjtTexture.mjTEXTURE_2D, file=str(path))
    mat = spec.add_material(name=name, texrepeat=list(texrepeat), texuniform=texuniform,
                            specular=specular, shininess=shininess, rgba=list(rgba))
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"{name}_tex"
    return mat
