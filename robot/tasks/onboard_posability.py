"""Whether an onboarded card can be posed: the first-order uncertainty of the pose the pick computes from the card's
keypoints, seen from the servo's close distance all around the object: the upright 3-DoF fit on the table at the
grasp, and the conditioning of the pose's rotation (a full 6-DoF fit from 1 px of keypoint noise), so a card whose
pose would be ambiguous is refused before anything is written, or asked a keypoint off the line it is weak about."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot.geometry.frames import look_at

#: Pixel noise of a detected keypoint (sigma, px) the upright fit's uncertainties are computed for.
SIGMA_PX = 2.0
#: Pixel noise (sigma, px) the rotation's conditioning is stated for: degrees of rotation per px of keypoint noise.
ROTATION_SIGMA_PX = 1.0
#: Elevations (deg) of the servo's views (robot.tasks.pbvs.PBVSConfig.view_candidates: 60-80 and the support view's).
ELEVATIONS_DEG = (55.0, 65.0, 75.0)
#: Azimuths tried all around the object: its yaw on the table is unknown.
N_AZIMUTHS = 12
#: Limits, calibrated on the six built-in cards (worst: upright 1.07 mm / 1.11 deg, rotation 3.5 deg at 1 px, the
#: screwdriver) against the hammer's four keypoints nearly on one line in one plane (face, head_logo, grip_top,
#: handle_end: rotation 14.0 deg at 1 px about the handle; upright 1.08 mm / 0.65 deg). See docs/method.md.
MAX_UPRIGHT_MM = 2.0
MAX_UPRIGHT_DEG = 2.0
MAX_ROTATION_DEG = 7.0


@dataclass
class Posability:
    """The pose uncertainties (1 sigma, worst view): upright fit position (mm) and yaw (deg) at the grasp (2 px),
    the 6-DoF rotation (deg, 1 px), the object axis it is least fixed about, and the direction from the keypoints'
    centroid where one more keypoint fixes it best; `problem` is '' for a card that passes."""

    upright_mm: float
    upright_deg: float
    rotation_deg: float
    weak_axis: np.ndarray
    add_direction: np.ndarray
    problem: str

    @property
    def ok(self) -> bool:
        """True when the card passes."""
        return not self.problem

    def to_json(self) -> dict:
        """The numbers for the onboarding report."""
        return {"upright_grasp_mm": round(self.upright_mm, 2), "upright_yaw_deg": round(self.upright_deg, 2),
                "rotation_deg_1px": round(self.rotation_deg, 2), "weak_axis": np.round(self.weak_axis, 3).tolist(),
                "add_direction": np.round(self.add_direction, 3).tolist(),
                "limits": {"upright_mm": MAX_UPRIGHT_MM, "upright_deg": MAX_UPRIGHT_DEG,
                           "rotation_deg_1px": MAX_ROTATION_DEG}, "ok": self.ok, "problem": self.problem}


def servo_distance(size: np.ndarray, K: np.ndarray, image_hw: tuple[int, int], fill: float = 0.55,
                   lo: float = 0.25, hi: float = 0.45) -> float:
    """Camera-to-object distance of the servo's looks (robot.tasks.pbvs.PBVSPicker.view_distance's rule)."""
    h, w = image_hw
    short_px, f = (h, K[1, 1]) if h <= w else (w, K[0, 0])
    d = float(np.max(size)) * f / (fill * short_px) + 0.5 * float(size[2])
    return float(np.clip(d, lo, hi))


def view_poses(centre: np.ndarray, distance: float, elevations_deg=ELEVATIONS_DEG,
               n_azimuths: int = N_AZIMUTHS) -> np.ndarray:
    """(V, 4, 4) T_object_camera looking at `centre` (object frame, z up) from `distance`, all around."""
    el, az = np.meshgrid(np.radians(elevations_deg), np.linspace(0, 2 * np.pi, n_azimuths, endpoint=False))
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
    return np.stack([look_at(centre + distance * d, centre) for d in dirs])


def information(kp3d: np.ndarray, K: np.ndarray, T_object_camera: np.ndarray) -> np.ndarray:
    """6x6 Gauss-Newton information J^T J (per px^2) of a pose perturbation in the object frame, parameters
    (rotation vector, translation), from the keypoints' pinhole projections."""
    T_co = np.linalg.inv(T_object_camera)
    R, t = T_co[:3, :3], T_co[:3, 3]
    P = kp3d @ R.T + t
    z = P[:, 2]
    du = np.zeros((len(P), 2, 3))
    du[:, 0, 0], du[:, 0, 2] = K[0, 0] / z, -K[0, 0] * P[:, 0] / z ** 2
    du[:, 1, 1], du[:, 1, 2] = K[1, 1] / z, -K[1, 1] * P[:, 1] / z ** 2
    x, y, zz = kp3d[:, 0], kp3d[:, 1], kp3d[:, 2]
    skew = np.zeros((len(P), 3, 3))  # d(X + w x X)/dw = -[X]x
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 0] = zz, -y, -zz
    skew[:, 1, 2], skew[:, 2, 0], skew[:, 2, 1] = x, y, -x
    dX = np.concatenate([skew, np.broadcast_to(np.eye(3), (len(P), 3, 3))], axis=2)
    J = (du @ R @ dX).reshape(-1, 6)
    return J.T @ J


def _grasp_map(g: np.ndarray) -> np.ndarray:
    """3x6: the grasp point's displacement from a (rotation vector, translation) perturbation (w x g + v)."""
    return np.concatenate([-np.array([[0, -g[2], g[1]], [g[2], 0, -g[0]], [-g[1], g[0], 0]]), np.eye(3)], axis=1)


def rotation_conditioning(kp3d: np.ndarray, K: np.ndarray, distance: float,
                          sigma_px: float = ROTATION_SIGMA_PX) -> tuple[float, np.ndarray]:
    """The 6-DoF pose's worst-view rotation uncertainty (deg, 1 sigma at `sigma_px`) from cameras all around at
    `distance`, and the axis (object frame, sign-normalised) it is least fixed about."""
    kp3d = np.asarray(kp3d, float)
    worst, axis = 0.0, np.array([1.0, 0.0, 0.0])
    for T in view_poses(kp3d.mean(axis=0), distance):
        H = information(kp3d, K, T)
        C = sigma_px ** 2 * np.linalg.inv(H + 1e-12 * np.trace(H) * np.eye(6))
        w, V = np.linalg.eigh(C[:3, :3])
        if np.degrees(np.sqrt(w[-1])) > worst:
            worst, axis = float(np.degrees(np.sqrt(w[-1]))), V[:, -1]
    return worst, axis * np.sign(axis[np.argmax(np.abs(axis))])


def add_direction(kp3d: np.ndarray, K: np.ndarray, distance: float, axis: np.ndarray, n: int = 12) -> np.ndarray:
    """The unit direction, across `axis` from the keypoints' centroid, where one more keypoint (as far out as the
    keypoints reach) lowers rotation_conditioning the most."""
    kp3d = np.asarray(kp3d, float)
    c = kp3d.mean(axis=0)
    u = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    reach = float(np.linalg.norm(kp3d - c, axis=1).max())
    dirs = [np.cos(a) * u + np.sin(a) * v for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]
    scores = [rotation_conditioning(np.vstack([kp3d, c + 0.5 * reach * d]), K, distance)[0] for d in dirs]
    return dirs[int(np.argmin(scores))]


def direction_words(d: np.ndarray) -> str:
    """A direction in the object frame (z up) as a user would look for it."""
    if abs(d[2]) >= 0.7:
        return "above the others (higher on the object)" if d[2] > 0 else "below the others (lower on the object)"
    xy = np.round(d[:2] / np.linalg.norm(d[:2]), 2).tolist()
    return f"to the side of them on the table (across the line, object direction x, y = {xy})"


def posability(kp3d: np.ndarray, grasp_point: np.ndarray, K: np.ndarray, distance: float,
               sigma_px: float = SIGMA_PX) -> Posability:
    """The worst-view uncertainties of the pick's upright fit (x, y, yaw on the table) at the grasp and the 6-DoF
    rotation's conditioning, for cameras around the object at the servo's `distance`; `problem` says what to add."""
    kp3d = np.asarray(kp3d, float)
    g = np.asarray(grasp_point, float)
    if len(kp3d) < 4:
        return Posability(np.inf, np.inf, np.inf, np.zeros(3), np.zeros(3), f"only {len(kp3d)} keypoints placed: "
                          "the pick needs at least 4; click more keypoints (or add views so a dropped one is confirmed)")
    up = [2, 3, 4]  # rotation about z, translation x, y: the pick's upright fit with the table's height known
    A = _grasp_map(g)
    worst_p = worst_y = 0.0
    for T in view_poses(kp3d.mean(axis=0), distance):
        H = information(kp3d, K, T)
        Hu = H[np.ix_(up, up)]
        Cu = sigma_px ** 2 * np.linalg.inv(Hu + 1e-12 * np.trace(Hu) * np.eye(3))
        Au = A[:2][:, up]
        worst_p = max(worst_p, 1000 * float(np.sqrt(np.linalg.eigvalsh(Au @ Cu @ Au.T).max())))
        worst_y = max(worst_y, float(np.degrees(np.sqrt(Cu[0, 0]))))
    rot, axis = rotation_conditioning(kp3d, K, distance)
    d = add_direction(kp3d, K, distance, axis) if rot > MAX_ROTATION_DEG else np.zeros(3)
    return Posability(worst_p, worst_y, rot, axis, d, _problem(kp3d, worst_p, worst_y, rot, axis, d))


def _problem(kp3d: np.ndarray, p_mm: float, y_deg: float, r_deg: float, axis: np.ndarray, d: np.ndarray) -> str:
    """'' within the limits, else what is wrong and which keypoints to add."""
    if p_mm <= MAX_UPRIGHT_MM and y_deg <= MAX_UPRIGHT_DEG and r_deg <= MAX_ROTATION_DEG:
        return ""
    c = kp3d - kp3d.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    layout = ("nearly on one line" if s[1] < 0.25 * s[0] else "nearly in one plane" if s[2] < 0.1 * s[0]
              else "too close together for the camera distance")
    if p_mm > MAX_UPRIGHT_MM or y_deg > MAX_UPRIGHT_DEG:
        what = f"the upright fit is uncertain by {p_mm:.1f} mm / {y_deg:.1f} deg at the grasp"
        where = "away from that " + ("line" if "line" in layout else "plane" if "plane" in layout else "group")
    else:
        what = (f"the pose's rotation about the object axis {np.round(axis, 2).tolist()} is uncertain by "
                f"{r_deg:.1f} deg per px of keypoint noise")
        where = f"well off that line (best {direction_words(d)})"
    return (f"the card cannot be posed reliably: its {len(kp3d)} keypoints lie {layout} ({what}; limits "
            f"{MAX_UPRIGHT_MM:.0f} mm / {MAX_UPRIGHT_DEG:.0f} deg upright, {MAX_ROTATION_DEG:.0f} deg per px rotation); "
            f"click at least one more keypoint {where} (or add views so a dropped keypoint is confirmed)")


def card_posability(card: dict, camera) -> Posability:
    """`posability` of a card dict (card_dict's fields) for a camera (CameraInfo: K, width, height)."""
    kp = np.asarray(card["keypoints_3d"], float)
    d = servo_distance(np.asarray(card["size"], float), camera.K, (camera.height, camera.width))
    return posability(kp, np.asarray(card["grasp"]["position"], float), camera.K, d)
