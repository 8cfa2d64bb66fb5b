"""Calibration boards: parse a spec string, draw the board image, detect its corners in a photo.

Spec strings (the CLIs' `--board`):
  `charuco:COLSxROWS:SQUARE:MARKER:DICT`  e.g. `charuco:7x5:0.03:0.022:DICT_5X5_100` (squares, metres, cv2.aruco dictionary)
  `chessboard:COLSxROWS:SQUARE`          e.g. `chessboard:9x6:0.025` (inner corners, metres)
Board frame (both kinds): origin at the pattern's top-left outer corner as printed, x to the right along the
columns, y down along the rows, z = x cross y into the board; corners lie at z = 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from anyokp.errors import AnyOKPError

_ARUCO_DICTS = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
_SPEC_HELP = ("expected 'charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT' (e.g. charuco:7x5:0.03:0.022:DICT_5X5_100) "
              "or 'chessboard:COLSxROWS:SQUARE_M' (inner corners, e.g. chessboard:9x6:0.025)")


@dataclass(frozen=True)
class BoardSpec:
    """A planar calibration target; `cols` x `rows` are squares for ChArUco, inner corners for a chessboard."""

    kind: str
    cols: int
    rows: int
    square: float
    marker: float | None = None
    dictionary: str | None = None

    def __str__(self) -> str:
        if self.kind == "charuco":
            return f"charuco:{self.cols}x{self.rows}:{self.square:g}:{self.marker:g}:{self.dictionary}"
        return f"chessboard:{self.cols}x{self.rows}:{self.square:g}"

    @property
    def squares(self) -> tuple[int, int]:
        """Number of squares (columns, rows) of the printed pattern."""
        return (self.cols, self.rows) if self.kind == "charuco" else (self.cols + 1, self.rows + 1)

    @property
    def size_m(self) -> tuple[float, float]:
        """Printed pattern extent (width, height) in metres, without margin."""
        sx, sy = self.squares
        return sx * self.square, sy * self.square

    @property
    def center(self) -> np.ndarray:
        """Centre of the pattern in the board frame (3,)."""
        w, h = self.size_m
        return np.array([w / 2, h / 2, 0.0])

    def object_points(self) -> np.ndarray:
        """All inner corners in the board frame (N, 3), in corner-id order (row-major)."""
        if self.kind == "charuco":
            return np.asarray(self.charuco_board().getChessboardCorners(), np.float64).reshape(-1, 3)
        ii, jj = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        xy = (np.stack([ii.ravel(), jj.ravel()], 1) + 1.0) * self.square
        return np.hstack([xy, np.zeros((len(xy), 1))])

    def charuco_board(self) -> "cv2.aruco.CharucoBoard":
        """The OpenCV board object (ChArUco specs only)."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square, self.marker, d)


def parse_board_spec(text: str) -> BoardSpec:
    """Parse a `--board` spec string into a `BoardSpec`; anything malformed is an `AnyOKPError` saying the format."""
    parts = str(text).strip().split(":")
    kind = parts[0].lower()
    if kind not in ("charuco", "chessboard") or len(parts) != (5 if kind == "charuco" else 3):
        raise AnyOKPError(f"board spec '{text}' not understood: {_SPEC_HELP}")
    try:
        cols, rows = (int(v) for v in parts[1].lower().split("x"))
        square = float(parts[2])
        marker = float(parts[3]) if kind == "charuco" else None
    except ValueError:
        raise AnyOKPError(f"board spec '{text}' has a bad number: {_SPEC_HELP}") from None
    if kind == "charuco":
        dictionary = parts[4].upper()
        if dictionary not in _ARUCO_DICTS:
            raise AnyOKPError(f"board spec '{text}': unknown dictionary '{parts[4]}', use one of {', '.join(_ARUCO_DICTS)}")
        if cols < 3 or rows < 3:
            raise AnyOKPError(f"board spec '{text}': a ChArUco board needs at least 3x3 squares")
        if not 0 < marker < square:
            raise AnyOKPError(f"board spec '{text}': the marker size must be positive and smaller than the square size")
        n_markers = cols * rows // 2
        dict_size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)).bytesList.shape[0]
        if n_markers > dict_size:
            raise AnyOKPError(f"board spec '{text}': {n_markers} markers do not fit dictionary {dictionary} "
                              f"({dict_size} markers): use a larger dictionary")
    else:
        dictionary = None
        if cols < 3 or rows < 3:
            raise AnyOKPError(f"board spec '{text}': a chessboard needs at least 3x3 inner corners")
    if not 0 < square < 1.0:
        raise AnyOKPError(f"board spec '{text}': the square size {square} must be in metres, between 0 and 1")
    return BoardSpec(kind, cols, rows, square, marker, dictionary)


@dataclass
class BoardImage:
    """A printable/texture image of a board: `rgb` covers `size_m` (w, h) metres, the pattern starts at `margin_m`."""

    rgb: np.ndarray
    size_m: tuple[float, float]
    margin_m: float

    @property
    def T_image_board(self) -> np.ndarray:
        """Board frame in the image's metric frame (origin at the image's top-left, x right, y down, z into it)."""
        T = np.eye(4)
        T[:2, 3] = self.margin_m
        return T


def board_image(spec: BoardSpec, px_per_square: int = 80, margin_squares: float = 0.5) -> BoardImage:
    """Draw the board (white margin around the pattern) at `px_per_square` pixels per square, as RGB uint8."""
    if px_per_square < 20:
        raise AnyOKPError(f"px_per_square={px_per_square} is too small to draw markers: use at least 20")
    sx, sy = spec.squares
    margin = int(round(margin_squares * px_per_square))
    if spec.kind == "charuco":
        gray = spec.charuco_board().generateImage((sx * px_per_square, sy * px_per_square), marginSize=0, borderBits=1)
    else:
        ii, jj = np.meshgrid(np.arange(sx * px_per_square) // px_per_square, np.arange(sy * px_per_square) // px_per_square)
        gray = np.where((ii + jj) % 2 == 0, 0, 255).astype(np.uint8)
    gray = cv2.copyMakeBorder(gray, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
    m_per_px = spec.square / px_per_square
    rgb = np.repeat(gray[..., None], 3, axis=2)
    return BoardImage(rgb, (rgb.shape[1] * m_per_px, rgb.shape[0] * m_per_px), margin * m_per_px)


@dataclass
class BoardDetection:
    """Corners found in one image: pixel coordinates, their board-frame points and corner ids."""

    image_points: np.ndarray  # (N, 2) float64
    object_points: np.ndarray  # (N, 3) float64
    ids: np.ndarray  # (N,) int


class BoardDetector:
    """Detects one board spec in RGB images (reuse it across images: it builds the OpenCV detector once)."""

    def __init__(self, spec: BoardSpec):
        self.spec = spec
        self._all_points = spec.object_points()
        if spec.kind == "charuco":
            params = cv2.aruco.DetectorParameters()
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
            self._charuco = cv2.aruco.CharucoDetector(spec.charuco_board(), cv2.aruco.CharucoParameters(), params)

    def detect(self, rgb: np.ndarray) -> BoardDetection | None:
        """The board's corners in an HxWx3 uint8 RGB image, or None when the board is not found."""
        gray = cv2.cvtColor(np.asarray(rgb), cv2.COLOR_RGB2GRAY)
        if self.spec.kind == "charuco":
            corners, ids, _, _ = self._charuco.detectBoard(gray)
            if ids is None or len(ids) == 0:
                return None
            ids = ids.ravel().astype(int)
            pts = corners.reshape(-1, 2).astype(np.float64)
        else:
            size = (self.spec.cols, self.spec.rows)
            found, corners = cv2.findChessboardCornersSB(gray, size, flags=cv2.CALIB_CB_ACCURACY)
            if not found:
                return None
            pts = corners.reshape(-1, 2).astype(np.float64)
            ids = np.arange(len(pts))
        return BoardDetection(pts, self._all_points[ids], ids)


def detect_board(spec: BoardSpec, rgb: np.ndarray) -> BoardDetection | None:
    """One-off detection of `spec` in an RGB image (see `BoardDetector` for many images)."""
    return BoardDetector(spec).detect(rgb)


def board_pose(det: BoardDetection, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, float]:
    """Board pose in the camera frame (T_camera_board 4x4) from its corners, and the RMS reprojection error in px."""
    if len(det.ids) < 4:
        raise AnyOKPError(f"only {len(det.ids)} board corners: at least 4 are needed for a pose")
    obj, img = det.object_points, det.image_points
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise AnyOKPError("solvePnP found no board pose: the corners are degenerate (colinear?)")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return T, err


def warp_board_view(image: BoardImage, K: np.ndarray, T_camera_board: np.ndarray, width: int, height: int,
                    background: np.ndarray | None = None) -> np.ndarray:
    """Exact pinhole view of a flat board image (a homography warp) over a background: synthetic test views."""
    px = image.rgb.shape[1] / image.size_m[0]
    T_cam_img = np.asarray(T_camera_board, float) @ np.linalg.inv(image.T_image_board)
    # texel (i, j) centre is at ((i + 0.5) / px, (j + 0.5) / px) metres in the image frame
    A = np.array([[1 / px, 0, 0.5 / px], [0, 1 / px, 0.5 / px], [0, 0, 1.0]])
    H = np.asarray(K, float) @ T_cam_img[:3][:, [0, 1, 3]] @ A
    if background is None:
        background = np.full((height, width, 3), 110, np.uint8)
    out = np.array(background, np.uint8, copy=True)
    cv2.warpPerspective(image.rgb, H, (width, height), dst=out, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
    return out
