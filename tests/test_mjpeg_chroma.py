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


def test_lossless_stream_reaches_an_opencv_url_client_bit_exact():
    """The virtual UR's default camera stream: lossless JPEG over multipart HTTP, read by the camera-by-URL path
    (OpenCV's FFmpeg), gives back exactly the rendered pixels, and a republished frame is not encoded again."""
    import time

    from anyokp.mjpeg import LOSSLESS, MJPEGServer, jpeg_round_trip
    from robot.io.camera import CameraSource

    rng = np.random.default_rng(2)
    rgb = cv2.resize((rng.random((30, 40, 3)) * 255).astype(np.uint8), (160, 120), interpolation=cv2.INTER_CUBIC)
    assert np.array_equal(jpeg_round_trip(rgb, LOSSLESS), rgb)
    with MJPEGServer(0, "127.0.0.1", quality=LOSSLESS) as srv:
        srv.publish(rgb)
        seq, first = srv.board.wait_frame(0, 1.0)
        srv.republish()
        seq2, again = srv.board.wait_frame(seq, 1.0)
        assert seq2 == seq + 1 and again is first
        cam = CameraSource(srv.url.rstrip("/") + "/stream.mjpg", read_timeout_s=5.0)
        try:
            for _ in range(3):
                srv.republish()
                time.sleep(0.1)
            assert np.array_equal(cam.read(), rgb)
        finally:
            srv.close()  # the reader's blocked read returns, then the camera closes at once
            cam.close()


def test_stream_quality_is_1_to_100_or_lossless():
    import pytest

    from anyokp.errors import AnyOKPError
    from anyokp.mjpeg import LOSSLESS, parse_quality

    assert parse_quality("Lossless") == LOSSLESS and parse_quality("95") == 95
    for bad in ("0", "101", "high", ""):
        with pytest.raises(AnyOKPError, match="give 1-100 or 'lossless'"):
            parse_quality(bad)
