"""The camera model and the static scene of a trial: table, wall, clutter, the pump's stand.

The static scene is drawn once per trial into a canvas padded by :data:`PAD` pixels on every
side (camera shake crops it), already lit, white-balanced and stored :data:`PEDESTAL` digital
numbers darker (the per-frame noise field is centred on that value). World units are metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from rigs.sim.config import SimConfig

PAD = 8
"""Canvas margin for camera shake, px."""
PEDESTAL = 8
DEFOCUS_MIN_PX = 0.5
"""Defocus below this (Gaussian sigma, px) is not applied: invisible at this resolution."""
N_THETA = 40
THETA = np.linspace(0.0, 2.0 * math.pi, N_THETA, endpoint=False)
COS = np.cos(THETA)
SIN = np.sin(THETA)

# faces of a box from box_corners (corner indices, outward normal)
FACE_IDX = np.array([(4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)])
FACE_NORMALS = np.array(
    [(0.0, 0.0, 1.0), (0.0, -1.0, 0.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (1.0, 0.0, 0.0)]
)


@dataclass(slots=True)
class Pinhole:
    """World (m) to pixel projection (square pixels)."""

    fx: float
    cx: float
    cy: float
    rot: np.ndarray
    """Rows: the camera's x (right), y (down) and z (forward) axes in world coordinates."""
    centre: np.ndarray

    def project(self, pts: np.ndarray) -> np.ndarray:
        cam = (pts - self.centre) @ self.rot.T
        z = np.maximum(cam[..., 2], 1e-3)
        out = np.empty((*pts.shape[:-1], 2))
        out[..., 0] = self.fx * cam[..., 0] / z + self.cx
        out[..., 1] = self.fx * cam[..., 1] / z + self.cy
        return out

    def depth(self, pt: np.ndarray) -> float:
        return float((pt - self.centre) @ self.rot[2])

    def shifted(self, dx: float, dy: float) -> Pinhole:
        return Pinhole(self.fx, self.cx + dx, self.cy + dy, self.rot, self.centre)


def look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    f = target - position
    f = f / np.linalg.norm(f)
    right = np.cross(f, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    return np.stack([right, down, f])


def small_rotation(rng: np.random.Generator, sd_rad: float) -> np.ndarray:
    """A random mount error: rotations about the camera's x, y and z axes, each normal with
    standard deviation ``sd_rad``."""
    rx, ry, rz = rng.normal(0.0, sd_rad, 3)
    return rotation_xyz(float(rx), float(ry), float(rz))


def rotation_xyz(rx: float, ry: float, rz: float) -> np.ndarray:
    """``Rz @ Ry @ Rx`` for angles in radians; applied on the left of a camera rotation it turns
    the camera about its own x (tilt), y (pan) and z (roll) axes."""
    cx, sx, cy, sy, cz, sz = (
        math.cos(rx),
        math.sin(rx),
        math.cos(ry),
        math.sin(ry),
        math.cos(rz),
        math.sin(rz),
    )
    mx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    my = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    mz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return mz @ my @ mx


def ipts(a: np.ndarray) -> np.ndarray:
    """Pixel coordinates as OpenCV polygon points."""
    return np.round(a).astype(np.int32).reshape(-1, 1, 2)


CORNER_PATTERN = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=float)
"""Corner ``i`` of a box takes the high side of x, y, z where bit 0, 1, 2 of ``i`` is set."""


def box_corners(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> np.ndarray:
    """The 8 corners of an axis-aligned box: index bits (x, y, z) pick the low or high side."""
    lo = np.array((x0, y0, z0))
    return lo + CORNER_PATTERN * (np.array((x1, y1, z1)) - lo)


def visible_faces(corners: np.ndarray, eye: np.ndarray | tuple[float, float, float]) -> list[int]:
    """Indices into FACE_IDX of the faces of an axis-aligned box (from box_corners) that face
    ``eye``: top (z1), near (y0), far (y1), left (x0), right (x1)."""
    ex, ey, ez = float(eye[0]), float(eye[1]), float(eye[2])
    x0, y0, _z0 = (float(v) for v in corners[0])
    x1, y1, z1 = (float(v) for v in corners[7])
    faces = []
    if ez > z1:
        faces.append(0)
    if ey < y0:
        faces.append(1)
    if ey > y1:
        faces.append(2)
    if ex < x0:
        faces.append(3)
    if ex > x1:
        faces.append(4)
    return faces


def lambert(light: np.ndarray) -> np.ndarray:
    """Shade of each box face under a directional light (ambient 0.45)."""
    return 0.45 + 0.55 * np.maximum(0.0, FACE_NORMALS @ light)


def light_direction(azimuth: float) -> np.ndarray:
    v = np.array([math.cos(azimuth), math.sin(azimuth), 1.6])
    return v / np.linalg.norm(v)


def _draw_box(
    img: np.ndarray, pin: Pinhole, corners: np.ndarray, colour: np.ndarray, shade: np.ndarray
) -> None:
    px = pin.project(corners)
    for f in visible_faces(corners, pin.centre):
        cv2.fillConvexPoly(img, ipts(px[FACE_IDX[f]]), (colour * shade[f]).tolist(), cv2.LINE_AA)


def _draw_cylinder(
    img: np.ndarray,
    pin: Pinhole,
    x: float,
    y: float,
    r: float,
    height: float,
    colour: np.ndarray,
    light: np.ndarray,
) -> None:
    ring = np.stack([x + r * COS, y + r * SIN, np.zeros(N_THETA)], axis=1)
    top = ring + np.array([0.0, 0.0, height])
    both = np.concatenate([pin.project(ring), pin.project(top)]).astype(np.float32)
    hull = cv2.convexHull(both)
    cv2.fillConvexPoly(img, np.round(hull).astype(np.int32), (colour * 0.7).tolist(), cv2.LINE_AA)
    # the lit side of the cylinder as a lighter band
    side = np.array([light[0], light[1]])
    side = side / max(float(np.linalg.norm(side)), 1e-9)
    band = np.stack(
        [
            np.full(2, x + 0.6 * r * side[0]),
            np.full(2, y + 0.6 * r * side[1] - 0.3 * r),
            np.array([0.0, height]),
        ],
        axis=1,
    )
    b = pin.project(band)
    width = max(1, round(pin.fx * r * 0.5 / max(pin.depth(np.array([x, y, 0.0])), 0.05)))
    cv2.line(
        img,
        tuple(np.round(b[0]).astype(int)),
        tuple(np.round(b[1]).astype(int)),
        (np.minimum(colour * 1.05, 255)).tolist(),
        width,
        cv2.LINE_AA,
    )
    cv2.fillPoly(img, [ipts(pin.project(top))], (colour * 0.95).tolist(), cv2.LINE_AA)


def draw_scene(
    cfg: SimConfig,
    pin: Pinhole,
    *,
    tone: np.ndarray,
    light_azimuth: float,
    defocus_px: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """The padded static scene, sharp and with the trial's defocus (both uint8 BGR)."""
    h, w = cfg.camera.height + 2 * PAD, cfg.camera.width + 2 * PAD
    pin = pin.shifted(PAD, PAD)
    wall = rng.uniform(150, 225, 3)
    img = np.empty((h, w, 3), np.float32)
    img[:] = wall
    img *= (1.0 - 0.12 * np.linspace(0.0, 1.0, h, dtype=np.float32))[:, None, None]

    # the table, a plane z = 0 reaching the wall at y = 0.45 m
    table_base = (
        rng.uniform(90, 170)
        * np.array([[0.72, 0.85, 1.0], [1.0, 1.0, 1.0], [0.8, 0.9, 1.05]])[int(rng.integers(3))]
    )
    corners = np.array([[-0.8, -0.2, 0.0], [0.8, -0.2, 0.0], [0.8, 0.45, 0.0], [-0.8, 0.45, 0.0]])
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [ipts(pin.project(corners))], 255)
    blotch = cv2.resize(
        rng.standard_normal((9, 12), dtype=np.float32), (w, h), interpolation=cv2.INTER_CUBIC
    )
    grain = cv2.resize(
        rng.standard_normal((h // 2, 6), dtype=np.float32), (w, h), interpolation=cv2.INTER_LINEAR
    )
    tex = 1.0 + 0.07 * blotch + 0.03 * grain
    sel = mask > 0
    img[sel] = tex[sel][:, None] * table_base.astype(np.float32)[None, :]
    far = pin.project(corners[2:])
    cv2.line(
        img,
        tuple(np.round(far[0]).astype(int)),
        tuple(np.round(far[1]).astype(int)),
        (wall * 0.55).tolist(),
        2,
        cv2.LINE_AA,
    )

    # clutter on the table, far to near, clear of the cup, the gripper and the stand
    light = light_direction(light_azimuth)
    shade = lambert(light)
    objects = []
    for _ in range(int(rng.integers(cfg.camera.clutter_min, cfg.camera.clutter_max + 1))):
        x, y = 0.0, 0.0
        for _attempt in range(50):
            x = float(rng.uniform(-0.40, 0.40))
            y = float(rng.uniform(-0.05, 0.40))
            if (abs(x) > 0.13 or y > 0.16) and not (0.10 < x < 0.24 and 0.10 < y < 0.24):
                break
        kind = "box" if rng.random() < 0.5 else "cylinder"
        size = rng.uniform(0.015, 0.05, 2)
        height = float(rng.uniform(0.03, 0.18))
        colour = rng.uniform(30, 230, 3)
        objects.append((pin.depth(np.array([x, y, height / 2])), kind, x, y, size, height, colour))
    for _d, kind, x, y, size, height, colour in sorted(objects, key=lambda o: -o[0]):
        if kind == "box":
            _draw_box(
                img,
                pin,
                box_corners(x - size[0], x + size[0], y - size[1], y + size[1], 0.0, height),
                colour,
                shade,
            )
        else:
            _draw_cylinder(img, pin, x, y, float(size[0]), height, colour, light)

    # the pump's stand behind the cup and the tube down to the nozzle
    pump = cfg.pump
    nz = pump.nozzle_height_mm * 1e-3
    nx = pump.nozzle_offset_mm * 1e-3
    grey = np.array([95.0, 98.0, 102.0])
    _draw_box(img, pin, box_corners(0.16, 0.176, 0.16, 0.176, 0.0, nz + 0.08), grey, shade)
    _draw_box(
        img, pin, box_corners(nx - 0.005, 0.176, 0.16, 0.172, nz + 0.06, nz + 0.072), grey, shade
    )
    tube = np.array(
        [
            [nx, 0.166, nz + 0.06],
            [nx, 0.1, nz + 0.05],
            [nx, 0.03, nz + 0.025],
            [nx, 0.0, nz + 0.008],
            [nx, 0.0, nz],
        ]
    )
    px = pin.project(tube)
    width = max(2, round(pin.fx * 0.006 / max(pin.depth(tube[-1]), 0.05)))
    cv2.polylines(img, [ipts(px)], False, (205.0, 210.0, 214.0), width, cv2.LINE_AA)
    cv2.polylines(img, [ipts(px)], False, (150.0, 155.0, 160.0), 1, cv2.LINE_AA)

    # lighting level and direction, vignetting, white balance
    un = ((np.arange(w, dtype=np.float32) - w / 2) / (w / 2))[None, :]
    vn = ((np.arange(h, dtype=np.float32) - h / 2) / (h / 2))[:, None]
    gradient = (1.0 + 0.12 * (math.cos(light_azimuth) * un + math.sin(light_azimuth) * vn)) * (
        1.0 - 0.09 * (un * un + vn * vn)
    )
    img *= gradient[:, :, None]
    img *= tone.astype(np.float32)[None, None, :]
    img -= PEDESTAL
    sharp = np.clip(img, 0, 255).astype(np.uint8)
    blurred = (
        cv2.GaussianBlur(sharp, (0, 0), defocus_px) if defocus_px > DEFOCUS_MIN_PX else sharp.copy()
    )
    return sharp, blurred
