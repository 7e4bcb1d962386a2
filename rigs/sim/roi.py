"""The camera region (ROI) of the grasped cup, derived from the simulated rig's geometry.

The cup's hull (its rim and base rings, the rings' sideways bulge at the largest squeeze the
gripper can apply) in every pose the protocol holds it in (on the table, grasped, lifted by
``lift_m``; slip only lowers it between the two), and the pump's jet for ``stream_above_mm``
above the rim, are projected through the nominal pinhole of ``[camera]``. Around that box go
the margins, each from a documented nuisance:

- camera pose offset (``pose_offset_sd_mm``, ``pose_offset_sd_deg``, per trial, normal): the
  first-order pixel displacement of every projected point under each of the six pose errors,
  combined as independent normals, ``sigmas`` standard deviations out (default 4: a trial whose
  cup leaves the region needs a mount error beyond 4 sigma in that direction, under 1 in 30 000
  per side);
- camera shake: its clip, ``min(jitter_max_px, scene.PAD)``;
- defocus and anti-aliasing: the blur kernel's radius plus one pixel;
- motion blur (vertical): half the blur of the cup moving at the arm's top speed.

The contact offsets along gravity and along the finger (``contact_offset_max_mm``) move the
pads on the cup, not the cup: the arm grasps the cup where it stands, so they need no margin of
their own; the cup only slides down through the pads (slip), towards the table pose, which is
inside. Units: pixels of the ``width`` x ``height`` frame, world lengths in metres inside.
"""

from __future__ import annotations

import math

import numpy as np

from rigs.rig import LIFT_HEIGHT_M as LIFT_M
from rigs.sim.config import SimConfig
from rigs.sim.cup import CupGeometry
from rigs.sim.scene import DEFOCUS_MIN_PX, PAD, Pinhole, look_at, rotation_xyz

STREAM_ABOVE_MM = 20.0
"""How much of the pump's jet above the rim the region holds, mm."""
SIGMAS = 4.0
"""Standard deviations of the camera's mount error the region allows for."""
_RING = 72


def cup_points_m(
    cfg: SimConfig, *, lift_m: float = LIFT_M, stream_above_mm: float = STREAM_ABOVE_MM
) -> np.ndarray:
    """World points (m, ``(n, 3)``) whose projections bound the cup, its water and the jet
    just above it, in every pose between standing on the table and lifted by ``lift_m``."""
    geo = CupGeometry.from_config(cfg.cup)
    c = cfg.contact
    top_contact = min(cfg.cup.grasp_height_mm + c.contact_offset_max_mm, geo.height_mm)
    # the largest squeeze: the gripper's top force where the wall is weakest (the widest grasp)
    k = geo.squeeze_stiffness_n_per_mm(top_contact)
    bulge_mm = geo.psi * 0.5 * geo.squeeze_mm(cfg.gripper.max_force_n, k)
    theta = np.linspace(0.0, 2.0 * math.pi, _RING, endpoint=False)
    pts = []
    for dz in (0.0, lift_m):
        for r_mm, z_mm in ((geo.r_bottom_mm, 0.0), (geo.r_top_mm, geo.height_mm)):
            ring = np.empty((_RING, 3))
            ring[:, 0] = r_mm * np.cos(theta) * 1e-3
            ring[:, 1] = (r_mm + bulge_mm) * np.sin(theta) * 1e-3
            ring[:, 2] = dz + z_mm * 1e-3
            pts.append(ring)
        # the jet above the rim (nozzle off the axis along x, wobbling by a few tenths of a mm)
        half_mm = cfg.pump.nozzle_diameter_mm / 2 + 3.0
        x_mm = cfg.pump.nozzle_offset_mm
        top_mm = min(geo.height_mm + stream_above_mm, cfg.pump.nozzle_height_mm - dz * 1e3)
        for x in (x_mm - half_mm, x_mm + half_mm):
            pts.append(
                np.array(
                    [
                        (x * 1e-3, 0.0, dz + geo.height_mm * 1e-3),
                        (x * 1e-3, 0.0, dz + top_mm * 1e-3),
                    ]
                )
            )
    return np.concatenate(pts)


def pinhole(
    cfg: SimConfig, d_pos_m: np.ndarray | None = None, d_rot_rad: np.ndarray | None = None
) -> Pinhole:
    """The camera's nominal pinhole, optionally moved by ``d_pos_m`` (m, world axes) and turned
    by ``d_rot_rad`` (rad, about the camera's x, y, z axes), as a trial's mount error does."""
    cam = cfg.camera
    d_pos_m = np.zeros(3) if d_pos_m is None else d_pos_m
    d_rot_rad = np.zeros(3) if d_rot_rad is None else d_rot_rad
    fx = (cam.width / 2) / math.tan(math.radians(cam.hfov_deg) / 2)
    nominal = np.array(cam.position_mm, dtype=float) * 1e-3
    rot = rotation_xyz(*(float(v) for v in d_rot_rad)) @ look_at(
        nominal, np.array(cam.look_at_mm, dtype=float) * 1e-3
    )
    return Pinhole(fx, cam.width / 2 - 0.5, cam.height / 2 - 0.5, rot, nominal + d_pos_m)


def margins_px(cfg: SimConfig, pts_m: np.ndarray) -> tuple[float, float]:
    """The deterministic margins (horizontal, vertical), px: shake, blur, motion blur."""
    cam = cfg.camera
    pin = pinhole(cfg)
    shake = min(cam.jitter_max_px, PAD)
    if cam.defocus_max_sigma_px <= DEFOCUS_MIN_PX:
        blur = 1
    else:
        blur = (1 if cam.defocus_max_sigma_px < 0.8 else 2) + 1
    depth = min(pin.depth(p) for p in pts_m)
    motion = cfg.arm.max_speed_m_s * pin.fx / max(depth, 0.05) * cam.exposure_time_s
    return float(shake + blur), float(shake + blur + math.ceil(motion / 2 + 0.5))


def camera_roi_px(
    cfg: SimConfig,
    *,
    lift_m: float = LIFT_M,
    stream_above_mm: float = STREAM_ABOVE_MM,
    sigmas: float = SIGMAS,
) -> list[int]:
    """``[x, y, width, height]`` (px) of the frame that holds the grasped cup, its water and the
    jet just above it, for every trial of this config (the module docstring gives the margins).
    Clipped to the frame."""
    cam = cfg.camera
    pts = cup_points_m(cfg, lift_m=lift_m, stream_above_mm=stream_above_mm)
    nominal = pinhole(cfg).project(pts)
    var = np.zeros_like(nominal)
    sd_m = cam.pose_offset_sd_mm * 1e-3
    sd_rad = math.radians(cam.pose_offset_sd_deg)
    for i in range(6):
        d = np.zeros(6)
        d[i] = sd_m if i < 3 else sd_rad
        plus = pinhole(cfg, d[:3], d[3:]).project(pts)
        minus = pinhole(cfg, -d[:3], -d[3:]).project(pts)
        var += ((plus - minus) / 2.0) ** 2
    spread = sigmas * np.sqrt(var)
    mx, my = margins_px(cfg, pts)
    x0 = float((nominal[:, 0] - spread[:, 0]).min()) - mx
    x1 = float((nominal[:, 0] + spread[:, 0]).max()) + mx
    y0 = float((nominal[:, 1] - spread[:, 1]).min()) - my
    y1 = float((nominal[:, 1] + spread[:, 1]).max()) + my
    left, top = max(0, math.floor(x0)), max(0, math.floor(y0))
    right, bottom = min(cam.width, math.ceil(x1) + 1), min(cam.height, math.ceil(y1) + 1)
    return [left, top, right - left, bottom - top]
