"""The MJPEG board's full-chroma JPEG (4:4:4, the virtual UR's wrist camera): colour edges survive the round trip,
where the default 4:2:0 smears them."""
from __future__ import annotations

import cv2
import numpy as np

from anyokp.mjpeg import FrameBoard


def _round_trip(board: FrameBoard, rgb: np.ndarray) -> np.ndarray:
    board.publish(rgb)
    _, jpeg = board.wait_frame(0, 1.0)
    return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def test_full_chroma_keeps_colour_edges():
    rgb = np.zeros((64, 64, 3), np.uint8)
    rgb[:, 1::2, 0] = 255  # one-pixel red / black columns: a chroma edge at every pixel
    rgb[1::2, :, 1] = 200
    err420 = np.abs(_round_trip(FrameBoard(100), rgb).astype(int) - rgb).max()
    err444 = np.abs(_round_trip(FrameBoard(100, full_chroma=True), rgb).astype(int) - rgb).max()
    assert err444 <= 8 < err420, (err444, err420)


def test_the_sim_camera_through_the_streams_jpeg_sees_what_a_stream_client_decodes():
    """jpeg_round_trip is the board's own encoding, decoded: the same pixels a client of the board gets; the sim
    backend's frames go through it with --camera-jpeg (bench.rtde_picks compares the two paths on them)."""
    from anyokp.mjpeg import jpeg_round_trip

    rng = np.random.default_rng(1)
    rgb = cv2.GaussianBlur((rng.random((48, 64, 3)) * 255).astype(np.uint8), (5, 5), 1.5)
    assert np.array_equal(jpeg_round_trip(rgb, 100), _round_trip(FrameBoard(100, full_chroma=True), rgb))
    assert 0 < np.abs(jpeg_round_trip(rgb, 100).astype(int) - rgb).mean() < 1.0
    assert np.abs(jpeg_round_trip(rgb, 30).astype(int) - rgb).mean() > np.abs(jpeg_round_trip(rgb, 100).astype(int)
                                                                                - rgb).mean()
