"""The sections of the simulated rig's config: one dataclass per subsystem.

Each field's range lives in its metadata (:func:`schemas.settings.setting`), checked by the one
loader; rules across fields are in :mod:`rigs.sim.config`. ``docs/simulation.md`` gives the
source of every default (a test compares its tables with these fields). Lengths in the names'
units (mm unless ``_m``), forces in N, fields in microtesla (uT).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from schemas.settings import setting


def positive(default: float) -> Any:
    """A value that must be above 0 (a size, a rate, a time constant)."""
    return setting(default, above=0)


def non_negative(default: float) -> Any:
    """A value that may be 0 (a spread, a latency, an offset) but not below."""
    return setting(default, low=0)


def fraction(default: float) -> Any:
    """A fraction or probability, 0 to 1."""
    return setting(default, low=0, high=1)


@dataclass(slots=True)
class CupConfig:
    """The container: a thin-walled polypropylene frustum, compliant under grip."""

    name: str = "pp-cup-50-70x90"
    bottom_diameter_mm: float = positive(50.0)
    top_diameter_mm: float = positive(70.0)
    height_mm: float = positive(90.0)
    mass_g: float = positive(10.0)
    wall_density_g_cm3: float = positive(0.905)
    """Polypropylene; with the mass and surface area it fixes the wall thickness."""
    youngs_modulus_mpa: float = positive(1500.0)
    """Polypropylene homopolymer, 1.3-1.8 GPa."""
    constraint_factor: float = positive(2.0)
    """Stiffening of the free-ring squeeze stiffness by the base and the rolled rim."""
    squeeze_saturation_mm: float = positive(20.0)
    """Diameter reduction the squeeze approaches at very high force (walls meet the pads)."""
    perimeter_retention: float = fraction(0.8)
    """1 = the squeezed section keeps its perimeter (pure ovalisation); lower = the pads dent it."""
    grasp_height_mm: float = setting(45.0, above=0)
    """Nominal height of the pad centre above the cup's base."""
    deformation_limit_frac: float = positive(0.10)
    """Diameter reduction, as a fraction of the local diameter, counted as excessive."""
    contact_angle_deg: float = setting(95.0, above=0, below=180)
    """Water on polypropylene (hydrophobic): the meniscus is slightly depressed."""


@dataclass(slots=True)
class LiquidConfig:
    """Water (optionally dyed for the camera)."""

    density_kg_m3: float = positive(998.0)
    kinematic_viscosity_m2_s: float = positive(1.0e-6)
    surface_tension_n_m: float = positive(0.072)
    contact_line_damping_ratio: float = non_negative(0.01)
    """Slosh damping added to the boundary-layer value by the moving contact line."""
    jet_disturbance_frac: float = non_negative(0.5)
    """Fraction of the inflow jet's momentum flux acting as random horizontal forcing."""
    color_bgr: tuple[int, int, int] = setting((175, 105, 35), low=0, high=255)
    """Dyed water as the camera sees it (B, G, R), before lighting."""
    opacity: float = fraction(0.55)


@dataclass(slots=True)
class SimPumpConfig:
    """A small peristaltic pump and its nozzle above the cup."""

    nominal_flow_ml_s: float = positive(5.0)
    min_flow_ml_s: float = positive(2.0)
    max_flow_ml_s: float = positive(15.0)
    on_latency_s: float = non_negative(0.10)
    """Command to motor start (relay, controller loop)."""
    off_latency_s: float = non_negative(0.05)
    ramp_time_constant_s: float = positive(0.10)
    """First-order spin-up / spin-down of the motor and tube."""
    flow_noise_frac: float = non_negative(0.03)
    """Slow flow wander (tube wear, supply head), standard deviation, fraction of flow."""
    flow_noise_time_constant_s: float = positive(0.5)
    pulsation_frac: float = non_negative(0.08)
    """Roller pulsation amplitude, fraction of flow."""
    pulsation_hz: float = positive(6.0)
    """3 rollers at 120 rpm."""
    calibration_sd_frac: float = non_negative(0.03)
    """Per-trial error of the delivered flow against the commanded flow."""
    nozzle_height_mm: float = positive(200.0)
    """Nozzle tip above the table."""
    nozzle_offset_mm: float = non_negative(8.0)
    """Nozzle tip from the cup axis, along the grasp axis (the jet lands off-centre)."""
    nozzle_diameter_mm: float = positive(3.0)

    @property
    def calibration_tolerance_frac(self) -> float:
        """The tolerance the simulated pump states to the protocol: 4 standard deviations of
        its calibration error (:data:`CALIBRATION_TOLERANCE_SD`; 0.12 at the default 3 %)."""
        return CALIBRATION_TOLERANCE_SD * self.calibration_sd_frac


CALIBRATION_TOLERANCE_SD = 4.0
"""The simulated pump's stated calibration tolerance, in standard deviations of its per-trial
calibration error: a world beyond it comes once in about 16,000."""


@dataclass(slots=True)
class SimGripperConfig:
    """A force-controlled parallel gripper (stroke and speeds of a Robotiq 2F-85)."""

    stroke_mm: float = positive(85.0)
    min_speed_m_s: float = positive(0.020)
    max_speed_m_s: float = positive(0.150)
    max_force_n: float = positive(20.0)
    nominal_force_n: float = non_negative(4.0)
    """Grip force the protocol commands when the trial does not set one."""
    force_perturbation_sd_n: float = non_negative(0.25)
    """Per-trial error of the applied force against the command."""
    force_time_constant_s: float = positive(0.08)
    """Closed-loop time constant of the force regulation once in contact."""
    force_reading_noise_n: float = non_negative(0.05)
    """Noise of the gripper's own force estimate (GripperState.force_n)."""
    finger_width_mm: float = positive(20.0)
    finger_thickness_mm: float = positive(8.0)


@dataclass(slots=True)
class ContactConfig:
    """Friction and contact between the skin and the cup wall."""

    mu_static: float = positive(0.9)
    mu_kinetic: float = positive(0.7)
    mu_sd_frac: float = non_negative(0.08)
    """Per-trial variation of both coefficients (surface state, moisture)."""
    tangential_damping_ratio: float = non_negative(0.3)
    contact_offset_sd_mm: float = non_negative(1.5)
    """Per-trial offset of the contact on the pad (along gravity and along the finger)."""
    contact_offset_max_mm: float = non_negative(4.0)
    slip_speed_mm_s: float = positive(1.0)
    """Relative sliding faster than this counts as slip."""
    event_hold_s: float = non_negative(0.3)
    """A slip episode ends after this long without sliding (one SLIP event per episode)."""


@dataclass(slots=True)
class SkinConfig:
    """The magnetic skin: a 3x3 Hall array under a magnetized film on silicone, on one finger."""

    sensor_id: str = ""
    """The skin unit's identity in the log's tactile frames; "" (the default): derived from
    ``sensor_seed`` (:attr:`skin_id`), because the seed is what makes the physical unit, so that
    another unit always gets another id."""
    rate_hz: float = positive(10.0)
    pad_size_mm: float = positive(18.0)
    taxel_pitch_mm: float = positive(6.0)
    silicone_thickness_mm: float = positive(2.0)
    silicone_youngs_modulus_mpa: float = positive(0.1)
    """Ecoflex 00-30 class silicone."""
    bulge_coefficient: float = non_negative(0.3)
    """Lateral outflow of the incompressible layer per unit compression gradient."""
    sensor_depth_mm: float = non_negative(0.5)
    """Hall element below the silicone (package, adhesive)."""
    patch_field_ut: float = positive(900.0)
    """On-axis field of one taxel's film patch at the Hall element, at rest."""
    sensor_seed: int = 20260101
    """Fixes the physical skin (magnet and sensor imperfections), the same in every trial."""
    patch_moment_sd_frac: float = non_negative(0.08)
    patch_tilt_sd_deg: float = non_negative(3.0)
    patch_position_sd_mm: float = non_negative(0.2)
    sensor_misalignment_sd_deg: float = non_negative(1.0)
    axis_gain_sd_frac: float = non_negative(0.02)
    taper_pressure_gradient: float = non_negative(0.3)
    """Pressure at the pad's top edge over the mean, minus one (the cup widens upwards)."""
    creep_fraction: float = fraction(0.15)
    """Delayed part of the silicone's response (standard linear solid)."""
    creep_time_constant_s: float = positive(2.0)
    noise_xy_ut: float = non_negative(1.5)
    noise_z_ut: float = non_negative(2.4)
    outlier_probability: float = fraction(0.003)
    """Per frame: one channel carries a read glitch."""
    outlier_max_ut: float = non_negative(300.0)
    drift_ut_per_sqrt_s: float = non_negative(0.3)
    drift_time_constant_s: float = positive(60.0)
    offset_sd_ut: float = non_negative(8.0)
    """Per-trial offset of every channel (remount, temperature)."""
    gain_sd_frac: float = non_negative(0.03)
    """Per-trial sensitivity change (temperature, film ageing)."""
    grasp_residual_shear_sd_mm: float = non_negative(0.012)
    """Per-grasp residual displacement of the film, present while in contact (hysteresis)."""
    grasp_residual_compression_sd_mm: float = non_negative(0.005)

    @property
    def skin_id(self) -> str:
        """``sensor_id``, or ``sim-skin-<sensor_seed>`` when it is not set."""
        return self.sensor_id or f"sim-skin-{self.sensor_seed}"


@dataclass(slots=True)
class SimArmConfig:
    """The arm carrying the gripper: minimum-jerk moves within speed and acceleration limits."""

    max_speed_m_s: float = positive(0.25)
    max_acceleration_m_s2: float = positive(2.5)
    lateral_coupling: float = non_negative(0.05)
    """Horizontal acceleration of the tool per unit vertical acceleration (arm compliance)."""


@dataclass(slots=True)
class SimCameraConfig:
    """A fixed 640x480 colour camera in front of and above the gripper."""

    enabled: bool = True
    """False: a camera-free rig (tactile-only evaluation): no frame is drawn, encoded or
    published; the physics and every other stream are exactly those of the rig with a camera."""
    width: int = setting(640, low=16, high=4096)
    height: int = setting(480, low=16, high=4096)
    fps: float = positive(30.0)
    hfov_deg: float = setting(70.0, low=10, high=150)
    position_mm: tuple[float, float, float] = (0.0, -230.0, 200.0)
    """World frame: origin on the table under the cup, x along the grasp axis, z up."""
    look_at_mm: tuple[float, float, float] = (0.0, 0.0, 100.0)
    pose_offset_sd_mm: float = non_negative(3.0)
    pose_offset_sd_deg: float = non_negative(1.0)
    jitter_px: float = non_negative(0.5)
    """Per-frame image shake (vibration), standard deviation."""
    jitter_max_px: int = non_negative(6)
    exposure_sd_frac: float = non_negative(0.12)
    """Per-trial exposure / lighting level."""
    flicker_frac: float = non_negative(0.02)
    """Per-frame exposure wander (auto exposure, mains flicker)."""
    white_balance_sd_frac: float = non_negative(0.06)
    noise_sd_dn: float = setting(2.0, low=0, high=20)
    """Sensor noise, digital numbers (8 bit)."""
    defocus_max_sigma_px: float = non_negative(1.2)
    exposure_time_s: float = non_negative(0.012)
    """Motion blur: image motion during this long."""
    jpeg_quality_min: int = setting(75, low=1, high=100)
    jpeg_quality_max: int = setting(95, low=1, high=100)
    clutter_min: int = non_negative(3)
    clutter_max: int = setting(8, low=0, high=30)
    cup_color_bgr: tuple[int, int, int] = setting((225, 228, 230), low=0, high=255)
    cup_opacity: float = fraction(0.3)
    frame_id: str = "camera"


def fault_time(default: float | None = None) -> Any:
    """A fault's start, seconds after the trial's pump is first switched on; None (TOML:
    ``"off"``, or the key left out) = the fault never happens."""
    return setting(default, low=0, none_word="off")


@dataclass(slots=True)
class SimFaultsConfig:
    """Sensor faults injected into a trial, to test the closed loop's fail-safes; all off.

    Times are seconds after the pump is first switched on in the trial (the log time of the
    first ``PumpState`` with ``on``); a trial whose pump never runs has no faults. With every
    key off the rig is the rig without faults, byte for byte."""

    skin_freeze_after_s: float | None = fault_time()
    """From then on every tactile frame repeats the last one before it (frozen firmware)."""
    skin_silent_after_s: float | None = fault_time()
    """No tactile frame is published for ``skin_silent_s`` from then on (a stalled link)."""
    skin_silent_s: float | None = setting(None, above=0, none_word="off")
    """How long the skin stays silent; goes with ``skin_silent_after_s``."""
    skin_glitch_after_s: float | None = fault_time()
    """One second of frames with several taxels at the ADC's full scale (a loose bus line)."""
    camera_freeze_after_s: float | None = fault_time()
    """From then on every camera frame repeats the JPEG bytes of the last one before it."""
