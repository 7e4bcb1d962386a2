"""The magnetic skin: 3x3 Hall taxels under a magnetized film on a silicone layer.

Pad frame (schemas.tactile): x along gravity (down), y along the finger (col 0 at the palm),
z out of the skin; taxel ``k = 3 * row + col``, row 0 at the pad's top edge. Lengths mm, forces
N, fields microtesla.

Model (docs/simulation.md, "Magnetic skin"): each taxel's film patch is a magnetic dipole at
height ``d0`` (silicone plus sensor depth) above its Hall element. The contact loads (after
creep) are spread over the 3x3 patches: the normal load with a thin-layer (Winkler) contact
strip across the pad, graded by the cup's taper along x; shear in proportion to pressure,
plus the torsion that the liquid's offset centre of mass puts on the pad. Each patch moves
with its local load (shear: ``u = Q h / (G A)``, compression: ``w = P h / (E_c A)``,
incompressible bulge away from pressure gradients), and the field at every Hall element is the
exact sum of the nine dipoles' fields, so displacement, nonlinearity and cross-talk all follow
from geometry. Then the sensor: misalignment, per-axis gain, per-trial offset and gain, slow
drift, white noise and occasional read glitches.
"""

from __future__ import annotations

import math

import numpy as np

from rigs.sim.config import SkinConfig
from schemas.tactile import N_CHANNELS


def _rotation(rng: np.random.Generator, sd_rad: float) -> np.ndarray:
    """A small random rotation matrix (Rodrigues) with per-axis angle sd ``sd_rad``."""
    w = rng.normal(0.0, sd_rad, 3)
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * (kx @ kx)


def _strip_integral(s: np.ndarray) -> np.ndarray:
    """Integral of the parabolic strip profile ``(1 - s^2)`` from -1 to s, normalised to 1."""
    s = np.clip(s, -1.0, 1.0)
    return (s - s**3 / 3.0 + 2.0 / 3.0) * 0.75


class SkinSensor:
    """One physical skin: its magnet patches and Hall elements, fixed by ``sensor_seed``."""

    def __init__(self, cfg: SkinConfig) -> None:
        self.cfg = cfg
        rng = np.random.default_rng(cfg.sensor_seed)
        p = cfg.taxel_pitch_mm
        self.d0_mm = cfg.silicone_thickness_mm + cfg.sensor_depth_mm
        rows, cols = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
        self.x_mm = ((rows - 1) * p).ravel().astype(float)
        self.y_mm = ((cols - 1) * p).ravel().astype(float)
        self.sensor_pos = np.stack([self.x_mm, self.y_mm, np.zeros(9)], axis=1)
        self.patch_rest = np.stack(
            [
                self.x_mm + rng.normal(0.0, cfg.patch_position_sd_mm, 9),
                self.y_mm + rng.normal(0.0, cfg.patch_position_sd_mm, 9),
                np.full(9, self.d0_mm),
            ],
            axis=1,
        )
        # dipole moments scaled so that mu0/(4 pi) * m gives uT * mm^3; on-axis field = 2 m / d0^3
        m_mag = (
            0.5
            * cfg.patch_field_ut
            * self.d0_mm**3
            * (1.0 + rng.normal(0.0, cfg.patch_moment_sd_frac, 9))
        )
        tilt = np.radians(rng.normal(0.0, cfg.patch_tilt_sd_deg, (9, 2)))
        direction = np.stack([np.sin(tilt[:, 0]), np.sin(tilt[:, 1]), np.ones(9)], axis=1)
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        self.moments = m_mag[:, None] * direction
        self.rotations = np.stack(
            [_rotation(rng, math.radians(cfg.sensor_misalignment_sd_deg)) for _ in range(9)]
        )
        self.axis_gain = 1.0 + rng.normal(0.0, cfg.axis_gain_sd_frac, (9, 3))
        h = cfg.silicone_thickness_mm
        e = cfg.silicone_youngs_modulus_mpa
        # confined (bonded, incompressible) layer under one patch: E_c = E (1 + 2 S^2), S = p / (4 h)
        shape = p / (4.0 * h)
        area = p * p
        self.k_normal_n_per_mm = e * (1 + 2 * shape * shape) * area / h
        self.k_shear_n_per_mm = e / 3.0 * area / h
        self.e_confined_mpa = e * (1 + 2 * shape * shape)
        self.baseline_ut = self.field(np.zeros((9, 3)))

    def field(self, displacement_mm: np.ndarray) -> np.ndarray:
        """Ideal field (9 taxels x (Bx, By, Bz)) with the patches displaced by ``(u, v, -w)``."""
        pos = self.patch_rest + displacement_mm
        r = self.sensor_pos[:, None, :] - pos[None, :, :]
        r2 = np.einsum("kjc,kjc->kj", r, r)
        inv_r = 1.0 / np.sqrt(r2)
        mr = np.einsum("kjc,jc->kj", r, self.moments)
        b = (3.0 * mr * inv_r**5)[:, :, None] * r - (inv_r**3)[:, :, None] * self.moments[
            None, :, :
        ]
        return b.sum(axis=1)

    def measure(self, ideal_ut: np.ndarray) -> np.ndarray:
        """Apply each element's misalignment and axis gain."""
        return np.einsum("kab,kb->ka", self.rotations, ideal_ut) * self.axis_gain


class SkinTrial:
    """The skin during one trial: load distribution, per-trial nuisances, sampled frames."""

    def __init__(
        self,
        sensor: SkinSensor,
        rng: np.random.Generator,
        *,
        offset_along_finger_mm: float,
        cup_radius_mm: float,
    ) -> None:
        cfg = sensor.cfg
        self.sensor = sensor
        self.cfg = cfg
        self.rng = rng
        self.offset_y_mm = offset_along_finger_mm
        self.cup_radius_mm = cup_radius_mm
        self.offset_ut = rng.normal(0.0, cfg.offset_sd_ut, N_CHANNELS)
        self.gain = 1.0 + float(rng.normal(0.0, cfg.gain_sd_frac))
        self.residual_mm = np.array(
            [
                rng.normal(0.0, cfg.grasp_residual_shear_sd_mm),
                rng.normal(0.0, cfg.grasp_residual_shear_sd_mm),
                -abs(rng.normal(0.0, cfg.grasp_residual_compression_sd_mm)),
            ]
        )
        self.drift_ut = np.zeros(N_CHANNELS)
        self._weights = np.zeros((3, 3))
        self._padded = np.zeros((5, 5))
        self._noise_sd = np.tile([cfg.noise_xy_ut, cfg.noise_xy_ut, cfg.noise_z_ut], 9)
        self.sequence = 0

    def _pressure_weights(self, normal_n: float) -> np.ndarray:
        """Share of the normal load on each patch (3 rows x 3 cols), summing to 1."""
        cfg = self.cfg
        p = cfg.taxel_pitch_mm
        half = cfg.pad_size_mm / 2.0
        # thin-layer (Winkler) contact strip of a cylinder of radius R on the pad:
        # half-width b = (3 F' R h / (2 E_c))^(1/3), parabolic pressure across it
        f_line = max(normal_n, 1e-3) / cfg.pad_size_mm
        b = (
            3.0
            * f_line
            * self.cup_radius_mm
            * cfg.silicone_thickness_mm
            / (2.0 * self.sensor.e_confined_mpa)
        ) ** (1 / 3)
        b = max(b, 0.3)
        edges = np.array([-half, -p / 2, p / 2, half])
        cum = _strip_integral((edges - self.offset_y_mm) / b)
        cols = np.diff(cum)
        total = cols.sum()
        cols = cols / total if total > 1e-9 else np.array([0.0, 1.0, 0.0])
        g = cfg.taper_pressure_gradient
        rows = np.array([1.0 + g, 1.0, 1.0 - g]) / 3.0
        return rows[:, None] * cols[None, :]

    def frame(
        self,
        *,
        normal_n: float,
        shear_x_n: float,
        shear_y_n: float,
        torque_nmm: float,
        in_contact: bool,
        dt_s: float,
    ) -> np.ndarray:
        """One 27-value frame (uT, taxel-major) for the given creep-filtered pad loads."""
        cfg = self.cfg
        sensor = self.sensor
        if in_contact and normal_n > 1e-3:
            self._weights = self._pressure_weights(normal_n)
        w = self._weights
        load = w * normal_n
        qx = w * shear_x_n
        qy = w * shear_y_n
        if torque_nmm != 0.0 and w.sum() > 0:
            xs = sensor.x_mm.reshape(3, 3)
            ys = sensor.y_mm.reshape(3, 3)
            xc = float((w * xs).sum())
            yc = float((w * ys).sum())
            j = float((w * ((xs - xc) ** 2 + (ys - yc) ** 2)).sum())
            if j > 1e-9:
                qx = qx - torque_nmm * (ys - yc) * w / j
                qy = qy + torque_nmm * (xs - xc) * w / j
        comp = load / sensor.k_normal_n_per_mm
        u = qx / sensor.k_shear_n_per_mm
        v = qy / sensor.k_shear_n_per_mm
        # incompressible layer: material flows away from the more compressed neighbours
        padded = self._padded
        padded[1:-1, 1:-1] = comp
        h = cfg.silicone_thickness_mm
        p = cfg.taxel_pitch_mm
        u = u - cfg.bulge_coefficient * h * (padded[2:, 1:-1] - padded[:-2, 1:-1]) / (2 * p)
        v = v - cfg.bulge_coefficient * h * (padded[1:-1, 2:] - padded[1:-1, :-2]) / (2 * p)
        disp = np.stack([u.ravel(), v.ravel(), -comp.ravel()], axis=1)
        if in_contact:
            disp = disp + self.residual_mm
        ideal = sensor.field(disp)
        out = (sensor.measure(ideal) * self.gain).ravel()

        rng = self.rng
        tau = cfg.drift_time_constant_s
        self.drift_ut += -self.drift_ut * dt_s / tau + cfg.drift_ut_per_sqrt_s * math.sqrt(
            dt_s
        ) * rng.standard_normal(N_CHANNELS)
        out = (
            out + self.offset_ut + self.drift_ut + self._noise_sd * rng.standard_normal(N_CHANNELS)
        )
        if rng.random() < cfg.outlier_probability:
            ch = int(rng.integers(N_CHANNELS))
            out[ch] += (
                float(rng.choice((-1.0, 1.0))) * float(rng.uniform(0.15, 1.0)) * cfg.outlier_max_ut
            )
        self.sequence += 1
        return out.astype(np.float32)
