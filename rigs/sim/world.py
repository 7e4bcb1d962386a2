"""The simulated world of one trial: arm, gripper, cup, liquid, pump; one fixed step at a time.

World frame: origin on the table under the cup's grasp position, x along the grasp axis (the
skin's finger is at -x), y away from the camera, z up; SI units inside the dynamics, mm for the
cup geometry. The equations are in docs/simulation.md; in short:

- Grip: jaw compression ``c = W(a) - q`` (cup width at the contact height ``a`` minus the jaw
  opening) gives the normal force through the cup's squeeze law in series with the two skins.
- Vertical: the cup hangs from the two pads by tangential springs (the skins' shear stiffness)
  under gravity, the inflow jet and the table's support, integrated implicitly; each pad's
  tangential force is limited by Coulomb friction on the tapered wall (static / kinetic), so
  too little grip slides the cup down, onto a wider part of the frustum, which raises the grip
  force until the gripper's force loop relaxes it: stick-slip.
- Liquid: exact volume bookkeeping of the pump's outflow after its fall time; a planar free
  surface whose two slopes are damped oscillators at the first sloshing frequency of the
  (squeezed) section, driven by the cup's horizontal acceleration and the jet.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from rigs.sim.actuators import ArmModel, GripperModel, NormalStream, PumpModel
from rigs.sim.config import SimConfig
from rigs.sim.cup import (
    G_M_S2,
    CupGeometry,
    level_mm,
    meniscus_mm,
    slosh_damping_ratio,
    slosh_omega_rad_s,
)

_SLOPE_MAX = 0.5
_JET_TAU_S = 0.05
_JET_EVERY = 6
"""Physics steps between updates of the jet's random forcing."""
_REGRASP_MAX_MM = 3.0
"""A new contact needs the jaws within this compression of the wall (else they meet the rim)."""


@dataclass(slots=True)
class Draws:
    """The per-trial perturbations drawn from the trial's seed (written into the metadata)."""

    volume_ml: float
    grip_force_perturbation_n: float
    contact_offset_along_gravity_mm: float
    """Grasp height on the cup relative to nominal (positive: higher on the cup)."""
    contact_offset_along_finger_mm: float
    """Lateral position of the cup's contact line on the pad (positive: towards the tip)."""
    mu_static: float
    mu_kinetic: float


@dataclass(slots=True)
class Event:
    kind: str
    """"slip" or "deformation"."""
    step: int
    text: str


class World:
    """State and dynamics of one trial. ``step()`` advances by ``dt`` seconds."""

    def __init__(
        self,
        cfg: SimConfig,
        geometry: CupGeometry,
        draws: Draws,
        *,
        pump_rng: np.random.Generator,
        liquid_rng: np.random.Generator,
    ) -> None:
        self.cfg = cfg
        self.geo = geometry
        self.draws = draws
        self.dt = 1.0 / cfg.physics_rate_hz
        self.geometry_every = cfg.physics_rate_hz // cfg.geometry_rate_hz
        """Physics steps between refreshes of the quasi-static geometry (level, slosh modes)."""
        self.n = 0
        self.t = 0.0

        self.arm = ArmModel(cfg.arm)
        self.gripper = GripperModel(cfg.gripper, perturbation_n=draws.grip_force_perturbation_n)
        self._pump_normal = NormalStream(pump_rng)
        self.pump = PumpModel(cfg.pump, pump_rng, self._pump_normal)
        self._liquid_normal = NormalStream(liquid_rng)

        # grasp and contact
        self.grasp_z_m = (cfg.cup.grasp_height_mm + draws.contact_offset_along_gravity_mm) * 1e-3
        self._k0_n_per_mm = geometry.squeeze_stiffness_n_per_mm(cfg.cup.grasp_height_mm)
        self._r0_mm = geometry.outer_radius_mm(cfg.cup.grasp_height_mm)
        self._taper = geometry.taper
        skin = cfg.skin
        e_pa = skin.silicone_youngs_modulus_mpa * 1e6
        h_m = skin.silicone_thickness_mm * 1e-3
        area_m2 = (skin.pad_size_mm * 1e-3) ** 2
        shape = skin.taxel_pitch_mm / (4.0 * skin.silicone_thickness_mm)
        self.skin_normal_n_per_mm = e_pa * (1 + 2 * shape * shape) * area_m2 / h_m * 1e-3
        self.k_t_n_per_m = e_pa / 3.0 * area_m2 / h_m
        alpha = math.atan(geometry.taper)
        ca, sa = math.cos(alpha), math.sin(alpha)
        mus, muk = draws.mu_static, draws.mu_kinetic
        self.mu_s_down = (mus * ca + sa) / (ca - mus * sa)
        self.mu_k_down = (muk * ca + sa) / (ca - muk * sa)
        self.mu_s_up = max(0.0, (mus * ca - sa) / (ca + mus * sa))
        self.mu_k_up = max(0.0, (muk * ca - sa) / (ca + muk * sa))

        self.force_n = 0.0
        self.stiffness_n_per_mm = self._k0_n_per_mm
        self.squeeze_mm = 0.0
        self.contact_mm = cfg.cup.grasp_height_mm + draws.contact_offset_along_gravity_mm
        self.anchor_m = 0.0
        self.slip_dir = 0
        self.slide_speed_m_s = 0.0
        self.shear_n = 0.0
        """Tangential force of each pad on the cup, upward positive (the skin's shear along Bx)."""

        # cup body, at rest on the table (m, m/s, m/s^2)
        self.cup_x_m = self.cup_y_m = self.cup_z_m = 0.0
        self.cup_vz = self.cup_ax = self.cup_ay = 0.0
        self.cup_mass_kg = cfg.cup.mass_g * 1e-3

        # liquid
        self.volume_ml = draws.volume_ml
        self.spilled_ml = 0.0
        self.inflow_ml_s = 0.0
        self.nozzle_flow_ml_s = 0.0
        self._parcels: deque[tuple[float, float]] = deque()
        # the surface at rest: no tilt, no sloshing velocity, the jet straight down
        self.slope_x = self.slope_y = 0.0
        self._vx = self._vy = self._accx = self._accy = 0.0
        self._jet_x = self._jet_y = 0.0
        self.meniscus_mm = meniscus_mm(cfg.liquid, cfg.cup.contact_angle_deg)
        self._tab_squeeze = -1.0
        self._tab_contact = -1.0
        self.table_ml = geometry.level_table(0.0, self.contact_mm)
        self.capacity_ml = float(self.table_ml[-1])
        self.level_mm = 0.0
        self.semi_x = geometry.inner_radius(geometry.z_grid)
        self.semi_y = self.semi_x
        self._omega_x = self._omega_y = 1.0
        self._zeta = 0.02
        self._com_kx = self._com_ky = 0.0
        if self.volume_ml > self.capacity_ml:
            raise ValueError(
                f"volume {self.volume_ml} ml above the cup's capacity {self.capacity_ml:.0f} ml"
            )
        self.refresh_geometry()

        # skin loads after viscoelastic creep (see rigs.sim.skin)
        self.load_normal_n = 0.0
        self.load_shear_x_n = 0.0
        self.load_shear_y_n = 0.0
        self.load_torque_nmm = 0.0
        self._lp = [0.0, 0.0, 0.0, 0.0]
        self.creep_normal_n = 0.0
        self.creep_shear_x_n = 0.0
        self.creep_shear_y_n = 0.0
        self.creep_torque_nmm = 0.0

        # events
        self.events: list[Event] = []
        self.slip_count = 0
        self.deformation_count = 0
        self._slip_active = False
        self._last_slide_t = -1e9
        self._deform_active = False
        # below this squeeze no section reaches the deformation limit (the events need not run)
        self._deform_watch_mm = 0.8 * cfg.cup.deformation_limit_frac * cfg.cup.bottom_diameter_mm

    # -- geometry ----------------------------------------------------------------------------

    @property
    def liquid_mass_kg(self) -> float:
        return self.volume_ml * 1e-6 * self.cfg.liquid.density_kg_m3

    @property
    def in_flight_ml(self) -> float:
        """Water between the nozzle and the surface (left the pump, not yet in the cup)."""
        return sum(ml for _t, ml in self._parcels)

    @property
    def pad_z_m(self) -> float:
        return self.grasp_z_m + self.arm.z.state(self.t)[0]

    @property
    def squeeze_frac(self) -> float:
        return self.squeeze_mm / (2.0 * self.geo.outer_radius_mm(self.contact_mm))

    def refresh_geometry(self) -> None:
        """Recompute the level table, level and slosh parameters for the current squeeze.

        Called by :meth:`step` every :attr:`geometry_every` steps (``geometry_rate_hz``), on the
        physics path alone: what the camera draws never changes the physics."""
        geo = self.geo
        if (
            abs(self.squeeze_mm - self._tab_squeeze) > 2e-3
            or abs(self.contact_mm - self._tab_contact) > 0.05
        ):
            self._tab_squeeze = self.squeeze_mm
            self._tab_contact = self.contact_mm
            self.table_ml = geo.level_table(self.squeeze_mm, self.contact_mm)
            self.capacity_ml = float(self.table_ml[-1])
            self.semi_x, self.semi_y = geo.semi_axes(self.squeeze_mm, self.contact_mm)
        self.level_mm = level_mm(self.table_ml, geo.z_grid, self.volume_ml)
        h = max(self.level_mm, 0.5)
        i = min(int(h / (geo.z_grid[1] - geo.z_grid[0])), len(geo.z_grid) - 1)
        rx, ry = float(self.semi_x[i]), float(self.semi_y[i])
        self._omega_x = slosh_omega_rad_s(rx, h)
        self._omega_y = slosh_omega_rad_s(ry, h)
        self._zeta = slosh_damping_ratio(math.sqrt(rx * ry), self.cfg.liquid)
        # centre-of-mass shift per unit surface slope, planar surface in a cylinder: R^2 / (4 h)
        self._com_kx = (rx * 1e-3) ** 2 / (4 * h * 1e-3)
        self._com_ky = (ry * 1e-3) ** 2 / (4 * h * 1e-3)

    @property
    def slosh_frequency_hz(self) -> tuple[float, float]:
        return self._omega_x / (2 * math.pi), self._omega_y / (2 * math.pi)

    @property
    def slosh_damping(self) -> float:
        return self._zeta

    # -- contact force law -------------------------------------------------------------------

    def _force_from_compression(self, c_mm: float, k_n_per_mm: float) -> tuple[float, float]:
        """Grip force (N) and its slope dF/dc (N/mm) at jaw compression ``c_mm``.

        ``c = d(F) + 2 F / k_s`` with the squeeze ``d(F) = s F / (k s + F)`` and the two skins'
        normal stiffness ``k_s``; solved in closed form (a quadratic in F).
        """
        s = self.geo.saturation_mm
        ks = self.skin_normal_n_per_mm
        a = k_n_per_mm * s
        if c_mm <= 0.0:
            return 0.0, 1.0 / (1.0 / k_n_per_mm + 2.0 / ks)
        b = s + 2.0 * a / ks - c_mm
        disc = math.sqrt(b * b + 8.0 * c_mm * a / ks)
        f = 2.0 * c_mm * a / (b + disc) if b >= 0.0 else (disc - b) * ks / 4.0
        dd = s * a / ((a + f) * (a + f))
        return f, 1.0 / (dd + 2.0 / ks)

    # -- stepping ----------------------------------------------------------------------------

    def step(self) -> None:
        cfg = self.cfg
        dt = self.dt
        self.n += 1
        t = self.n * dt
        self.t = t
        arm = self.arm

        az_p, az_v, az_a = arm.z.state(t)
        ax_p, _, ax_a = arm.x.state(t)
        ay_p, _, ay_a = arm.y.state(t)
        ay_a += arm.lateral_coupling * az_a
        zf = self.grasp_z_m + az_p

        # jaws, then the contact force at the new opening
        self.gripper.step(dt, force_n=self.force_n, stiffness_n_per_mm=self.stiffness_n_per_mm)
        contact = (zf - self.cup_z_m) * 1e3
        geo = self.geo
        was_touching = self.force_n > 0.0
        k = self._k0_n_per_mm
        force, stiff = 0.0, 1.0
        if 0.0 <= contact <= geo.height_mm:
            r = geo.r_bottom_mm + self._taper * contact
            k *= (self._r0_mm / r) ** 3
            compression = 2.0 * r - self.gripper.q_mm
            # jaws already closed past the wall cannot pass it (they rest on the rim or base)
            if was_touching or compression < _REGRASP_MAX_MM:
                force, stiff = self._force_from_compression(compression, k)
        self.force_n = force
        self.stiffness_n_per_mm = stiff
        self.contact_mm = contact
        sat = geo.saturation_mm
        self.squeeze_mm = sat * force / (k * sat + force) if force > 0.0 else 0.0

        # pump and liquid bookkeeping
        out = self.pump.step(t, dt)
        self.nozzle_flow_ml_s = out
        m_liq = self.liquid_mass_kg
        surface_z = self.cup_z_m + self.level_mm * 1e-3
        fall_m = max(1e-3, cfg.pump.nozzle_height_mm * 1e-3 - surface_z)
        if out > 0.0:
            self._parcels.append((t + math.sqrt(2.0 * fall_m / G_M_S2), out * dt))
        arrived = 0.0
        parcels = self._parcels
        if parcels and parcels[0][0] <= t:
            under = (
                math.hypot(self.cup_x_m - cfg.pump.nozzle_offset_mm * 1e-3, self.cup_y_m) * 1e3
                < geo.r_top_mm - 3.0
            )
            while parcels and parcels[0][0] <= t:
                ml = parcels.popleft()[1]
                if under:
                    arrived += ml
                else:
                    self.spilled_ml += ml
            if arrived > 0.0:
                room = max(0.0, self.capacity_ml - self.volume_ml)
                kept = min(arrived, room)
                self.volume_ml += kept
                self.spilled_ml += arrived - kept
        self.inflow_ml_s = arrived / dt
        rho = cfg.liquid.density_kg_m3
        jet_n = rho * self.inflow_ml_s * 1e-6 * math.sqrt(2.0 * G_M_S2 * fall_m)

        # vertical dynamics of the cup
        m = self.cup_mass_kg + m_liq
        z0, v0 = self.cup_z_m, self.cup_vz
        kt = self.k_t_n_per_m
        shear = 0.0
        if force > 0.0:
            if not was_touching:
                self.anchor_m = zf - z0
                self.slip_dir = 0
            ct = 2.0 * cfg.contact.tangential_damping_ratio * math.sqrt(kt * m)
            if self.slip_dir == 0:
                v1 = (
                    m * v0 / dt
                    + 2 * kt * (zf - z0 - self.anchor_m)
                    + 2 * ct * az_v
                    - m * G_M_S2
                    - jet_n
                ) / (m / dt + 2 * kt * dt + 2 * ct)
                z1 = z0 + dt * v1
                if z1 < 0.0:
                    z1, v1 = 0.0, 0.0
                shear = kt * (zf - z1 - self.anchor_m) + ct * (az_v - v1)
                if shear > self.mu_s_down * force:
                    self.slip_dir = 1
                elif shear < -self.mu_s_up * force:
                    self.slip_dir = -1
            if self.slip_dir != 0:
                shear = self.mu_k_down * force if self.slip_dir > 0 else -self.mu_k_up * force
                v1 = v0 + dt * (2.0 * shear / m - G_M_S2 - jet_n / m)
                z1 = z0 + dt * v1
                if z1 < 0.0:
                    z1, v1 = 0.0, 0.0
                v_rel = v1 - az_v
                self.slide_speed_m_s = abs(v_rel)
                if (self.slip_dir > 0 and v_rel >= 0.0) or (self.slip_dir < 0 and v_rel <= 0.0):
                    self.slip_dir = 0
                    self.slide_speed_m_s = 0.0
                self.anchor_m = zf - z1 - shear / kt
            else:
                self.slide_speed_m_s = 0.0
            self.cup_x_m, self.cup_y_m = ax_p, ay_p
            self.cup_ax, self.cup_ay = ax_a, ay_a
        else:
            self.slip_dir = 0
            self.slide_speed_m_s = 0.0
            v1 = v0 - dt * (G_M_S2 + jet_n / m)
            z1 = z0 + dt * v1
            if z1 < 0.0:
                z1, v1 = 0.0, 0.0
            self.cup_ax = self.cup_ay = 0.0
        self.cup_z_m, self.cup_vz = z1, v1
        self.shear_n = shear

        # free surface; the jet's random forcing (coloured noise) is updated every few steps
        if self.volume_ml > 0.5:
            if self.n % _JET_EVERY == 0 and (
                self.inflow_ml_s > 0.0 or self._jet_x != 0.0 or self._jet_y != 0.0
            ):
                self._update_jet(jet_n, m_liq)
            z = self._zeta
            wx, wy = self._omega_x, self._omega_y
            self._accx = -2 * z * wx * self._vx - wx * wx * (
                self.slope_x + self.cup_ax / G_M_S2 - self._jet_x
            )
            self._accy = -2 * z * wy * self._vy - wy * wy * (
                self.slope_y + self.cup_ay / G_M_S2 - self._jet_y
            )
            self._vx += dt * self._accx
            self._vy += dt * self._accy
            self.slope_x = min(max(self.slope_x + dt * self._vx, -_SLOPE_MAX), _SLOPE_MAX)
            self.slope_y = min(max(self.slope_y + dt * self._vy, -_SLOPE_MAX), _SLOPE_MAX)
        else:
            self.slope_x = self.slope_y = self._vx = self._vy = self._accx = self._accy = 0.0

        # loads on the skin's pad (finger at -x) and their creep
        if force > 0.0:
            fx = m * self.cup_ax + m_liq * self._com_kx * self._accx
            fy = m * self.cup_ay + m_liq * self._com_ky * self._accy
            n_load = max(0.0, force + 0.5 * fx)
            tx = shear
            ty = -0.5 * fy
            tq = 0.5 * m_liq * G_M_S2 * self._com_ky * self.slope_y * 1e3
        else:
            n_load = tx = ty = tq = 0.0
        self.load_normal_n, self.load_shear_x_n, self.load_shear_y_n, self.load_torque_nmm = (
            n_load,
            tx,
            ty,
            tq,
        )
        skin = cfg.skin
        beta = skin.creep_fraction
        a = dt / (skin.creep_time_constant_s + dt)
        lp = self._lp
        lp[0] += a * (n_load - lp[0])
        lp[1] += a * (tx - lp[1])
        lp[2] += a * (ty - lp[2])
        lp[3] += a * (tq - lp[3])
        self.creep_normal_n = (1 - beta) * n_load + beta * lp[0]
        self.creep_shear_x_n = (1 - beta) * tx + beta * lp[1]
        self.creep_shear_y_n = (1 - beta) * ty + beta * lp[2]
        self.creep_torque_nmm = (1 - beta) * tq + beta * lp[3]

        if (
            self.slip_dir != 0
            or self._slip_active
            or self._deform_active
            or self.squeeze_mm > self._deform_watch_mm
        ):
            self._detect_events(force)

        # the quasi-static geometry follows the squeeze and the volume at its own fixed rate
        if self.n % self.geometry_every == 0:
            self.refresh_geometry()

    def _update_jet(self, jet_n: float, m_liq: float) -> None:
        jet_sd = min(
            0.2, self.cfg.liquid.jet_disturbance_frac * jet_n / (max(m_liq, 5e-3) * G_M_S2)
        )
        a = _JET_EVERY * self.dt / _JET_TAU_S
        if jet_sd > 0.0:
            gain = jet_sd * math.sqrt(2.0 * a)
            self._jet_x += -a * self._jet_x + gain * self._liquid_normal()
            self._jet_y += -a * self._jet_y + gain * self._liquid_normal()
        else:
            self._jet_x *= 1.0 - a
            self._jet_y *= 1.0 - a
            if abs(self._jet_x) + abs(self._jet_y) < 1e-7:
                self._jet_x = self._jet_y = 0.0

    def _detect_events(self, force: float) -> None:
        ct = self.cfg.contact
        t = self.t
        releasing = self.gripper.target_mm > self.gripper.q_mm
        if self.slip_dir != 0 and self.slide_speed_m_s * 1e3 > ct.slip_speed_mm_s:
            if not self._slip_active and not releasing:
                self._slip_active = True
                self.slip_count += 1
                way = "down" if self.slip_dir > 0 else "up"
                self.events.append(
                    Event(
                        "slip",
                        self.n,
                        f"cup slipping {way} in the grasp: shear {abs(self.shear_n):.2f} N per pad at the "
                        f"friction limit, grip {force:.2f} N, load {self.cup_mass_kg * 1e3 + self.volume_ml * self.cfg.liquid.density_kg_m3 * 1e-3:.0f} g",
                    )
                )
            self._last_slide_t = t
        elif self._slip_active and t - self._last_slide_t > ct.event_hold_s:
            self._slip_active = False
        limit = self.cfg.cup.deformation_limit_frac
        frac = self.squeeze_frac
        if not self._deform_active and frac > limit:
            self._deform_active = True
            self.deformation_count += 1
            self.events.append(
                Event(
                    "deformation",
                    self.n,
                    f"excessive cup deformation: diameter reduced {frac * 100:.1f}% (limit {limit * 100:.0f}%) "
                    f"at grip {force:.2f} N",
                )
            )
        elif self._deform_active and frac < 0.9 * limit:
            self._deform_active = False

    # -- summaries ---------------------------------------------------------------------------

    def sink_mm(self) -> float:
        """How far the cup has slid down through the pads since the grasp began, mm."""
        return self.contact_mm - (
            self.cfg.cup.grasp_height_mm + self.draws.contact_offset_along_gravity_mm
        )
