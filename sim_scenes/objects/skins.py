"""Textures drawn in metres on the surface of a part: one canvas per box face or a label wrapped round a cylinder.

The canvases know where MuJoCo puts each texel (measured on MuJoCo 4.0.1 with a colour-coded texture): a cube
texture maps one image per box face, stretched over the face; a 2D texture on a cylinder wraps its columns round the
axis (column fraction = angle / 2 pi from the local +x axis, counter-clockwise seen from +z) and its rows down the
height (top row at +z). Drawing happens in natural face coordinates (r to the right, d down, as seen from outside
with +z up; the top face is seen from above with +y up), so printed text reads the right way round.
"""
from __future__ import annotations

import hashlib

import cv2
import numpy as np

from anyokp.errors import AnyOKPError

# MuJoCo's cube-texture file order (right, left, up, down, front, back) is the box's +x, -x, +y, -y, +z, -z face.
CUBE_FACES = ("+x", "-x", "+y", "-y", "+z", "-z")
# texture column u and row v of each face as (axis, sign): u = 0.5 + 0.5 * sign * p[axis] / half[axis].
_TEX_UV = {"+x": ((2, -1), (1, -1)), "-x": ((2, 1), (1, -1)), "+y": ((0, 1), (2, 1)),
           "-y": ((0, 1), (2, -1)), "+z": ((0, 1), (1, -1)), "-z": ((0, -1), (1, -1))}
# natural view of each face: image right and image down as (axis, sign) of the box frame.
_VIEW_RD = {"+x": ((1, 1), (2, -1)), "-x": ((1, -1), (2, -1)), "+y": ((0, -1), (2, -1)),
            "-y": ((0, 1), (2, -1)), "+z": ((0, 1), (1, -1)), "-z": ((0, 1), (1, 1))}

FONT = cv2.FONT_HERSHEY_DUPLEX


class Canvas:
    """An RGB image covering `width_m` x `height_m` of a surface; drawing positions are (r, d) metres from its centre."""

    def __init__(self, width_m: float, height_m: float, res: float, color) -> None:
        self.width_m, self.height_m, self.res = float(width_m), float(height_m), float(res)
        w, h = max(8, int(round(width_m * res))), max(8, int(round(height_m * res)))
        self.img = np.empty((h, w, 3), np.uint8)
        self.img[:] = np.asarray(color, np.uint8)

    def px(self, rd) -> tuple[int, int]:
        """Pixel (column, row) of a surface point (r, d) in metres from the canvas centre."""
        h, w = self.img.shape[:2]
        return (int(round((rd[0] / self.width_m + 0.5) * w - 0.5)), int(round((rd[1] / self.height_m + 0.5) * h - 0.5)))

    def m(self, length: float) -> int:
        """A length in metres as whole pixels (at least one)."""
        return max(1, int(round(length * self.res)))


class FaceCanvas(Canvas):
    """One face of a box part (half-sizes `half`), seen from outside."""

    def __init__(self, half, face: str, res: float, color) -> None:
        self.half, self.face = np.asarray(half, float), face
        (self.ra, self.rs), (self.da, self.ds) = _VIEW_RD[face]
        super().__init__(2 * self.half[self.ra], 2 * self.half[self.da], res, color)

    def to_rd(self, p_part: np.ndarray) -> tuple[float, float]:
        return (self.rs * float(p_part[self.ra]), self.ds * float(p_part[self.da]))


class WrapCanvas(Canvas):
    """The side of a cylinder part (radius, half-height); r is arc length from the local -x side (the canvas centre)."""

    def __init__(self, radius: float, half_height: float, res: float, color) -> None:
        self.radius, self.half_height = float(radius), float(half_height)
        super().__init__(2 * np.pi * radius, 2 * half_height, res, color)

    def to_rd(self, p_part: np.ndarray) -> tuple[float, float]:
        ang = float(np.arctan2(p_part[1], p_part[0])) % (2 * np.pi)
        return ((ang - np.pi) * self.radius, -float(p_part[2]))

    def rd_at(self, angle_deg: float, z: float) -> tuple[float, float]:
        """(r, d) of the side point at an angle (degrees from local +x, counter-clockwise) and local height z."""
        return ((np.deg2rad(angle_deg % 360.0) - np.pi) * self.radius, -z)


def cube_face_images(canvases: dict[str, FaceCanvas], size: int) -> list[np.ndarray]:
    """The six size x size images of a MuJoCo cube texture (file order) from the natural face canvases."""
    missing = [f for f in CUBE_FACES if f not in canvases]
    if missing:
        raise AnyOKPError(f"cube texture needs all six faces, missing {', '.join(missing)}")
    t = (np.arange(size, dtype=np.float32) + 0.5) / size * 2 - 1  # normalised coordinate of texel centres
    out = []
    for face in CUBE_FACES:
        cv = canvases[face]
        (ua, us), (va, vs) = _TEX_UV[face]
        h, w = cv.img.shape[:2]
        coord = {ua: np.broadcast_to(us * t[None, :], (size, size)), va: np.broadcast_to(vs * t[:, None], (size, size))}
        map_x = ((cv.rs * coord[cv.ra] + 1) / 2 * w - 0.5).astype(np.float32)
        map_y = ((cv.ds * coord[cv.da] + 1) / 2 * h - 0.5).astype(np.float32)
        out.append(cv2.remap(cv.img, map_x, map_y, cv2.INTER_AREA if max(h, w) > size else cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REPLICATE))
    return out


# ---- drawing helpers (all positions and sizes in metres on a canvas) ----

def rect(cv: Canvas, center, wh, color, thickness: float | None = None) -> None:
    """A filled (or outlined, with a line thickness in metres) axis-aligned rectangle."""
    c0 = cv.px((center[0] - wh[0] / 2, center[1] - wh[1] / 2))
    c1 = cv.px((center[0] + wh[0] / 2, center[1] + wh[1] / 2))
    cv2.rectangle(cv.img, c0, c1, tuple(int(c) for c in color), -1 if thickness is None else cv.m(thickness), cv2.LINE_AA)


def circle(cv: Canvas, center, radius: float, color, thickness: float | None = None) -> None:
    """A filled (or outlined) circle."""
    cv2.circle(cv.img, cv.px(center), cv.m(radius), tuple(int(c) for c in color),
               -1 if thickness is None else cv.m(thickness), cv2.LINE_AA)


def poly(cv: Canvas, points, color, thickness: float | None = None) -> None:
    """A filled (or outlined, closed) polygon through points (r, d)."""
    pts = np.array([cv.px(p) for p in points], np.int32)
    if thickness is None:
        cv2.fillPoly(cv.img, [pts], tuple(int(c) for c in color), cv2.LINE_AA)
    else:
        cv2.polylines(cv.img, [pts], True, tuple(int(c) for c in color), cv.m(thickness), cv2.LINE_AA)


def line(cv: Canvas, p0, p1, color, thickness: float) -> None:
    """A straight line segment."""
    cv2.line(cv.img, cv.px(p0), cv.px(p1), tuple(int(c) for c in color), cv.m(thickness), cv2.LINE_AA)


def text(cv: Canvas, s: str, center, height: float, color, bold: float = 0.12, rotate: int = 0) -> None:
    """Text centred at `center`, capitals `height` metres tall; `rotate` quarter turns counter-clockwise."""
    scale = height * cv.res / 22.0  # Hershey duplex capitals are about 22 px tall at scale 1
    thick = max(1, int(round(height * cv.res * bold)))
    (tw, th), base = cv2.getTextSize(s, FONT, scale, thick)
    pad = thick + 2
    tile = np.zeros((th + base + 2 * pad, tw + 2 * pad), np.uint8)
    cv2.putText(tile, s, (pad, pad + th), FONT, scale, 255, thick, cv2.LINE_AA)
    tile = np.rot90(tile, rotate % 4)
    _blend(cv, tile, center, color)


def _blend(cv: Canvas, alpha: np.ndarray, center, color) -> None:
    """Paint `color` through an 8-bit alpha tile centred at `center`, clipped to the canvas."""
    h, w = alpha.shape
    cx, cy = cv.px(center)
    x0, y0 = cx - w // 2, cy - h // 2
    H, W = cv.img.shape[:2]
    sx0, sy0, sx1, sy1 = max(0, -x0), max(0, -y0), min(w, W - x0), min(h, H - y0)
    if sx1 <= sx0 or sy1 <= sy0:
        return
    a = alpha[sy0:sy1, sx0:sx1, None].astype(np.float32) / 255.0
    region = cv.img[y0 + sy0:y0 + sy1, x0 + sx0:x0 + sx1]
    region[:] = (region * (1 - a) + np.asarray(color, np.float32) * a + 0.5).astype(np.uint8)


def stripes(cv: Canvas, period: float, duty: float, color, angle_deg: float = 0.0, region=None) -> None:
    """Parallel stripes (period and stripe width fraction `duty`) over the canvas or a (center, wh) region."""
    H, W = cv.img.shape[:2]
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32) / cv.res
    a = np.deg2rad(angle_deg)
    phase = ((xx * np.cos(a) + yy * np.sin(a)) / period) % 1.0
    mask = phase < duty
    if region is not None:
        (c, wh) = region
        c0, c1 = cv.px((c[0] - wh[0] / 2, c[1] - wh[1] / 2)), cv.px((c[0] + wh[0] / 2, c[1] + wh[1] / 2))
        box = np.zeros_like(mask)
        box[max(0, c0[1]):max(0, c1[1]), max(0, c0[0]):max(0, c1[0])] = True
        mask &= box
    cv.img[mask] = np.asarray(color, np.uint8)


def barcode(cv: Canvas, center, wh, key: str, color=(20, 20, 20)) -> None:
    """A barcode whose bars are fixed by `key` (same key, same bars)."""
    bits = np.unpackbits(np.frombuffer(hashlib.sha256(key.encode()).digest(), np.uint8))[:48]
    n = len(bits)
    x0 = center[0] - wh[0] / 2
    for i, b in enumerate(bits):
        bw = wh[0] / n * (1.6 if b else 0.7)
        if i % 2 == 0:
            rect(cv, (x0 + (i + 0.5) * wh[0] / n, center[1]), (bw * 0.6, wh[1]), color)


def warning_triangle(cv: Canvas, center, side: float, fill=(250, 200, 0), edge=(20, 20, 20)) -> None:
    """A yellow warning triangle with an exclamation mark, pointing up."""
    h = side * np.sqrt(3) / 2
    pts = [(center[0], center[1] - 2 * h / 3), (center[0] + side / 2, center[1] + h / 3),
           (center[0] - side / 2, center[1] + h / 3)]
    poly(cv, pts, fill)
    poly(cv, pts, edge, thickness=side * 0.08)
    rect(cv, (center[0], center[1] - h * 0.08), (side * 0.09, h * 0.4), edge)
    circle(cv, (center[0], center[1] + h * 0.2), side * 0.055, edge)


def noise(cv: Canvas, seed: int, amplitude: float, cell: float = 0.004) -> None:
    """Deterministic smooth brightness variation (e.g. cardboard fibres, moulded plastic), +-amplitude."""
    H, W = cv.img.shape[:2]
    rng = np.random.default_rng(seed)
    gh, gw = max(2, int(cv.height_m / cell) + 2), max(2, int(cv.width_m / cell) + 2)
    field = cv2.resize(rng.standard_normal((gh, gw)).astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)
    field += 0.5 * rng.standard_normal((H, W)).astype(np.float32)
    shade = 1.0 + amplitude * np.clip(field, -2, 2) / 2
    cv.img[:] = np.clip(cv.img * shade[..., None], 0, 255).astype(np.uint8)


def star(cv: Canvas, center, radius: float, color, points: int = 5) -> None:
    """A filled star (a logo mark with no mirror-free ambiguity when points is odd)."""
    ang = np.pi / 2 + np.arange(2 * points) * np.pi / points
    rad = np.where(np.arange(2 * points) % 2 == 0, radius, radius * 0.45)
    poly(cv, [(center[0] + r * np.cos(a), center[1] - r * np.sin(a)) for a, r in zip(ang, rad)], color)
