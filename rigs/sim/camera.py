"""The simulated camera: a pinhole view of the world, drawn with OpenCV, JPEG-encoded.

Everything dynamic is projected from the 3D state: the cup's pose and squeezed shape, the
liquid's tilted free surface cut by the wall, the meniscus, the jaws and the pump's stream.
Nothing is painted from the volume number. The static scene (``rigs.sim.scene``) is drawn
once per trial; per frame only the region around the cup and gripper is redrawn. Per-frame
nuisances: camera shake (a shifted crop), exposure wander, sensor noise (a shifted crop of a
per-trial noise field), motion blur while the cup moves, JPEG compression. Per-trial nuisances:
lighting level and direction, white balance, camera pose offset, defocus, JPEG quality and the
layout and colours of the clutter.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from rigs.sim.camera_points import STREAM_POINTS, FramePoints
from rigs.sim.config import SimConfig
from rigs.sim.region_blur import Box, RegionBlur, defocus
from rigs.sim.scene import (
    FACE_IDX,
    N_THETA,
    PAD,
    PEDESTAL,
    Pinhole,
    draw_scene,
    lambert,
    light_direction,
    look_at,
    small_rotation,
    visible_faces,
)
from rigs.sim.world import World

_NOISE_PAD = 16
_CHROMA_NOISE = 0.3
"""Per-channel noise relative to the noise common to all channels."""
_GAIN_STEP = 0.005
"""Exposure wander is applied to the static canvas in steps of this gain (cached canvases)."""
_GAIN_STEPS_MAX = 16
_SHIFT = 2
"""Fractional bits of the drawing coordinates (sub-pixel, anti-aliased)."""
_ONE_ROW = np.array([0, 1 << _SHIFT], np.int32)
"""One pixel down, in fixed-point coordinates."""


def _sp(a: np.ndarray) -> np.ndarray:
    """Fixed-point pixel coordinates (already scaled by 2**_SHIFT) as an OpenCV polygon."""
    return a.reshape(-1, 1, 2)


def _px_box(pts: np.ndarray) -> Box:
    """The pixel box holding fixed-point points."""
    x, y, bw, bh = cv2.boundingRect(pts)
    return (x >> _SHIFT, y >> _SHIFT, ((x + bw - 1) >> _SHIFT) + 1, ((y + bh - 1) >> _SHIFT) + 1)


def _blend(
    img: np.ndarray, polygons: list[tuple[np.ndarray, tuple[float, float, float]]], alpha: float
) -> Box:
    """Alpha-blend filled polygons (fixed-point coordinates) into ``img``, working only inside
    their bounding box (the polygons drawn there with OpenCV's offset, the same pixels as
    shifted coordinates); returns that box."""
    pts = np.concatenate([p for p, _c in polygons]) if len(polygons) > 1 else polygons[0][0]
    bx, by, bw, bh = cv2.boundingRect(pts)
    h, w = img.shape[:2]
    x0 = max(0, bx >> _SHIFT)
    y0 = max(0, by >> _SHIFT)
    x1 = min(w, ((bx + bw - 1) >> _SHIFT) + 2)
    y1 = min(h, ((by + bh - 1) >> _SHIFT) + 2)
    if x1 <= x0 or y1 <= y0:
        return (x0, y0, x1, y1)
    region = img[y0:y1, x0:x1]
    overlay = region.copy()
    offset = (-(x0 << _SHIFT), -(y0 << _SHIFT))
    for poly, colour in polygons:
        cv2.fillPoly(overlay, [_sp(poly)], colour, cv2.LINE_AA, _SHIFT, offset)
    cv2.addWeighted(overlay, alpha, region, 1.0 - alpha, 0.0, region)
    return (x0, y0, x1, y1)


class CameraRenderer:
    """Renders and encodes the frames of one trial from its world."""

    def __init__(
        self, cfg: SimConfig, world: World, rng: np.random.Generator, scene_rng: np.random.Generator
    ) -> None:
        cam = cfg.camera
        self.cfg = cfg
        self.cam = cam
        self.world = world
        self.rng = rng
        self.w, self.h = cam.width, cam.height
        fx = (cam.width / 2) / math.tan(math.radians(cam.hfov_deg) / 2)
        nominal = np.array(cam.position_mm, dtype=float) * 1e-3
        pos = nominal + rng.normal(0.0, cam.pose_offset_sd_mm * 1e-3, 3)
        rot = small_rotation(rng, math.radians(cam.pose_offset_sd_deg)) @ look_at(
            nominal, np.array(cam.look_at_mm, dtype=float) * 1e-3
        )
        self.pin = Pinhole(fx, cam.width / 2 - 0.5, cam.height / 2 - 0.5, rot, pos)
        self.exposure = float(np.exp(rng.normal(0.0, cam.exposure_sd_frac)))
        self.white_balance = np.exp(rng.normal(0.0, cam.white_balance_sd_frac, 3))
        self.light_azimuth = float(rng.uniform(0.0, 2 * math.pi))
        self.defocus = float(rng.uniform(0.0, cam.defocus_max_sigma_px))
        self.quality = int(rng.integers(cam.jpeg_quality_min, cam.jpeg_quality_max + 1))
        spec_idx = int(rng.integers(N_THETA // 2 + 3, N_THETA - 3))
        # the jet's wobble has its own stream, so pumping leaves the frame nuisances unchanged
        self._pts = FramePoints(
            cfg, world, spec_idx, np.random.default_rng(int(rng.integers(2**63)))
        )
        self._tone_k = tuple(float(v) for v in self.white_balance * self.exposure)
        self.sharp, blurred = draw_scene(
            cfg,
            self.pin,
            tone=self.white_balance * self.exposure,
            light_azimuth=self.light_azimuth,
            defocus_px=self.defocus,
            rng=scene_rng,
        )
        self._canvases: dict[int, np.ndarray] = {0: blurred}
        # sensor noise after the camera's own processing: mostly luma, chroma noise suppressed
        shape = (self.h + 2 * _NOISE_PAD, self.w + 2 * _NOISE_PAD)
        luma = rng.standard_normal((*shape, 1), dtype=np.float32)
        chroma = rng.standard_normal((*shape, 3), dtype=np.float32)
        noise = (luma + _CHROMA_NOISE * chroma) * (cam.noise_sd_dn / math.hypot(1.0, _CHROMA_NOISE))
        self.noise = np.clip(np.round(noise + PEDESTAL), 0, 255).astype(np.uint8)
        self._frame = np.empty((self.h, self.w, 3), np.uint8)
        self._flicker = 0.0
        self._frame_dt = 1.0 / cam.fps
        self._shade = lambert(light_direction(self.light_azimuth))
        liq = cfg.liquid
        self._col = {
            "cup": self._tone(cam.cup_color_bgr),
            "edge": self._tone(cam.cup_color_bgr, 0.72),
            "rim": self._tone((245, 247, 250)),
            "spec": self._tone((250, 250, 252), 1.05),
            "liquid": self._tone(liq.color_bgr),
            "surface": self._tone(liq.color_bgr, 1.25),
            "stream": self._tone(liq.color_bgr, 1.1),
            "level": self._tone(liq.color_bgr, 0.55),
            "glint": self._tone((235, 240, 245), 0.95),
        }
        dark = (45.0, 45.0, 48.0)
        self._palm_cols = [self._tone(dark, float(s)) for s in self._shade]
        self._finger_col = self._tone(dark, 1.25 * float(self._shade[1]))
        self._eye = (float(pos[0]), float(pos[1]), float(pos[2]))
        fwd = rot[2]
        self._eye_axis = (
            self._eye[0],
            float(fwd[0]),
            self._eye[1],
            float(fwd[1]),
            self._eye[2],
            float(fwd[2]),
        )
        self._roi_key: tuple[object, ...] | None = None
        self._prefix_key: tuple[object, ...] | None = None
        self._prefix = np.empty((0, 0, 3), np.uint8)
        self._prefix_gen = 0
        self._region_blur = RegionBlur(self.defocus)
        self._roi = np.empty((0, 0, 3), np.uint8)
        self.frames = 0

    def _tone(
        self, bgr: tuple[float, float, float] | tuple[int, int, int], shade: float = 1.0
    ) -> tuple[float, float, float]:
        k = self._tone_k
        return (
            min(255.0, max(0.0, bgr[0] * k[0] * shade - PEDESTAL)),
            min(255.0, max(0.0, bgr[1] * k[1] * shade - PEDESTAL)),
            min(255.0, max(0.0, bgr[2] * k[2] * shade - PEDESTAL)),
        )

    def _canvas(self, step: int) -> np.ndarray:
        canvas = self._canvases.get(step)
        if canvas is None:
            canvas = cv2.convertScaleAbs(self._canvases[0], alpha=1.0 + step * _GAIN_STEP)
            self._canvases[step] = canvas
        return canvas

    # -- per frame ---------------------------------------------------------------------------

    def render(self) -> np.ndarray:
        """The current frame (BGR uint8) from the world's present state; reused buffer."""
        cam = self.cam
        world = self.world
        rng = self.rng
        t = world.t

        # per-frame nuisances: shake, exposure wander, noise crop
        moving = world.arm.moving(t) or world.slide_speed_m_s > 1e-3
        sd = cam.jitter_px * (3.0 if moving else 1.0)
        lim = min(cam.jitter_max_px, PAD)
        sx = min(max(round(float(rng.normal(0.0, sd))), -lim), lim)
        sy = min(max(round(float(rng.normal(0.0, sd))), -lim), lim)
        ny = int(rng.integers(0, 2 * _NOISE_PAD))
        nx = int(rng.integers(0, 2 * _NOISE_PAD))
        a = self._frame_dt
        self._flicker += -self._flicker * a + cam.flicker_frac * math.sqrt(2 * a) * float(
            rng.standard_normal()
        )
        gstep = min(max(round(self._flicker / _GAIN_STEP), -_GAIN_STEPS_MAX), _GAIN_STEPS_MAX)
        gain = 1.0 + gstep * _GAIN_STEP
        h, w = self.h, self.w
        noise = self.noise[ny : ny + h, nx : nx + w]
        frame = self._frame
        cv2.add(self._canvas(gstep)[PAD - sy : PAD - sy + h, PAD - sx : PAD - sx + w], noise, frame)

        # 3D points of everything dynamic, projected in one call
        pts = self._pts
        o, zs, has_stream = pts.fill(world)
        px = self.pin.project(pts.buf[:o])
        px[:, 0] += sx
        px[:, 1] += sy

        # region of interest around the cup and gripper; the stream above it gets its own
        n_roi = o - (STREAM_POINTS if has_stream else 0)
        body = px[:n_roi]
        x0 = max(0, math.floor(body[:, 0].min()) - 4)
        y0 = max(0, math.floor(body[:, 1].min()) - 4)
        x1 = min(w, math.ceil(body[:, 0].max()) + 5)
        y1 = min(h, math.ceil(body[:, 1].max()) + 5)
        cx, cy, cz = world.cup_x_m, world.cup_y_m, world.cup_z_m
        ez = self._eye_axis
        depth = max((cx - ez[0]) * ez[1] + (cy - ez[2]) * ez[3] + (cz - ez[4]) * ez[5], 0.05)
        blur_px = round(abs(world.cup_vz) * self.pin.fx / depth * cam.exposure_time_s)
        if has_stream:
            self._draw_stream_above(frame, px[n_roi:o], y0, sx, sy, gain, noise)
        if x1 > x0 and y1 > y0:
            rel = px[:o] - (x0, y0)
            rel *= 1 << _SHIFT
            fixed = np.rint(rel, out=rel).astype(np.int32)
            key = (x0 - sx, y0 - sy, x1 - x0, y1 - y0, blur_px, fixed.tobytes())
            if key != self._roi_key:
                self._roi = self._draw_roi(
                    fixed, zs, x0 - sx, y0 - sy, x1 - x0, y1 - y0, has_stream, blur_px
                )
                self._roi_key = key
            cv2.scaleAdd(self._roi, gain, noise[y0:y1, x0:x1], frame[y0:y1, x0:x1])
        self.frames += 1
        return frame

    def _draw_roi(
        self,
        px: np.ndarray,
        zs: np.ndarray | None,
        cx0: int,
        cy0: int,
        width: int,
        height: int,
        has_stream: bool,
        blur_px: int,
    ) -> np.ndarray:
        """Draw the cup, liquid and gripper over the sharp scene; ``px`` are fixed-point pixel
        coordinates relative to the region's corner, whose canvas position is (cx0, cy0), in
        the layout of :class:`FramePoints`."""
        pts = self._pts
        col = self._col
        # the scene, the palm and the cup's body change only when the cup or the jaws move
        prefix_key = (cx0, cy0, width, height, px[: pts.n_body].tobytes())
        if prefix_key != self._prefix_key:
            prefix = np.ascontiguousarray(
                self.sharp[PAD + cy0 : PAD + cy0 + height, PAD + cx0 : PAD + cx0 + width]
            )
            palm = pts.boxes[0]
            self._draw_box(prefix, pts.buf[palm], px[palm], self._palm_cols)
            _blend(prefix, [(px[pts.body_idx], col["cup"])], self.cam.cup_opacity)
            self._prefix, self._prefix_key = prefix, prefix_key
            self._prefix_gen += 1
        roi = self._prefix.copy()

        front = None
        layers: list[tuple[np.ndarray, tuple[float, float, float]]] = []
        if zs is not None:
            layers += [(px[pts.liquid_idx(zs)], col["liquid"]), (px[pts.surface], col["surface"])]
            front = px[pts.front_idx]
        if has_stream:
            a, b = pts.stream if zs is not None else pts.stream_alone
            layers.append((px[a:b], col["stream"]))
        blend_box = _blend(roi, layers, self.cfg.liquid.opacity) if layers else None
        if front is not None:
            cv2.polylines(roi, [_sp(front)], False, col["level"], 1, cv2.LINE_AA, _SHIFT)
            glint = front - _ONE_ROW
            cv2.polylines(roi, [_sp(glint)], False, col["glint"], 1, cv2.LINE_AA, _SHIFT)

        cv2.polylines(
            roi,
            [_sp(px[pts.left]), _sp(px[pts.right]), _sp(px[pts.base_front_idx])],
            False,
            col["edge"],
            1,
            cv2.LINE_AA,
            _SHIFT,
        )
        rim = px[pts.rim]
        cv2.polylines(
            roi, [_sp(rim), _sp(rim + _ONE_ROW)], True, col["rim"], 1, cv2.LINE_AA, _SHIFT
        )
        cv2.polylines(roi, [_sp(px[pts.spec])], False, col["spec"], 1, cv2.LINE_AA, _SHIFT)
        for jaw in pts.boxes[1:]:  # dark anodised jaws: their outline, one shade
            hull = cv2.convexHull(px[jaw])
            cv2.fillConvexPoly(roi, hull, self._finger_col, cv2.LINE_AA, _SHIFT)

        # what moves while the cup and the jaws stand still: the surface band, the jet
        boxes: list[Box | None] = [None, None]
        # (the blend's box is in the key: the polygons are drawn into an image of that size)
        parts = (self._prefix_gen, has_stream, zs is None, blend_box)
        key: tuple[object, ...] | None = parts
        if zs is not None:
            kl, kr = pts.liquid_key
            if kl > 0 and kr > 0:
                # the rings, and the liquid's sides from the highest wall levels under them up
                x0, y0, x1, y1 = _px_box(px[pts.rings])
                for i in (2 * pts.nl + kl - 1, 3 * pts.nl + kr - 1):
                    x, y = int(px[i, 0]) >> _SHIFT, int(px[i, 1]) >> _SHIFT
                    x0, y0, x1, y1 = min(x0, x), min(y0, y), max(x1, x + 1), max(y1, y + 1)
                boxes[0] = (x0, y0, x1, y1)
                key = (*parts, kl, kr)
            else:
                key = None
        if has_stream:
            a, b = pts.stream if zs is not None else pts.stream_alone
            boxes[1] = _px_box(px[a:b])
        return self._region_blur.apply(roi, blur_px, key, boxes)

    def _draw_stream_above(
        self,
        frame: np.ndarray,
        stream_px: np.ndarray,
        y_limit: int,
        sx: int,
        sy: int,
        gain: float,
        noise: np.ndarray,
    ) -> None:
        """The part of the jet above the cup's region, in a narrow region of its own."""
        x0 = max(0, math.floor(float(stream_px[:, 0].min())) - 3)
        x1 = min(self.w, math.ceil(float(stream_px[:, 0].max())) + 4)
        y0 = max(0, math.floor(float(stream_px[:, 1].min())) - 3)
        y1 = min(y_limit, self.h)
        if x1 <= x0 or y1 <= y0:
            return
        roi = np.ascontiguousarray(
            self.sharp[PAD - sy + y0 : PAD - sy + y1, PAD - sx + x0 : PAD - sx + x1]
        )
        overlay = roi.copy()
        fixed = np.round((stream_px - (x0, y0)) * (1 << _SHIFT)).astype(np.int32)
        cv2.fillPoly(overlay, [_sp(fixed)], self._col["stream"], cv2.LINE_AA, _SHIFT)
        op = self.cfg.liquid.opacity
        cv2.addWeighted(overlay, op, roi, 1.0 - op, 0.0, roi)
        defocus(roi, self.defocus, 0)
        cv2.scaleAdd(roi, gain, noise[y0:y1, x0:x1], frame[y0:y1, x0:x1])

    def _draw_box(
        self,
        img: np.ndarray,
        corners: np.ndarray,
        px: np.ndarray,
        colours: list[tuple[float, float, float]],
    ) -> None:
        for f in visible_faces(corners, self.pin.centre):
            cv2.fillConvexPoly(img, _sp(px[FACE_IDX[f]]), colours[f], cv2.LINE_AA, _SHIFT)

    def encode(self, frame: np.ndarray) -> bytes:
        ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:  # pragma: no cover - OpenCV encodes any uint8 BGR image
            raise RuntimeError("JPEG encoding failed")
        return buf.tobytes()
