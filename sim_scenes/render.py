"""Offscreen RGB / depth / instance segmentation of a Scene, and ground-truth 2D keypoints with visibility
(out of frame, behind the camera, or hidden behind any body by a depth test against the rendered depth)."""
from __future__ import annotations

from typing import Any, Protocol

import mujoco
import numpy as np

from anyokp.errors import AnyOKPError


class Scene(Protocol):
    """What rendering needs of a scene (sim_scenes.scene.Scene): the model and data, the instances' geoms, cameras
    and keypoints; named here so this module does not import the scene builder, which renders with it."""

    model: mujoco.MjModel
    data: mujoco.MjData
    instances: list
    geom_instance: np.ndarray

    def _camera_id(self, camera: str) -> int: ...
    def camera_K(self, camera: str, width: int, height: int) -> np.ndarray: ...
    def camera_pose(self, camera: str) -> np.ndarray: ...
    def target_indices(self) -> list[int]: ...
    def keypoints_world(self, i: int) -> np.ndarray: ...
    def instance_object(self, i: int) -> Any: ...


class Renderer:
    """One MuJoCo offscreen renderer for a scene (re-use it: creating one costs far more than a frame)."""

    def __init__(self, scene: Scene, width: int = 640, height: int = 480):
        gw, gh = int(scene.model.vis.global_.offwidth), int(scene.model.vis.global_.offheight)
        if not (8 <= width <= gw and 8 <= height <= gh):
            raise AnyOKPError(f"render size {width}x{height} not supported: use at most {gw}x{gh} (and at least 8x8)")
        self.scene = scene
        self.width, self.height = int(width), int(height)
        self._r = mujoco.Renderer(scene.model, self.height, self.width)
        self._opt = mujoco.MjvOption()
        self._opt.sitegroup[:] = 0  # never draw sites (the TCP marker)

    def _update(self, camera: str) -> None:
        self.scene._camera_id(camera)
        self._r.update_scene(self.scene.data, camera=camera, scene_option=self._opt)

    def rgb(self, camera: str) -> np.ndarray:
        """HxWx3 uint8 colour image from a named camera."""
        self._update(camera)
        return self._r.render().copy()

    def depth(self, camera: str) -> np.ndarray:
        """HxW float32 depth in metres along the camera's optical axis."""
        self._update(camera)
        self._r.enable_depth_rendering()
        try:
            d = self._r.render().astype(np.float32, copy=True)
        finally:
            self._r.disable_depth_rendering()
        return d

    def segmentation(self, camera: str) -> np.ndarray:
        """HxW int32 map of instance indices (scene.instances order), -1 on everything else."""
        self._update(camera)
        self._r.enable_segmentation_rendering()
        try:
            seg = self._r.render()
        finally:
            self._r.disable_segmentation_rendering()
        objid, objtype = seg[..., 0], seg[..., 1]
        is_geom = (objtype == int(mujoco.mjtObj.mjOBJ_GEOM)) & (objid >= 0)
        out = np.full(objid.shape, -1, np.int32)
        out[is_geom] = self.scene.geom_instance[objid[is_geom]]
        return out

    def close(self) -> None:
        """Free the GL context."""
        if self._r is not None:
            self._r.close()
            self._r = None

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def project_points(points_world: np.ndarray, T_world_camera: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of (N, 3) world points: (N, 2) pixel coordinates and (N,) depths along the optical axis."""
    T = np.asarray(T_world_camera, float)
    Xc = (np.asarray(points_world, float) - T[:3, 3]) @ T[:3, :3]
    z = Xc[:, 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    uv = (Xc[:, :2] / zs[:, None]) * np.diag(K)[:2] + np.asarray(K)[:2, 2]
    return uv, z


#: How far (m) the surface a pixel shows may lie from a keypoint's depth for that pixel to see the keypoint: the
#: depth's change across a pixel on a steep face and keypoints 1-2 mm under a round surface (a hose's bend).
SEEN_TOL_M = 0.006


def _window(uv: np.ndarray, z: np.ndarray, depth: np.ndarray, seg: np.ndarray | None, instance: int | None,
            window: int, znear: float) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(N,) in the image and in front of the camera; the depths (N, P) of the pixels within `window` of each point;
    which of them show instance `instance` (N, P), or None without a segmentation."""
    h, w = depth.shape
    inside = (z > znear) & (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
    ui = np.clip(np.rint(uv[:, 0]).astype(int), 0, w - 1)
    vi = np.clip(np.rint(uv[:, 1]).astype(int), 0, h - 1)
    offs = np.arange(-window, window + 1)
    uu = np.clip(ui[:, None, None] + offs[None, None, :], 0, w - 1)
    vv = np.clip(vi[:, None, None] + offs[None, :, None], 0, h - 1)
    own = None if seg is None or instance is None else seg[vv, uu].reshape(len(z), -1) == instance
    return inside, depth[vv, uu].reshape(len(z), -1), own


def visibility(uv: np.ndarray, z: np.ndarray, depth: np.ndarray, seg: np.ndarray | None = None,
               instance: int | None = None, seen_tol: float = SEEN_TOL_M, window: int = 1,
               znear: float = 0.01, under_surface: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: in the image, in front of the camera and seen: some pixel within `window` shows a surface (given
    the segmentation, instance `instance`'s own) within `seen_tol` of the point's depth, plus `under_surface` (N,)
    for points inside the body (a ball's centre; m under its surface). So a mark, corner or tip on the surface is
    visible where a person could mark it in the image: not behind another body, nor on a face turned away from
    the camera (a looser "hidden by at most 3 cm of its own object" rule counted the back of a box as visible)."""
    inside, d, own = _window(uv, z, depth, seg, instance, window, znear)
    tol = seen_tol + (0.0 if under_surface is None else np.maximum(np.asarray(under_surface, float), 0.0))
    seen = np.abs(d - z[:, None]) <= np.broadcast_to(tol, z.shape)[:, None]
    if own is not None:
        seen &= own
    return inside & seen.any(axis=1)


def lenient_visibility(uv: np.ndarray, z: np.ndarray, depth: np.ndarray, seg: np.ndarray | None = None,
                       instance: int | None = None, tol: float = 0.012, self_tol: float = 0.03, window: int = 1,
                       znear: float = 0.01) -> np.ndarray:
    """(N,) bool, the rule before `visibility`: in the image, in front of the camera and some pixel within `window`
    sees no surface nearer than the point's depth minus `tol`, or sees the point's own instance at most `self_tol`
    nearer. It also admits marks on faces turned away from the camera; it stays only for what was built and
    measured on it (`project_keypoints(strict=False)`): the canonical support view each scene seed's layout is
    turned by, the sim pick's built-in support labels and the tracking sequences (sequence format 2)."""
    inside, d, own = _window(uv, z, depth, seg, instance, window, znear)
    clear = (d >= (z - tol)[:, None]).any(axis=1)
    if own is not None:
        clear |= (own & (d >= (z - self_tol)[:, None])).any(axis=1)
    return inside & clear


def on_visible_surface(uv: np.ndarray, z: np.ndarray, depth: np.ndarray, tol: float = 0.003) -> np.ndarray:
    """(N,) bool: the pixel under each point shows the point itself (rendered depth within `tol` of its own): what a
    user sees and can click. `visibility` also admits points a little behind the object's own surface (a handle's
    centre line), which a 2D detection may find but a click on the image cannot mean."""
    h, w = depth.shape
    inside = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
    ui = np.clip(np.rint(uv[:, 0]).astype(int), 0, w - 1)
    vi = np.clip(np.rint(uv[:, 1]).astype(int), 0, h - 1)
    return inside & (np.abs(depth[vi, ui] - z) <= tol)


def _back_project(u: np.ndarray, v: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    z = depth[v, u]
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)


def surface_normals(uv: np.ndarray, depth: np.ndarray, K: np.ndarray, r: int = 2) -> np.ndarray:
    """(N, 3) unit normals (camera frame, turned towards the camera) of the rendered surface at each pixel, from the
    depth map's back-projection with +-r px central differences."""
    h, w = depth.shape
    u = np.clip(np.rint(uv[:, 0]).astype(int), r, w - 1 - r)
    v = np.clip(np.rint(uv[:, 1]).astype(int), r, h - 1 - r)
    K = np.asarray(K, float)
    n = np.cross(_back_project(u + r, v, depth, K) - _back_project(u - r, v, depth, K),
                 _back_project(u, v + r, depth, K) - _back_project(u, v - r, depth, K))
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    towards = (n * _back_project(u, v, depth, K)).sum(-1) > 0  # a normal pointing away from the camera is flipped
    return np.where(towards[:, None], -n, n)


def incidence_deg(uv: np.ndarray, depth: np.ndarray, K: np.ndarray, r: int = 2) -> np.ndarray:
    """(N,) angle between the viewing ray and the rendered surface's normal at each pixel (`surface_normals`): near
    90 deg the surface is seen edge-on."""
    h, w = depth.shape
    u = np.clip(np.rint(uv[:, 0]).astype(int), r, w - 1 - r)
    v = np.clip(np.rint(uv[:, 1]).astype(int), r, h - 1 - r)
    ray = _back_project(u, v, depth, np.asarray(K, float))
    cos = np.abs((surface_normals(uv, depth, K, r) * ray).sum(-1)) / np.maximum(np.linalg.norm(ray, axis=-1), 1e-12)
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def project_keypoints(scene: Scene, camera: str, width: int = 640, height: int = 480,
                      renderer: Renderer | None = None, seen_tol: float = SEEN_TOL_M, window: int = 1,
                      strict: bool = True) -> list[dict]:
    """Ground-truth keypoints of every target instance seen from a camera:
    [{"instance": i, "uv": (K, 2), "visible": (K,) bool, "depth": (K,)}, ...]; `visible` by `visibility`, or with
    strict=False by `lenient_visibility` (see there where it is still used)."""
    own = renderer is None
    r = Renderer(scene, width, height) if own else renderer
    if (r.width, r.height) != (width, height):
        raise AnyOKPError(f"renderer is {r.width}x{r.height} but keypoints were asked for {width}x{height}: use one size")
    try:
        depth = r.depth(camera)
        seg = r.segmentation(camera)
    finally:
        if own:
            r.close()
    K = scene.camera_K(camera, width, height)
    T = scene.camera_pose(camera)
    out = []
    for i in scene.target_indices():
        uv, z = project_points(scene.keypoints_world(i), T, K)
        if strict:
            under = np.maximum(-scene.instance_object(i).keypoint_surface_distance(), 0.0)
            vis = visibility(uv, z, depth, seg, i, seen_tol, window, under_surface=under)
        else:
            vis = lenient_visibility(uv, z, depth, seg, i, window=window)
        out.append({"instance": i, "uv": uv, "visible": vis, "depth": z})
    return out
