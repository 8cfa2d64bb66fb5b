"""One rigid, textured object built from primitive parts: its keypoints, grasp frame and how it goes into an MjSpec."""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import mujoco
import numpy as np

from anyokp.errors import AnyOKPError

from ..textures import save_texture
from .skins import CUBE_FACES, FaceCanvas, WrapCanvas

KINDS = {"box": mujoco.mjtGeom.mjGEOM_BOX, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
         "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE, "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
         "sphere": mujoco.mjtGeom.mjGEOM_SPHERE}
FRICTION = (1.0, 0.005, 0.0001)   # sliding, torsional, rolling: a rubbery table contact, so objects do not slide away
PAD_HALF = 0.015                  # half side of the 3x3 cm suction pad: the grasp point keeps it on the face
TEXTURE_RES = 2000.0              # texels per metre on the object's surfaces (0.5 mm)
ALT_GRASP_MIN_M = 0.02             # a grasp alternative lies at least this far from the grasp on its face
GRASP_R = np.diag([1.0, -1.0, -1.0])  # TCP axes in the object frame: z down into the object, x along the object's x


def rot(axis: str, deg: float) -> np.ndarray:
    """Rotation matrix about a principal axis ('x', 'y' or 'z') by an angle in degrees."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i = "xyz".index(axis)
    R = np.eye(3)
    j, k = (i + 1) % 3, (i + 2) % 3
    R[j, j], R[j, k], R[k, j], R[k, k] = c, -s, s, c
    return R


def z_to(direction) -> np.ndarray:
    """A rotation taking the local z axis onto `direction` (the axis of a cylinder or capsule)."""
    z = np.asarray(direction, float) / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


@dataclass(frozen=True)
class Part:
    """One geom of an object: MuJoCo half-sizes, centre and orientation in the object frame, mass, material name."""

    name: str
    kind: str
    size: tuple[float, ...]
    pos: tuple[float, float, float]
    mass: float
    material: str
    R: np.ndarray = field(default_factory=lambda: np.eye(3))

    @classmethod
    def segment(cls, name: str, kind: str, radius: float, p0, p1, mass: float, material: str) -> "Part":
        """A cylinder or capsule whose axis runs from p0 to p1 (object frame)."""
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        return cls(name, kind, (radius, float(np.linalg.norm(p1 - p0)) / 2), tuple(((p0 + p1) / 2).tolist()), mass,
                   material, z_to(p1 - p0))

    def world(self, p_local) -> np.ndarray:
        """A point of this part's frame in the object frame."""
        return self.R @ np.asarray(p_local, float) + np.asarray(self.pos, float)

    def local(self, p: np.ndarray) -> np.ndarray:
        """A point of the object frame in this part's frame."""
        return self.R.T @ (np.asarray(p, float) - np.asarray(self.pos, float))

    def half_extents(self) -> np.ndarray:
        """Half-extents of the part's axis-aligned bounding box in the object frame."""
        s, R = np.asarray(self.size, float), self.R
        if self.kind == "box":
            return np.abs(R) @ s
        if self.kind == "sphere":
            return np.full(3, s[0])
        if self.kind == "ellipsoid":
            return np.sqrt((R * s[None, :]) ** 2 @ np.ones(3))
        a = np.abs(R[:, 2])
        if self.kind == "capsule":
            return a * s[1] + s[0]
        return a * s[1] + s[0] * np.sqrt(np.clip(1 - a ** 2, 0, 1))  # cylinder

    def signed_distance(self, p: np.ndarray) -> np.ndarray:
        """(N,) signed distance (m) of object-frame points (N, 3) to this part's surface: < 0 inside (the
        ellipsoid's is the usual first-order estimate, exact on its axes)."""
        q = (np.asarray(p, float).reshape(-1, 3) - np.asarray(self.pos, float)) @ self.R  # the part's frame
        s = np.asarray(self.size, float)
        if self.kind == "box":
            d = np.abs(q) - s
            return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)
        if self.kind == "sphere":
            return np.linalg.norm(q, axis=1) - s[0]
        if self.kind == "ellipsoid":
            k0 = np.linalg.norm(q / s, axis=1)
            k1 = np.linalg.norm(q / s ** 2, axis=1)
            return np.where(k1 > 0, k0 * (k0 - 1.0) / np.maximum(k1, 1e-12), -s.min())
        radial = np.linalg.norm(q[:, :2], axis=1)
        if self.kind == "capsule":
            z = np.clip(q[:, 2], -s[1], s[1])
            return np.sqrt(radial ** 2 + (q[:, 2] - z) ** 2) - s[0]
        d = np.stack([radial - s[0], np.abs(q[:, 2]) - s[1]], axis=1)  # cylinder
        return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)

    def face_canvases(self, color, res: float = TEXTURE_RES) -> dict[str, FaceCanvas]:
        """Six natural face canvases of a box part, filled with `color`."""
        if self.kind != "box":
            raise AnyOKPError(f"part '{self.name}' is a {self.kind}: face canvases need a box")
        return {f: FaceCanvas(self.size, f, res, color) for f in CUBE_FACES}

    def wrap_canvas(self, color, res: float = TEXTURE_RES) -> WrapCanvas:
        """The side canvas of a cylinder part, filled with `color`."""
        if self.kind != "cylinder":
            raise AnyOKPError(f"part '{self.name}' is a {self.kind}: a wrapped label needs a cylinder")
        return WrapCanvas(self.size[0], self.size[1], res, color)


@dataclass(frozen=True)
class Material:
    """Colour and shine of some parts; `texture` is None, 'cube' (one image per box face) or 'wrap' (a 2D image)."""

    name: str
    rgba: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    specular: float = 0.3
    shininess: float = 0.3
    texture: str | None = None


Painter = Callable[["ObjectModel"], dict]


@dataclass
class ObjectModel:
    """A procedurally built object: keypoints, grasp and card data, plus the parts and textures that make it."""

    name: str
    keypoint_names: list[str]
    keypoints_3d: np.ndarray
    grasp_pose: np.ndarray
    approach_axis: np.ndarray
    size: np.ndarray
    footprint_radius: float
    mass: float
    parts: tuple[Part, ...] = field(repr=False, default=())
    materials: tuple[Material, ...] = field(repr=False, default=())
    painter: Painter | None = field(repr=False, default=None)
    com: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(3))
    #: other TCP poses on the grasp face (its far ends, >= ALT_GRASP_MIN_M from the grasp), farthest first: where
    #: the pick may try when something stops the arm on the way down to the grasp
    grasp_alternatives: tuple[np.ndarray, ...] = field(repr=False, default=())
    #: object-frame x of a bar along x (a handle) that another instance of the object can lie across and rest on,
    #: its own such bar crossing there (the sim's clutter scenes); None where the object does not allow it (it
    #: stands upright, or one laid across it rolls off)
    crossing_x: float | None = None
    _painted: dict | None = field(repr=False, default=None)

    def part(self, name: str) -> Part:
        """The part called `name`."""
        for p in self.parts:
            if p.name == name:
                return p
        raise AnyOKPError(f"object '{self.name}' has no part '{name}': parts are {', '.join(p.name for p in self.parts)}")

    def keypoint(self, name: str) -> np.ndarray:
        """The 3D keypoint called `name` (object frame)."""
        if name not in self.keypoint_names:
            raise AnyOKPError(f"object '{self.name}' has no keypoint '{name}': it has {', '.join(self.keypoint_names)}")
        return self.keypoints_3d[self.keypoint_names.index(name)]

    def keypoint_surface_distance(self) -> np.ndarray:
        """(K,) signed distance (m) of each keypoint to the object's surface (the union of its parts; < 0 inside):
        ~0 for a mark or corner on the surface, clearly < 0 for one inside the body (a handle's centre line)."""
        return np.min([part.signed_distance(self.keypoints_3d) for part in self.parts], axis=0)

    def texture_images(self) -> dict[str, np.ndarray | list[np.ndarray]]:
        """Material name -> its texture (six cube faces or one wrap image), painted once per process."""
        if self._painted is None:
            painted = self.painter(self) if self.painter is not None else {}
            wanted = {m.name for m in self.materials if m.texture}
            if set(painted) != wanted:
                raise AnyOKPError(f"object '{self.name}': painted textures {sorted(painted)} != textured materials "
                                  f"{sorted(wanted)}")
            self._painted = painted
        return self._painted

    def add_to(self, spec: mujoco.MjSpec, parent: mujoco.MjsBody, prefix: str, asset_dir: Path | None,
               pose: np.ndarray, rng: np.random.Generator | None = None) -> mujoco.MjsBody:
        """Add one free-floating instance named `prefix` at `pose` (4x4, parent frame); textures go to asset_dir once.

        With an rng the instance gets a slight colour tint (at most 6 % darker per channel); the printed patterns stay.
        """
        if not prefix or not prefix.replace("_", "").isalnum():
            raise AnyOKPError(f"instance prefix '{prefix}' must be a non-empty name of letters, digits and '_'")
        T = np.asarray(pose, float)
        if T.shape != (4, 4) or not np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-6):
            raise AnyOKPError(f"pose for '{prefix}' must be a 4x4 rigid transform, got shape {T.shape}")
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(T[:3, :3]).ravel())
        body = parent.add_body(name=prefix, pos=T[:3, 3].tolist(), quat=quat.tolist())
        body.add_freejoint(name=f"{prefix}_free")
        tint = np.ones(3) if rng is None else 1.0 - rng.uniform(0.0, 0.06, 3)
        images = self.texture_images()
        for m in self.materials:
            rgba = [*np.clip(np.asarray(m.rgba[:3]) * tint, 0, 1).tolist(), m.rgba[3]]
            mat = spec.add_material(name=f"{prefix}_{m.name}", rgba=rgba, specular=m.specular, shininess=m.shininess)
            if m.texture:
                tex = f"{prefix}_{m.name}_tex"
                if m.texture == "cube":
                    files = [str(save_texture(img, asset_dir, f"{self.name}_{m.name}_{i}"))
                             for i, img in enumerate(images[m.name])]
                    spec.add_texture(name=tex, type=mujoco.mjtTexture.mjTEXTURE_CUBE).cubefiles = files
                else:
                    spec.add_texture(name=tex, type=mujoco.mjtTexture.mjTEXTURE_2D,
                                     file=str(save_texture(images[m.name], asset_dir, f"{self.name}_{m.name}")))
                mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex
        for p in self.parts:
            q = np.zeros(4)
            mujoco.mju_mat2Quat(q, np.ascontiguousarray(p.R).ravel())
            size = list(p.size) + [0.0] * (3 - len(p.size))
            body.add_geom(name=f"{prefix}_{p.name}", type=KINDS[p.kind], size=size, pos=list(p.pos), quat=q.tolist(),
                          mass=p.mass, material=f"{prefix}_{p.material}", friction=list(FRICTION))
        return body


def assemble(name: str, parts: list[Part], materials: list[Material], keypoints: list[tuple[str, np.ndarray]],
             grasp_part: str, painter: Painter, grasp_xy: tuple[float, float] | None = None,
             crossing_x: float | None = None) -> ObjectModel:
    """Build an ObjectModel: shift everything so the origin is the bottom centre, derive size, mass, COM and grasp.

    The grasp is the pad centre on the top face of box `grasp_part`, over the centre of mass (or at `grasp_xy`, in
    the same authoring frame as the parts), kept far enough inside the face that the whole 3x3 cm pad touches it.
    `crossing_x` (authoring frame too) is where another instance may lie across this one (ObjectModel.crossing_x).
    """
    if not 4 <= len(keypoints) <= 8:
        raise AnyOKPError(f"object '{name}' has {len(keypoints)} keypoints: give 4 to 8")
    mats = {m.name for m in materials}
    for p in parts:
        if p.kind not in KINDS or p.material not in mats:
            raise AnyOKPError(f"part '{p.name}' of '{name}': unknown kind '{p.kind}' or material '{p.material}'")
    centres = np.array([p.pos for p in parts], float)
    ext = np.array([p.half_extents() for p in parts])
    lo, hi = (centres - ext).min(0), (centres + ext).max(0)
    shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    parts = [replace(p, pos=tuple(np.round(np.asarray(p.pos) + shift, 6).tolist())) for p in parts]  # micrometres
    centres = np.array([p.pos for p in parts])
    lo, hi = lo + shift, hi + shift
    masses = np.array([p.mass for p in parts])
    com = masses @ centres / masses.sum()
    footprint = float(max(np.linalg.norm(c[:2]) + np.linalg.norm(e[:2]) for c, e in zip(centres, ext)))

    gp = next((p for p in parts if p.name == grasp_part), None)
    if gp is None or gp.kind != "box" or not np.allclose(np.abs(gp.R[:, 2]), [0, 0, 1]):
        raise AnyOKPError(f"grasp part '{grasp_part}' of '{name}' must be a box with a horizontal top face")
    half_xy = (np.abs(gp.R) @ np.asarray(gp.size))[:2]
    target = com[:2] if grasp_xy is None else np.asarray(grasp_xy, float) + shift[:2]
    xy = np.clip(target, np.asarray(gp.pos[:2]) - half_xy + PAD_HALF, np.asarray(gp.pos[:2]) + half_xy - PAD_HALF)
    grasp = np.eye(4)
    grasp[:3, :3] = GRASP_R
    grasp[:3, 3] = np.round([xy[0], xy[1], gp.pos[2] + gp.size[2]], 6)
    lo_xy, hi_xy = np.asarray(gp.pos[:2]) - half_xy + PAD_HALF, np.asarray(gp.pos[:2]) + half_xy - PAD_HALF
    ends = [np.array([x, xy[1]]) for x in (lo_xy[0], hi_xy[0])] + [np.array([xy[0], y]) for y in (lo_xy[1], hi_xy[1])]
    ends = sorted((e for e in ends if np.linalg.norm(e - xy) >= ALT_GRASP_MIN_M), key=lambda e: -np.linalg.norm(e - xy))
    alternatives = []
    for e in ends:
        a = grasp.copy()
        a[:2, 3] = np.round(e, 6)
        alternatives.append(a)
    return ObjectModel(name=name, keypoint_names=[k for k, _ in keypoints],
                       keypoints_3d=np.round([np.asarray(v, float) + shift for _, v in keypoints], 6),
                       grasp_pose=grasp, approach_axis=grasp[:3, 2].copy(), size=np.round(hi - lo, 6),
                       footprint_radius=footprint, mass=round(float(masses.sum()), 6), parts=tuple(parts),
                       materials=tuple(materials), painter=painter, com=com, grasp_alternatives=tuple(alternatives),
                       crossing_x=None if crossing_x is None else round(float(crossing_x + shift[0]), 6))
