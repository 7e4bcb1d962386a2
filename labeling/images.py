"""Camera frames re-encoded at the training resolution."""

from __future__ import annotations

from collections.abc import Sequence

import cv2

from labeling.contract import decode_jpeg, fit_image


def reencode_jpeg(
    data: bytes,
    *,
    size: tuple[int, int],
    fit: str,
    quality: int,
    roi_px: Sequence[int] | None = None,
) -> bytes | None:
    """Decode a compressed frame (JPEG, or anything OpenCV reads), cut it to ``roi_px`` (if
    given) and fit it to ``size`` with :func:`labeling.contract.fit_image`, encode as baseline
    JPEG at ``quality``.

    Returns None when the bytes do not decode; raises ValueError when the region leaves too
    little of the frame. Deterministic: the same input, size and quality give the same bytes
    with the same libjpeg-turbo.
    """
    image = decode_jpeg(data)
    if image is None:
        return None
    ok, buf = cv2.imencode(
        ".jpg",
        fit_image(image, size=size, fit=fit, roi_px=roi_px),
        [cv2.IMWRITE_JPEG_QUALITY, quality],
    )
    return buf.tobytes() if ok else None
