"""Eye-in-hand calibration: move the robot around a board, take its pose per view, solve AX = XB for T_flange_camera.

`python -m calib.handeye --backend sim|rtde [--robot-ip IP] --board SPEC --camera-file camera.yaml --out handeye.yaml
 [--dry-run] [--views N] [--save-images DIR]`, or `--views-dir DIR` to solve again from saved views (no robot).
Methods: OpenCV's Tsai, Park and Daniilidis, plus `reprojection` (X and the board pose refined together on the
corners' reprojection error, started from the best closed-form X). Residual (how they are ranked): with X solved,
each view gives the board in the base frame, T_base_board_i = T_base_tool_i X T_camera_board_i; the board is fixed,
so these should agree. We report the spread of the board corners over views (RMS distance to their mean, mm; the
ranking number), of the board origin (mm) and of its orientation (RMS angle to the mean rotation, deg).
"""
from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from anyokp.cli_io import add_json_argument, check_json_argument, emit_result, log, progress, run_cli
from anyokp.errors import AnyOKPError
from anyokp.fileio import atomic_write_yaml, check_output_path

from .boards import BoardDetector, BoardSpec, board_pose, parse_board_spec
from .view_plan import IKFunction, pink_ik, plan_camera_views

METHODS = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
           "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}


@dataclass
class HandEyeSolution:
    """One method's T_flange_camera and its residuals over the views (see module doc)."""

    method: str
    T_flange_camera: np.ndarray
    board_spread_mm: float
    translation_spread_mm: float
    rotation_spread_deg: float

    def residuals(self) -> dict:
        """Residuals as plain floats for the file and the report."""
        return {"board_spread_mm": round(self.board_spread_mm, 4),
                "translation_spread_mm": round(self.translation_spread_mm, 4),
                "rotation_spread_deg": round(self.rotation_spread_deg, 4)}


@dataclass
class BoardView:
    """One calibration view: the flange pose (base frame), the board pose seen by the camera, and fit quality."""

    T_base_tool: np.ndarray
    T_camera_board: np.ndarray
    reproj_px: float
    n_corners: int
    image: np.ndarray | None = None
    image_points: np.ndarray | None = None  # (N, 2) detected corners, for the reprojection refinement
    object_points: np.ndarray | None = None  # (N, 3) their board-frame points


def _mean_rotation(Rs: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(Rs.sum(axis=0))
    return U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt


def hand_eye_residual(X: np.ndarray, T_base_tool: Sequence[np.ndarray], T_camera_board: Sequence[np.ndarray],
                      points: np.ndarray) -> tuple[float, float, float]:
    """Spread of the board over views given X: corners (mm), origin (mm), orientation (deg) — module doc."""
    B = np.stack([A @ X @ C for A, C in zip(T_base_tool, T_camera_board)])
    pts = np.einsum("nij,kj->nki", B[:, :3, :3], points) + B[:, None, :3, 3]
    corner = np.sqrt(np.mean(np.sum((pts - pts.mean(axis=0)) ** 2, axis=2)))
    trans = np.sqrt(np.mean(np.sum((B[:, :3, 3] - B[:, :3, 3].mean(axis=0)) ** 2, axis=1)))
    Rm = _mean_rotation(B[:, :3, :3])
    ang = Rotation.from_matrix(np.einsum("ij,njk->nik", Rm.T, B[:, :3, :3])).magnitude()
    return 1000 * float(corner), 1000 * float(trans), float(np.degrees(np.sqrt(np.mean(ang ** 2))))


def check_rotation_diversity(T_base_tool: Sequence[np.ndarray], min_angle_deg: float = 5.0,
                             min_axis_ratio: float = 0.2) -> None:
    """Refuse view sets whose relative rotations are too small or all about one axis (AX = XB is then degenerate).

    The axes of all pairwise relative rotations larger than `min_angle_deg` are stacked; the second singular
    value over the first must reach `min_axis_ratio` (rotations about at least two distinct axes).
    """
    Rs = np.stack([np.asarray(T)[:3, :3] for T in T_base_tool])
    if len(Rs) < 3:
        raise AnyOKPError(f"only {len(Rs)} views: hand-eye calibration needs at least 3 (use 10 or more)")
    i, j = np.triu_indices(len(Rs), 1)
    rv = Rotation.from_matrix(np.einsum("nji,njk->nik", Rs[i], Rs[j])).as_rotvec()
    ang = np.linalg.norm(rv, axis=1)
    keep = ang > np.radians(min_angle_deg)
    if keep.sum() < 2:
        raise AnyOKPError(f"the views differ by less than {min_angle_deg} deg in rotation: "
                          "tilt the tool about two different axes between views")
    s = np.linalg.svd(rv[keep] / ang[keep, None], compute_uv=False)
    if s[1] / s[0] < min_axis_ratio:
        raise AnyOKPError("all view rotations are about one axis: hand-eye calibration needs rotations about "
                          "at least two axes (tilt the tool both ways)")


def solve_hand_eye(views: Sequence[BoardView], points: np.ndarray,
                   methods: Sequence[str] = ("tsai", "park", "daniilidis")) -> list[HandEyeSolution]:
    """Eye-in-hand AX = XB with cv2.calibrateHandEye for each method, best (lowest board spread) first."""
    A = [v.T_base_tool for v in views]
    C = [v.T_camera_board for v in views]
    check_rotation_diversity(A)
    sols = []
    for name in methods:
        if name not in METHODS:
            raise AnyOKPError(f"unknown hand-eye method '{name}': use {', '.join(METHODS)}")
        R, t = cv2.calibrateHandEye([a[:3, :3] for a in A], [a[:3, 3] for a in A],
                                    [c[:3, :3] for c in C], [c[:3, 3] for c in C], method=METHODS[name])
        X = np.eye(4)
        X[:3, :3], X[:3, 3] = R, np.ravel(t)
        if not np.isfinite(X).all():
            continue
        sols.append(HandEyeSolution(name, X, *hand_eye_residual(X, A, C, points)))
    if not sols:
        raise AnyOKPError("every hand-eye method failed on these views: take more varied views")
    return sorted(sols, key=lambda s: s.board_spread_mm)


def _vec_to_T(v: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_rotvec(v[:3]).as_matrix(), v[3:]
    return T


def _T_to_vec(T: np.ndarray) -> np.ndarray:
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def refine_reprojection(views: Sequence[BoardView], X0: np.ndarray, K: np.ndarray, dist: np.ndarray,
                        points: np.ndarray) -> HandEyeSolution:
    """Jointly refine X and the fixed board pose in base by minimising the corners' reprojection error over all
    views (robot poses taken as exact), started from a closed-form X; returned as method 'reprojection'."""
    from scipy.optimize import least_squares

    if any(v.image_points is None for v in views):
        raise AnyOKPError("the reprojection refinement needs the detected corners of every view")
    A_inv = [np.linalg.inv(v.T_base_tool) for v in views]
    B0 = np.mean([v.T_base_tool @ X0 @ v.T_camera_board for v in views], axis=0)
    B0[:3, :3] = _mean_rotation(np.stack([(v.T_base_tool @ X0 @ v.T_camera_board)[:3, :3] for v in views]))
    K, dist = np.asarray(K, float), np.asarray(dist, float).ravel()

    def residuals(p: np.ndarray) -> np.ndarray:
        X_inv, B = np.linalg.inv(_vec_to_T(p[:6])), _vec_to_T(p[6:])
        out = []
        for Ai, v in zip(A_inv, views):
            C = X_inv @ Ai @ B
            proj, _ = cv2.projectPoints(v.object_points, cv2.Rodrigues(C[:3, :3])[0], C[:3, 3], K, dist)
            out.append((proj.reshape(-1, 2) - v.image_points).ravel())
        return np.concatenate(out)

    res = least_squares(residuals, np.concatenate([_T_to_vec(X0), _T_to_vec(B0)]), method="lm", x_scale="jac")
    X = _vec_to_T(res.x[:6])
    A = [v.T_base_tool for v in views]
    return HandEyeSolution("reprojection", X, *hand_eye_residual(X, A, [v.T_camera_board for v in views], points))


def calibrate_hand_eye(views: Sequence[BoardView], K: np.ndarray, dist: np.ndarray,
                       points: np.ndarray) -> list[HandEyeSolution]:
    """Tsai, Park, Daniilidis and the reprojection refinement of the best of them, lowest board spread first."""
    sols = solve_hand_eye(views, points)
    if all(v.image_points is not None for v in views):
        sols.append(refine_reprojection(views, sols[0].T_flange_camera, K, dist, points))
    return sorted(sols, key=lambda s: s.board_spread_mm)


def quat_pose(T: np.ndarray) -> dict:
    """A pose as the file form: position, quaternion (x, y, z, w) and the 4x4 matrix."""
    return {"position": [float(v) for v in T[:3, 3]],
            "quaternion": [float(v) for v in Rotation.from_matrix(T[:3, :3]).as_quat()],
            "matrix": np.asarray(T, float).tolist()}


def write_handeye_file(path: str | os.PathLike, solutions: Sequence[HandEyeSolution], n_views: int,
                       board: str, camera_file: str | None = None) -> Path:
    """Write the best solution's T_flange_camera with its residuals, and all methods side by side (YAML)."""
    best = solutions[0]
    doc = {"T_flange_camera": quat_pose(best.T_flange_camera), "method": best.method,
           "residuals": best.residuals(), "n_views": int(n_views), "board": board, "camera_file": camera_file,
           "methods": {s.method: {**quat_pose(s.T_flange_camera), "residuals": s.residuals()} for s in solutions}}
    return atomic_write_yaml(path, doc)


def format_solutions(solutions: Sequence[HandEyeSolution]) -> str:
    """Methods side by side: residuals and the translation of T_flange_camera."""
    lines = [f"{'method':<11} {'board mm':>9} {'origin mm':>9} {'rot deg':>8}   position (m)"]
    for s in solutions:
        p = ", ".join(f"{v:+.4f}" for v in s.T_flange_camera[:3, 3])
        lines.append(f"{s.method:<11} {s.board_spread_mm:9.3f} {s.translation_spread_mm:9.3f} "
                     f"{s.rotation_spread_deg:8.3f}   [{p}]")
    lines.append(f"best: {solutions[0].method}")
    return "\n".join(lines)


@dataclass
class CollectConfig:
    """How the views are taken: how many, from how far (None: the start view's distance), cap and roll spread."""

    n_views: int = 16
    distance: float | None = None
    cap_deg: float = 28.0
    roll_deg: float = 20.0
    bootstrap_deg: float = 10.0
    speed: float = 0.6
    accel: float = 1.0
    min_corners: int = 12
    max_reproj_px: float = 1.5
    return_to_start: bool = True


def _about_point(R: np.ndarray, c: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, c - R @ c
    return T


class ViewCollector:
    """Drives a backend through board views: a few small tilts around the start view give a first X, which then
    aims the camera at the board from a spherical cap (`plan_camera_views`). Every view is detected and kept or
    skipped with a printed reason."""

    def __init__(self, backend, spec: BoardSpec, K: np.ndarray, dist: np.ndarray, ik: IKFunction,
                 X_guess: np.ndarray | None = None, config: CollectConfig | None = None,
                 log: Callable[[str], None] = log, recording=None):
        self.backend, self.spec, self.ik, self.log = backend, spec, ik, log
        self.recording = recording  # robot.io.recording.RobotRecording (--record / --foxglove) or None
        self.K, self.dist = np.asarray(K, float), np.asarray(dist, float).ravel()
        self.X = np.eye(4) if X_guess is None else np.asarray(X_guess, float)
        self.config = config or CollectConfig()
        self.detector = BoardDetector(spec)
        self.views: list[BoardView] = []
        self.skipped: list[str] = []
        self.dry_run = False
        self.planned: list[np.ndarray] = []
        self.q_plan: np.ndarray | None = None
        self.bar = None  # the tqdm bar of a run (one tick per visited view)

    def observe(self, keep_image: bool = False) -> BoardView | None:
        """Detect the board in the current frame; a view with too few corners or a poor PnP fit gives None."""
        rgb = self.backend.camera_frame()
        det = self.detector.detect(rgb)
        n = 0 if det is None else len(det.ids)
        if self.recording is not None:
            self.recording.look(rgb, [] if det is None else [f"corner {int(i)}" for i in det.ids],
                                np.zeros((0, 2)) if det is None else det.image_points, "board corners")
        if n < self.config.min_corners:
            self.skipped.append(f"{n} board corners (need {self.config.min_corners})")
            return None
        T, err = board_pose(det, self.K, self.dist)
        if err > self.config.max_reproj_px:
            self.skipped.append(f"board reprojection error {err:.2f} px")
            return None
        return BoardView(self.backend.tcp_pose(), T, err, n, rgb if keep_image else None,
                         det.image_points, det.object_points)

    def _board_in_base(self) -> np.ndarray:
        B = np.stack([v.T_base_tool @ self.X @ v.T_camera_board for v in self.views])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = _mean_rotation(B[:, :3, :3]), B[:, :3, 3].mean(axis=0)
        return T

    def _visit(self, T_board_camera: np.ndarray, T_base_board: np.ndarray, keep_images: bool) -> bool:
        if self.bar is not None:
            self.bar.update(1)
        T_tool = T_base_board @ T_board_camera @ np.linalg.inv(self.X)
        q = self.ik(self.q_plan if self.dry_run else self.backend.joint_positions(), T_tool)
        if q is None:
            self.skipped.append("view pose unreachable")
            self.log(f"  view {len(self.views) + len(self.skipped)}: skipped (unreachable)")
            return False
        from robot.errors import SafetyError

        try:
            self.backend.move_joints(q, self.config.speed, self.config.accel)
        except SafetyError as e:  # refused before anything moved: try the next view
            self.skipped.append(f"refused by the safety limits ({e})")
            self.log(f"  view {len(self.views) + len(self.skipped)}: skipped ({self.skipped[-1]})")
            return False
        if self.dry_run:
            self.q_plan = q
            self.planned.append(q)
            return True
        v = self.observe(keep_images)
        if v is None:
            self.log(f"  view {len(self.views) + len(self.skipped)}: skipped ({self.skipped[-1]})")
            return False
        self.views.append(v)
        self.log(f"  view {len(self.views) + len(self.skipped)}: {v.n_corners} corners, "
                 f"reprojection {v.reproj_px:.2f} px")
        return True

    def _first_estimate(self) -> None:
        try:
            first = solve_hand_eye(self.views, self.spec.object_points())[0]
        except AnyOKPError as e:
            self.log(f"first estimate failed ({e}); aiming with the initial guess")
            return
        self.X = first.T_flange_camera
        self.log(f"first estimate from {len(self.views)} views ({first.method}): "
                 f"board spread {first.board_spread_mm:.2f} mm")

    def run(self, keep_images: bool = False, dry_run: bool = False) -> list[BoardView]:
        """Collect the views (the robot ends back at its start joints unless config says otherwise).

        With `dry_run` only the start view is taken; every planned move (aimed with the initial guess of X) is
        sent to the backend, which is expected to print rather than move (robot.backends.safety.DryRunBackend), and the
        joint targets are kept in `planned`.
        """
        cfg = self.config
        q_start = self.backend.joint_positions()
        self.dry_run, self.q_plan = dry_run, q_start.copy()
        self.bar = progress(total=cfg.n_views, desc="hand-eye views", unit="view")
        self.bar.update(1)
        v0 = self.observe(keep_images)
        if v0 is None:
            self.bar.close()
            raise AnyOKPError(f"the camera does not see the board at the start pose ({self.skipped[-1]}): "
                              "move the robot so the whole board is in view, then start again")
        self.views.append(v0)
        center = self.spec.center
        T_board_cam0 = np.linalg.inv(v0.T_camera_board)
        distance = cfg.distance or float(np.linalg.norm(T_board_cam0[:3, 3] - center))
        self.log(f"start view: {v0.n_corners} corners, board at {distance:.3f} m")
        try:
            a = np.radians(cfg.bootstrap_deg)
            ax, ay, az = (T_board_cam0[:3, i] for i in range(3))
            tilts = [Rotation.from_rotvec(r).as_matrix() for r in
                     (a * ax, a * ay, 2 * a * az, -a * (ax + ay) / np.sqrt(2))]
            T_base_board = self._board_in_base()
            for R in tilts:
                self._visit(_about_point(R, center) @ T_board_cam0, T_base_board, keep_images)
            if not dry_run:
                self._first_estimate()
            T_base_board = self._board_in_base()
            n_left = cfg.n_views - len(self.views) - (len(self.planned) if dry_run else 0)
            for T_bc in plan_camera_views(center, max(3, n_left), distance,
                                          cfg.cap_deg, cfg.roll_deg, down=T_board_cam0[:3, 1]):
                self._visit(T_bc, T_base_board, keep_images)
        finally:
            self.bar.close()
            self.bar = None
            if cfg.return_to_start:
                self.backend.move_joints(q_start, cfg.speed, cfg.accel)
        return self.views


def save_views(folder: str | os.PathLike, views: Sequence[BoardView], board: str) -> Path:
    """Write each view's image (view_000.png ...) and `views.yaml` (board spec, flange pose per image) into a folder
    that must be new or empty; `calib.intrinsics --images` reads the images, `--views-dir` redoes the hand-eye."""
    from anyokp.fileio import atomic_write_image

    d = Path(folder)
    if d.exists() and (not d.is_dir() or any(d.iterdir())):
        raise AnyOKPError(f"'{d}' exists and is not an empty folder: choose a new --save-images folder")
    if not d.parent.is_dir():
        raise AnyOKPError(f"folder '{d.parent}' does not exist: create it first")
    if any(v.image is None for v in views):
        raise AnyOKPError("views were collected without their images: collect with keep_images=True")
    d.mkdir(exist_ok=True)
    entries = []
    for i, v in enumerate(views):
        name = f"view_{i:03d}.png"
        atomic_write_image(d / name, v.image)
        entries.append({"image": name, "T_base_tool": quat_pose(v.T_base_tool)})
    return atomic_write_yaml(d / "views.yaml", {"board": board, "views": entries})


def load_views(folder: str | os.PathLike, spec: BoardSpec, K: np.ndarray, dist: np.ndarray,
               min_corners: int = 12, log: Callable[[str], None] = log) -> list[BoardView]:
    """Views saved by `save_views`, re-detected and posed with the given intrinsics (views without a board skipped)."""
    import yaml

    from anyokp.imageio import load_rgb

    d = Path(folder)
    index = d / "views.yaml"
    if not index.is_file():
        raise AnyOKPError(f"'{index}' not found: --views-dir takes a folder written by --save-images")
    try:
        doc = yaml.safe_load(index.read_bytes().decode("utf-8")) or {}
    except (yaml.YAMLError, UnicodeDecodeError, RecursionError) as e:
        raise AnyOKPError(f"'{index}' is not valid YAML ({type(e).__name__}): write it again with --save-images") \
            from None
    entries = doc.get("views") if isinstance(doc, dict) else None
    if not isinstance(entries, list) or not entries:
        raise AnyOKPError(f"'{index}' lists no views")
    detector, views = BoardDetector(spec), []
    for e in progress(entries, desc="saved views", unit="view"):
        try:
            T = np.asarray(e["T_base_tool"]["matrix"], float)
            name = e["image"]
        except (KeyError, TypeError, ValueError, OverflowError):
            raise AnyOKPError(f"'{index}': each view needs 'image' and 'T_base_tool.matrix' (4x4 numbers)") from None
        if not isinstance(name, str) or not name or "\x00" in name or Path(name).name != name:
            raise AnyOKPError(f"'{index}': image {name!r} is not a file name in the views folder")
        if T.shape != (4, 4) or not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]):
            raise AnyOKPError(f"'{index}': T_base_tool of {name} is not a 4x4 rigid transform")
        rgb = load_rgb(d / name)
        det = detector.detect(rgb)
        if det is None or len(det.ids) < min_corners:
            log(f"  {name}: skipped ({0 if det is None else len(det.ids)} corners)")
            continue
        C, err = board_pose(det, K, dist)
        views.append(BoardView(T, C, err, len(det.ids), rgb, det.image_points, det.object_points))
    return views


def _rtde_backend(args, limits):
    """(backend, camera, robot model) of a real robot: robot.yaml's robot_model and --robot-model must agree."""
    from robot.backends.rtde import RTDEConfig, open_rtde_backend
    from robot.io.camera import load_camera_file, open_camera

    if not args.robot_ip:
        raise AnyOKPError("--backend rtde needs --robot-ip")
    if args.camera is None:
        raise AnyOKPError("--backend rtde needs --camera SOURCE (the wrist camera: index, file or URL)")
    info = load_camera_file(args.camera_file)
    config = (RTDEConfig.from_yaml(args.robot_config, robot_ip=args.robot_ip) if args.robot_config
              else RTDEConfig(args.robot_ip))
    config.apply_robot_model(args.robot_model)
    if args.check:
        from robot.io.preflight import require_preflight

        require_preflight(config, args.camera, args.camera_file, log)
    camera = open_camera(args.camera)
    try:
        backend = open_rtde_backend(config, limits=limits, dry_run=args.dry_run, camera=camera, camera_info=info)
    except BaseException:
        camera.close()
        raise
    return backend, camera, config.robot_model


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry: collect board views with the robot (or read saved ones), solve and write the hand-eye file."""
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless sim: offscreen EGL, before anything loads MuJoCo
    from robot.arms.ur_models import add_robot_model_arg, resolve_robot_model
    from robot.errors import RobotError

    from .sim_views import DEFAULT_SIM_BOARD

    ap = argparse.ArgumentParser(prog="python -m calib.handeye", description=__doc__.splitlines()[0])
    ap.add_argument("--backend", choices=["sim", "rtde"], help="robot to move (omit with --views-dir)")
    ap.add_argument("--robot-ip")
    ap.add_argument("--robot-config", help="rtde: YAML of RTDEConfig fields (frequency, tcp offset, gripper I/O)")
    ap.add_argument("--camera", help="rtde: wrist camera source (index, video file or URL)")
    ap.add_argument("--board", help=f"board spec (sim default {DEFAULT_SIM_BOARD})")
    ap.add_argument("--camera-file", help="intrinsics (calib.intrinsics output); sim default: the renderer's")
    ap.add_argument("--out", help="hand-eye YAML to write")
    ap.add_argument("--views", type=int, default=16, help="number of views to take")
    ap.add_argument("--distance", type=float, default=0.4, help="m, camera to board (sim start and the views)")
    ap.add_argument("--cap-deg", type=float, default=28.0, help="half-angle of the cone of view directions")
    ap.add_argument("--nominal-handeye", help="a hand-eye file with a rough T_flange_camera to aim the first views")
    ap.add_argument("--safety-file", help="rtde: SafetyLimits YAML (default robot.safety's UR5 limits)")
    ap.add_argument("--dry-run", action="store_true", help="plan and print the moves, send none, write nothing")
    from robot.io.preflight import add_check_arg, check_check_arg

    add_check_arg(ap)
    ap.add_argument("--save-images", help="new folder for the view images + flange poses (for calib.intrinsics)")
    ap.add_argument("--views-dir", help="solve from a --save-images folder instead of moving a robot")
    ap.add_argument("--seed", type=int, default=0, help="sim scene seed")
    add_robot_model_arg(ap)
    add_json_argument(ap, "the solution (all methods, residuals)")
    from anyokp.recording.cli import add_record_args, check_record_args, close_recording, open_recorder

    add_record_args(ap)
    args = ap.parse_args(argv)
    backend = camera = rec = recording = None

    def body() -> int:
        nonlocal backend, camera, rec, recording
        check_json_argument(args)
        check_record_args(args)
        if args.views_dir and (args.record or args.foxglove is not None):
            raise AnyOKPError("--record/--foxglove record a robot's views: use them with --backend, not --views-dir")
        check_check_arg(args)
        if (args.backend is None) == (args.views_dir is None):
            raise AnyOKPError("give either --backend sim|rtde or --views-dir DIR")
        if args.board is None and args.backend != "sim":
            raise AnyOKPError("--board is required (e.g. charuco:7x5:0.03:0.022:DICT_5X5_100)")
        spec = parse_board_spec(args.board or DEFAULT_SIM_BOARD)
        if spec.kind != "charuco":
            raise AnyOKPError("hand-eye needs a ChArUco board: a chessboard's corner order flips under rotation")
        if not args.dry_run:
            if not args.out:
                raise AnyOKPError("--out is required (the hand-eye YAML to write)")
            check_output_path(args.out)
        if args.save_images and Path(args.save_images).exists() and any(Path(args.save_images).iterdir()):
            raise AnyOKPError(f"'{args.save_images}' is not empty: choose a new --save-images folder")
        if args.camera_file is None and args.backend != "sim":
            raise AnyOKPError("--camera-file is required (write one with python -m calib.intrinsics)")
        X_guess = None
        if args.nominal_handeye:
            from robot.io.cards import load_handeye_file

            X_guess = load_handeye_file(args.nominal_handeye)

        if args.views_dir:
            from robot.io.camera import load_camera_file

            info = load_camera_file(args.camera_file)
            views = load_views(args.views_dir, spec, info.K, info.dist)
        else:
            from robot.backends.safety import DryRunBackend, SafeBackend, SafetyLimits

            limits = SafetyLimits.from_yaml(args.safety_file) if args.safety_file else None
            if args.backend == "sim":
                from .sim_views import start_sim_robot

                ik = pink_ik(resolve_robot_model(args.robot_model))
                sim, _ = start_sim_robot(spec, args.seed, args.distance, ik, resolve_robot_model(args.robot_model))
                # the same wrappers as on hardware: limits on every move, nothing sent in a dry run
                backend = SafeBackend(DryRunBackend(sim, fk=sim.kin.fk) if args.dry_run else sim, limits, fk=sim.kin.fk)
            else:
                backend, camera, model = _rtde_backend(args, limits)
                ik = pink_ik(model)
            if args.camera_file:
                from robot.io.camera import load_camera_file

                info = load_camera_file(args.camera_file)
            else:
                info = backend.camera_info()
            from robot.backends.safety import install_signal_handlers

            rec = open_recorder(args, log, {"command": "calib.handeye", "backend": args.backend})
            if rec is not None:
                from robot.io.recording import RobotRecording
                from robot.motion.kinematics import build_kinematics

                recording = RobotRecording(rec)
                model = resolve_robot_model(args.robot_model) if args.backend == "sim" else model
                recording.start(backend, build_kinematics(model), info, X_guess)  # the guess until solved
                if args.backend == "sim":
                    sim.frame_hook = recording.frame
            config = CollectConfig(n_views=args.views, distance=args.distance, cap_deg=args.cap_deg)
            collector = ViewCollector(backend, spec, info.K, info.dist, ik, X_guess, config, recording=recording)
            with install_signal_handlers(backend):
                views = collector.run(keep_images=bool(args.save_images), dry_run=args.dry_run)
            if args.dry_run:
                log(f"dry run: {len(collector.planned)} view moves planned (+ the return), none sent; "
                    "nothing written")
                emit_result({"dry_run": True, "planned_views": len(collector.planned),
                             "planned_joints": collector.planned}, args.json)
                return 0
            if args.save_images:
                save_views(args.save_images, views, str(spec))
                log(f"wrote {len(views)} views to {args.save_images}")
        log(f"{len(views)} views")
        sols = calibrate_hand_eye(views, info.K, info.dist, spec.object_points())
        log(format_solutions(sols))
        write_handeye_file(args.out, sols, len(views), str(spec), args.camera_file)
        log(f"wrote {args.out}")
        result = {"handeye_file": str(args.out), "method": sols[0].method, "n_views": len(views),
                  "T_flange_camera": quat_pose(sols[0].T_flange_camera), "residuals": sols[0].residuals(),
                  "methods": {s.method: {**quat_pose(s.T_flange_camera), "residuals": s.residuals()}
                              for s in sols}}
        if recording is not None:
            X = sols[0].T_flange_camera
            B = [v.T_base_tool @ X @ v.T_camera_board for v in views]
            T_base_board = np.eye(4)
            T_base_board[:3, :3], T_base_board[:3, 3] = _mean_rotation(np.stack(B)[:, :3, :3]), np.mean(B, 0)[:3, 3]
            recording.handeye(X, T_base_board)
            result.update(close_recording(rec, recording, result, log))
            rec = None
        emit_result(result, args.json)
        return 0

    try:
        from robot.errors import RobotFault

        return run_cli(body, (RobotError,), cell_errors=(RobotFault,))
    finally:
        if rec is not None:  # stopped early: kept when the robot was recorded
            rec.close(keep=recording is not None)
        if backend is not None:
            backend.close()
        if camera is not None:
            camera.close()


if __name__ == "__main__":
    sys.exit(main())
