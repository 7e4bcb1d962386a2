"""The container: frustum geometry, squeeze under grip, liquid level and sloshing parameters.

Lengths are millimetres, forces newtons, volumes millilitres (1 ml = 1000 mm^3) unless a name
says otherwise. The cup's axis is world z; the grasp squeezes it along world x.

Squeeze (docs/simulation.md, "Container"): a thin ring under two diametral loads shortens that
diameter by ``0.1488 F R^3 / (E I)`` (Roark's Formulas, ring under diametral point loads); the
cup's wall is treated as such a ring of width equal to the cup's height, stiffened by the base
and rim (``constraint_factor``), and the reduction saturates hyperbolically towards
``squeeze_saturation_mm``. The reduction is spread along the height with a profile that is 1 at
the contact height and 0 at the (rigid) base and at the rolled rim. A squeezed section is an
ellipse with semi-axes ``r - e`` (along the grasp) and ``r + psi * e`` (across), ``psi`` the
perimeter retention; its area fixes the level of a given volume.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rigs.sim.config import CupConfig, LiquidConfig

G_M_S2 = 9.80665
_RING_COEFF = 0.1488  # Roark, thin circular ring, diametral point loads: dD = 0.1488 W R^3 / (E I)
_SLOSH_XI = 1.8412  # first zero of J1', first antisymmetric sloshing mode of a cylinder
_Z_STEP_MM = 0.5


@dataclass(frozen=True, slots=True)
class CupGeometry:
    """The undeformed cup and its squeeze law; immutable, shared by a trial's world."""

    r_bottom_mm: float
    r_top_mm: float
    height_mm: float
    wall_mm: float
    youngs_pa: float
    constraint_factor: float
    saturation_mm: float
    psi: float
    z_grid: np.ndarray
    """Heights of the level table, mm, from the inside of the base to the brim."""

    @classmethod
    def from_config(cls, cfg: CupConfig) -> CupGeometry:
        rb = cfg.bottom_diameter_mm / 2
        rt = cfg.top_diameter_mm / 2
        h = cfg.height_mm
        slant = math.hypot(h, rt - rb)
        area_mm2 = math.pi * (rb + rt) * slant + math.pi * rb * rb
        wall = cfg.mass_g / (cfg.wall_density_g_cm3 * 1e-3) / area_mm2
        return cls(
            r_bottom_mm=rb,
            r_top_mm=rt,
            height_mm=h,
            wall_mm=wall,
            youngs_pa=cfg.youngs_modulus_mpa * 1e6,
            constraint_factor=cfg.constraint_factor,
            saturation_mm=cfg.squeeze_saturation_mm,
            psi=cfg.perimeter_retention,
            z_grid=np.arange(0.0, h + 1e-9, _Z_STEP_MM),
        )

    # -- shape -------------------------------------------------------------------------------

    @property
    def taper(self) -> float:
        """tan of the wall's half-angle: radius gained per mm of height."""
        return (self.r_top_mm - self.r_bottom_mm) / self.height_mm

    def outer_radius_mm(self, z_mm: float) -> float:
        z = min(max(z_mm, 0.0), self.height_mm)
        return self.r_bottom_mm + self.taper * z

    def inner_radius(self, z_mm: np.ndarray) -> np.ndarray:
        return self.r_bottom_mm - self.wall_mm + self.taper * np.clip(z_mm, 0.0, self.height_mm)

    def brim_volume_ml(self) -> float:
        """Undeformed capacity to the brim."""
        return float(self._cumulative(np.zeros_like(self.z_grid))[-1])

    # -- squeeze -----------------------------------------------------------------------------

    def squeeze_stiffness_n_per_mm(self, contact_mm: float) -> float:
        """Initial slope dF/d(diameter reduction) at contact height ``contact_mm``."""
        r_m = self.outer_radius_mm(contact_mm) * 1e-3
        b_m = self.height_mm * 1e-3
        inertia = b_m * (self.wall_mm * 1e-3) ** 3 / 12.0
        k_n_per_m = self.youngs_pa * inertia / (_RING_COEFF * r_m**3) * self.constraint_factor
        return k_n_per_m * 1e-3

    def squeeze_mm(self, force_n: float, k_n_per_mm: float) -> float:
        """Diameter reduction at the contact height under grip force ``force_n``."""
        if force_n <= 0.0:
            return 0.0
        s = self.saturation_mm
        return s * force_n / (k_n_per_mm * s + force_n)

    def profile(self, contact_mm: float) -> np.ndarray:
        """Squeeze along the height, relative to the contact height: 1 there, 0 at base and rim."""
        z = self.z_grid
        c = min(max(contact_mm, 1.0), self.height_mm - 1.0)
        below = np.sin(0.5 * np.pi * np.clip(z / c, 0.0, 1.0)) ** 2
        above = np.cos(0.5 * np.pi * np.clip((z - c) / (self.height_mm - c), 0.0, 1.0)) ** 2
        return np.where(z <= c, below, above)

    def semi_axes(self, squeeze_mm: float, contact_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """Inner semi-axes (along the grasp, across it) over :attr:`z_grid`, mm."""
        e = 0.5 * squeeze_mm * self.profile(contact_mm)
        r = self.inner_radius(self.z_grid)
        return r - e, r + self.psi * e

    def _cumulative(self, e: np.ndarray) -> np.ndarray:
        r = self.inner_radius(self.z_grid)
        area = np.pi * (r - e) * (r + self.psi * e)
        cum = np.concatenate(
            ([0.0], np.cumsum(0.5 * (area[1:] + area[:-1]) * np.diff(self.z_grid)))
        )
        return cum * 1e-3

    def level_table(self, squeeze_mm: float, contact_mm: float) -> np.ndarray:
        """Volume (ml) below each height of :attr:`z_grid` for the given squeeze."""
        e = 0.5 * squeeze_mm * self.profile(contact_mm)
        return self._cumulative(e)


def level_mm(table_ml: np.ndarray, z_grid: np.ndarray, volume_ml: float) -> float:
    """Flat-surface level (mm above the inside of the base) holding ``volume_ml``."""
    if volume_ml <= 0.0:
        return 0.0
    return float(np.interp(volume_ml, table_ml, z_grid))


def meniscus_mm(liquid: LiquidConfig, contact_angle_deg: float) -> float:
    """Height of the contact line over the flat surface (negative: depressed), mm.

    Wall meniscus of a liquid on a vertical plate: ``h = l_c sqrt(2 (1 - sin theta))`` with the
    capillary length ``l_c = sqrt(sigma / (rho g))`` (de Gennes, Brochard-Wyart, Quere,
    "Capillarity and Wetting Phenomena", ch. 1).
    """
    lc_m = math.sqrt(liquid.surface_tension_n_m / (liquid.density_kg_m3 * G_M_S2))
    theta = math.radians(contact_angle_deg)
    h_m = lc_m * math.sqrt(max(0.0, 2.0 * (1.0 - math.sin(theta))))
    return (h_m if contact_angle_deg < 90.0 else -h_m) * 1e3


def slosh_omega_rad_s(radius_mm: float, depth_mm: float) -> float:
    """First antisymmetric mode of a cylinder: ``w^2 = (g xi / R) tanh(xi h / R)``.

    Abramson (ed.), "The Dynamic Behavior of Liquids in Moving Containers", NASA SP-106 (1966),
    ch. 2; Ibrahim, "Liquid Sloshing Dynamics" (2005), sec. 2.4.
    """
    r = max(radius_mm, 1.0) * 1e-3
    h = max(depth_mm, 0.5) * 1e-3
    return math.sqrt(G_M_S2 * _SLOSH_XI / r * math.tanh(_SLOSH_XI * h / r))


def slosh_damping_ratio(radius_mm: float, liquid: LiquidConfig) -> float:
    """Viscous boundary-layer damping of the first mode plus the contact-line part.

    Log decrement ``delta = 4.98 nu^0.5 R^-0.75 g^-0.25`` for a deep cylinder (NASA SP-106,
    ch. 4, after Mikishev and Dorozhkin), ``zeta = delta / (2 pi)``.
    """
    r = max(radius_mm, 1.0) * 1e-3
    delta = 4.98 * math.sqrt(liquid.kinematic_viscosity_m2_s) * r**-0.75 * G_M_S2**-0.25
    return delta / (2.0 * math.pi) + liquid.contact_line_damping_ratio
