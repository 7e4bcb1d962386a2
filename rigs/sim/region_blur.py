"""The defocus of the region around the cup, redone each frame only where the drawing changed.

While the cup and the jaws stand still (a hold, a fill), what changes from one frame to the next
in that region is the water's surface band and the jet; the rest of the drawn region is the same
pixels. The trial's defocus (a small Gaussian, radius 1 or 2 px) of a pixel depends only on the
drawn pixels within that radius, so the blurred region of the last frame is kept and only the
boxes around what moved (this frame's and the last one's, grown by the blur's reach) are blurred
again, each from a window a radius larger still: the same numbers as blurring the whole region
(OpenCV's 8-bit Gaussian is computed per pixel from its neighbourhood, the region's own border
reflected), for a fraction of the pixels.
"""

from __future__ import annotations

import cv2
import numpy as np

from rigs.sim.scene import DEFOCUS_MIN_PX

Box = tuple[int, int, int, int]
"""``(x0, y0, x1, y1)``: pixel columns ``x0 <= x < x1`` and rows ``y0 <= y < y1``."""

MARGIN_PX = 3
"""Growth of a moving primitive's box: its anti-aliased edge (1 px), the glint line drawn one
pixel above the contact line (1 px) and the rounding of fixed-point coordinates (1 px)."""


def defocus(img: np.ndarray, sigma_px: float, motion_px: int) -> None:
    """The trial's defocus (as on the static scene) and vertical motion blur, in place."""
    if sigma_px > DEFOCUS_MIN_PX:
        ksize = 3 if sigma_px < 0.8 else 5
        cv2.GaussianBlur(img, (ksize, ksize), sigma_px, dst=img)
    if motion_px >= 2:
        cv2.blur(img, (1, motion_px), dst=img)


def union(a: Box | None, b: Box | None) -> Box | None:
    if a is None:
        return b
    if b is None:
        return a
    return (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))


class RegionBlur:
    """Blurs the drawn region of each frame, reusing the last frame's result where nothing
    moved. ``incremental = False`` always blurs the whole region (the reference)."""

    def __init__(self, sigma_px: float) -> None:
        self.sigma_px = sigma_px
        self.radius = 0 if sigma_px <= DEFOCUS_MIN_PX else (1 if sigma_px < 0.8 else 2)
        self.incremental = True
        self._key: tuple[object, ...] | None = None
        self._boxes: list[Box | None] = []
        self._out: np.ndarray | None = None

    def apply(
        self,
        drawn: np.ndarray,
        motion_px: int,
        key: tuple[object, ...] | None,
        boxes: list[Box | None],
    ) -> np.ndarray:
        """The blurred region of ``drawn`` (not modified).

        ``key`` names everything else the drawing depends on (None: unknown, blur it all);
        ``boxes`` are this frame's boxes of the moving primitives (pixels of the region), one
        per kind, in the same order each frame. Reuse needs the same key as the last frame and
        no motion blur (which reaches further)."""
        out = self._out
        h, w = drawn.shape[:2]
        reuse = (
            self.incremental
            and key is not None
            and key == self._key
            and motion_px < 2
            and out is not None
            and out.shape == drawn.shape
            and len(boxes) == len(self._boxes)
        )
        self._key = key
        prev, self._boxes = self._boxes, boxes
        if not reuse or out is None:
            if self.radius == 0 and motion_px < 2:
                self._out = drawn
                return drawn
            out = drawn.copy()
            defocus(out, self.sigma_px, motion_px)
            self._out = out
            return out
        if self.radius == 0:
            self._out = drawn
            return drawn
        r = self.radius
        k = 2 * r + 1
        for box in (union(a, b) for a, b in zip(boxes, prev, strict=True)):
            if box is None:
                continue
            # the pixels whose blur may change, and the window their blur reads
            ox0, oy0 = max(0, box[0] - MARGIN_PX - r), max(0, box[1] - MARGIN_PX - r)
            ox1, oy1 = min(w, box[2] + MARGIN_PX + r), min(h, box[3] + MARGIN_PX + r)
            if ox1 <= ox0 or oy1 <= oy0:
                continue
            wx0, wy0 = max(0, ox0 - r), max(0, oy0 - r)
            wx1, wy1 = min(w, ox1 + r), min(h, oy1 + r)
            window = cv2.GaussianBlur(drawn[wy0:wy1, wx0:wx1], (k, k), self.sigma_px)
            out[oy0:oy1, ox0:ox1] = window[oy0 - wy0 : oy1 - wy0, ox0 - wx0 : ox1 - wx0]
        return out
