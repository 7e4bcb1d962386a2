"""Frame decoding (labeling/contract.py): simplejpeg for JPEG, the same pixels as OpenCV."""

from __future__ import annotations

import cv2
import numpy as np

from labeling.contract import decode_jpeg
from schemas import topics
from tests.support.sim import Recording


def _frames(rec: Recording) -> list[bytes]:
    return [bytes(m.data) for _t, m in rec.of(topics.CAMERA)]


def test_camera_frames_decode_to_opencvs_pixels_bit_for_bit(short_sim_trial: Recording) -> None:
    frames = _frames(short_sim_trial)
    assert len(frames) > 10
    for data in frames[:: max(1, len(frames) // 12)]:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        ours = decode_jpeg(data)
        assert ours is not None and ours.dtype == np.uint8
        np.testing.assert_array_equal(ours, bgr)
        np.testing.assert_array_equal(decode_jpeg(memoryview(data), channels="RGB"), bgr[..., ::-1])


def test_what_simplejpeg_refuses_goes_to_opencv(short_sim_trial: Recording) -> None:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    png = cv2.imencode(".png", image)[1].tobytes()
    np.testing.assert_array_equal(decode_jpeg(png), image)  # another format: read as before
    np.testing.assert_array_equal(decode_jpeg(png, channels="RGB"), image[..., ::-1])
    truncated = _frames(short_sim_trial)[0][:20_000]
    assert cv2.imdecode(np.frombuffer(truncated, np.uint8), cv2.IMREAD_COLOR) is None
    for junk in (b"", b"not an image", b"\xff\xd8\xff\xe0 damaged header", truncated):
        assert decode_jpeg(junk) is None  # as OpenCV: no frame rather than a partial one
