"""The simulated rig's config: one dataclass per subsystem, every default documented.

``docs/simulation.md`` gives the source of every default; ``configs/sim_default.toml`` lists
every key with a comment. A config is read with :meth:`SimConfig.from_toml` or
:meth:`SimConfig.from_dict` (the ``[sim]`` table of a rig config); unknown keys, wrong types
and out-of-range values raise :class:`schemas.errors.ConfigError` naming the dotted key.
Lengths in the names' units (mm unless ``_m``), forces in N, fields in microtesla (uT).
"""

from __future__ import annotations

import difflib
import math
import tomllib
import types
import typing
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

from schemas.errors import ConfigError
from schemas.files import CONFIG_FILE_LIMIT, FileReadError, read_regular
from schemas.metadata import MAX_VOLUME_ML


@dataclass(slots=True)
class CupConfig:
    """The container: a thin-walled polypropylene frustum, compliant under grip."""

    name: str = "pp-cup-50-70x90"
    bottom_diameter_mm: float = 50.0
    top_diameter_mm: float = 70.0
    height_mm: float = 90.0
    mass_g: float = 10.0
    wall_density_g_cm3: float = 0.905
    """Polypropylene; with the mass and surface area it fixes the wall thickness."""
    youngs_modulus_mpa: float = 1500.0
    """Polypropylene homopolymer, 1.3-1.8 GPa."""
    constraint_factor: float = 2.0
    """Stiffening of the free-ring squeeze stiffness by the base and the rolled rim."""
    squeeze_saturation_mm: float = 20.0
    """Diameter reduction the squeeze approaches at very high force (walls meet the pads)."""
    perimeter_retention: float = 0.8
    """1 = the squeezed section keeps its perimeter (pure ovalisation); lower = the pads dent it."""
    grasp_height_mm: float = 45.0
    """Nominal height of the pad centre above the cup's base."""
    deformation_limit_frac: float = 0.10
    """Diameter reduction, as a fraction of the local diameter, counted as excessive."""
    contact_angle_deg: float = 95.0
    """Water on polypropylene (hydrophobic): the meniscus is slightly depressed."""


@dataclass(slots=True)
class LiquidConfig:
    """Water (optionally dyed for the camera)."""

    density_kg_m3: float = 998.0
    kinematic_viscosity_m2_s: float = 1.0e-6
    surface_tension_n_m: float = 0.072
    contact_line_damping_ratio: float = 0.01
    """Slosh damping added to the boundary-layer value by the moving contact line."""
    jet_disturbance_frac: float = 0.5
    """Fraction of the inflow jet's momentum flux acting as random horizontal forcing."""
    color_bgr: tuple[int, int, int] = (175, 105, 35)
    """Dyed water as the camera sees it (B, G, R), before lighting."""
    opacity: float = 0.55


@dataclass(slots=True)
class PumpConfig:
    """A small peristaltic pump and its nozzle above the cup."""

    nominal_flow_ml_s: float = 5.0
    min_flow_ml_s: float = 2.0
    max_flow_ml_s: float = 15.0
    on_latency_s: float = 0.10
    """Command to motor start (relay, controller loop)."""
    off_latency_s: float = 0.05
    ramp_time_constant_s: float = 0.10
    """First-order spin-up / spin-down of the motor and tube."""
    flow_noise_frac: float = 0.03
    """Slow flow wander (tube wear, supply head), standard deviation, fraction of flow."""
    flow_noise_time_constant_s: float = 0.5
    pulsation_frac: float = 0.08
    """Roller pulsation amplitude, fraction of flow."""
    pulsation_hz: float = 6.0
    """3 rollers at 120 rpm."""
    calibration_sd_frac: float = 0.03
    """Per-trial error of the delivered flow against the commanded flow."""
    nozzle_height_mm: float = 200.0
    """Nozzle tip above the table."""
    nozzle_offset_mm: float = 8.0
    """Nozzle tip from the cup axis, along the grasp axis (the jet lands off-centre)."""
    nozzle_diameter_mm: float = 3.0


@dataclass(slots=True)
class GripperConfig:
    """A force-controlled parallel gripper (stroke and speeds of a Robotiq 2F-85)."""

    stroke_mm: float = 85.0
    min_speed_m_s: float = 0.020
    max_speed_m_s: float = 0.150
    max_force_n: float = 20.0
    nominal_force_n: float = 4.0
    """Grip force the protocol commands when the trial does not set one."""
    force_perturbation_sd_n: float = 0.25
    """Per-trial error of the applied force against the command."""
    force_time_constant_s: float = 0.08
    """Closed-loop time constant of the force regulation once in contact."""
    force_reading_noise_n: float = 0.05
    """Noise of the gripper's own force estimate (GripperState.force_n)."""
    finger_width_mm: float = 20.0
    finger_thickness_mm: float = 8.0


@dataclass(slots=True)
class ContactConfig:
    """Friction and contact between the skin and the cup wall."""

    mu_static: float = 0.9
    mu_kinetic: float = 0.7
    mu_sd_frac: float = 0.08
    """Per-trial variation of both coefficients (surface state, moisture)."""
    tangential_damping_ratio: float = 0.3
    contact_offset_sd_mm: float = 1.5
    """Per-trial offset of the contact on the pad (along gravity and along the finger)."""
    contact_offset_max_mm: float = 4.0
    slip_speed_mm_s: float = 1.0
    """Relative sliding faster than this counts as slip."""
    event_hold_s: float = 0.3
    """A slip episode ends after this long without sliding (one SLIP event per episode)."""


@dataclass(slots=True)
class SkinConfig:
    """The magnetic skin: a 3x3 Hall array under a magnetized film on silicone, on one finger."""

    sensor_id: str = "sim-skin-0"
    rate_hz: float = 10.0
    pad_size_mm: float = 18.0
    taxel_pitch_mm: float = 6.0
    silicone_thickness_mm: float = 2.0
    silicone_youngs_modulus_mpa: float = 0.1
    """Ecoflex 00-30 class silicone."""
    bulge_coefficient: float = 0.3
    """Lateral outflow of the incompressible layer per unit compression gradient."""
    sensor_depth_mm: float = 0.5
    """Hall element below the silicone (package, adhesive)."""
    patch_field_ut: float = 900.0
    """On-axis field of one taxel's film patch at the Hall element, at rest."""
    sensor_seed: int = 20260101
    """Fixes the physical skin (magnet and sensor imperfections), the same in every trial."""
    patch_moment_sd_frac: float = 0.08
    patch_tilt_sd_deg: float = 3.0
    patch_position_sd_mm: float = 0.2
    sensor_misalignment_sd_deg: float = 1.0
    axis_gain_sd_frac: float = 0.02
    taper_pressure_gradient: float = 0.3
    """Pressure at the pad's top edge over the mean, minus one (the cup widens upwards)."""
    creep_fraction: float = 0.15
    """Delayed part of the silicone's response (standard linear solid)."""
    creep_time_constant_s: float = 2.0
    noise_xy_ut: float = 1.5
    noise_z_ut: float = 2.4
    outlier_probability: float = 0.003
    """Per frame: one channel carries a read glitch."""
    outlier_max_ut: float = 300.0
    drift_ut_per_sqrt_s: float = 0.3
    drift_time_constant_s: float = 60.0
    offset_sd_ut: float = 8.0
    """Per-trial offset of every channel (remount, temperature)."""
    gain_sd_frac: float = 0.03
    """Per-trial sensitivity change (temperature, film ageing)."""
    grasp_residual_shear_sd_mm: float = 0.012
    """Per-grasp residual displacement of the film, present while in contact (hysteresis)."""
    grasp_residual_compression_sd_mm: float = 0.005


@dataclass(slots=True)
class ArmConfig:
    """The arm carrying the gripper: minimum-jerk moves within speed and acceleration limits."""

    max_speed_m_s: float = 0.25
    max_acceleration_m_s2: float = 2.5
    lateral_coupling: float = 0.05
    """Horizontal acceleration of the tool per unit vertical acceleration (arm compliance)."""


@dataclass(slots=True)
class CameraConfig:
    """A fixed 640x480 colour camera in front of and above the gripper."""

    enabled: bool = True
    """False: a camera-free rig (tactile-only evaluation): no frame is drawn, encoded or
    published; the physics and every other stream are exactly those of the rig with a camera."""
    width: int = 640
    height: int = 480
    fps: float = 30.0
    hfov_deg: float = 70.0
    position_mm: tuple[float, float, float] = (0.0, -230.0, 200.0)
    """World frame: origin on the table under the cup, x along the grasp axis, z up."""
    look_at_mm: tuple[float, float, float] = (0.0, 0.0, 100.0)
    pose_offset_sd_mm: float = 3.0
    pose_offset_sd_deg: float = 1.0
    jitter_px: float = 0.5
    """Per-frame image shake (vibration), standard deviation."""
    jitter_max_px: int = 6
    exposure_sd_frac: float = 0.12
    """Per-trial exposure / lighting level."""
    flicker_frac: float = 0.02
    """Per-frame exposure wander (auto exposure, mains flicker)."""
    white_balance_sd_frac: float = 0.06
    noise_sd_dn: float = 2.0
    """Sensor noise, digital numbers (8 bit)."""
    defocus_max_sigma_px: float = 1.2
    exposure_time_s: float = 0.012
    """Motion blur: image motion during this long."""
    jpeg_quality_min: int = 75
    jpeg_quality_max: int = 95
    clutter_min: int = 3
    clutter_max: int = 8
    cup_color_bgr: tuple[int, int, int] = (225, 228, 230)
    cup_opacity: float = 0.3
    frame_id: str = "camera"


@dataclass(slots=True)
class SimConfig:
    """The whole simulated rig. ``name`` goes into the log as part of ``rig_name``."""

    name: str = "default"
    physics_rate_hz: int = 600
    """Fixed physics steps per second; camera and tactile rates must divide it."""
    geometry_rate_hz: int = 30
    """Refreshes per second of the quasi-static liquid geometry (the level table of the
    squeezed cup, the level, the sloshing modes' frequencies and damping), on the physics path;
    must divide ``physics_rate_hz``."""
    static_volume_max_ml: float = MAX_VOLUME_ML
    """Static trials without a volume draw it uniformly from [0, this]."""
    cup: CupConfig = field(default_factory=CupConfig)
    liquid: LiquidConfig = field(default_factory=LiquidConfig)
    pump: PumpConfig = field(default_factory=PumpConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    skin: SkinConfig = field(default_factory=SkinConfig)
    arm: ArmConfig = field(default_factory=ArmConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SimConfig:
        """Build and validate a config; missing keys take their defaults."""
        config = _build(cls, data, prefix="")
        _validate(config)
        return config

    @classmethod
    def from_toml(cls, path: str | Path) -> SimConfig:
        """Read a TOML file whose top level is this config (``[cup]``, ``[skin]``, ...)."""
        path = Path(path)
        if not path.exists() and not path.is_symlink():
            raise ConfigError(f"{path}: no such sim config file")
        try:
            raw = read_regular(path, limit=CONFIG_FILE_LIMIT, what="sim config")
            data = tomllib.loads(raw.decode("utf-8"))
        except FileReadError as exc:
            raise ConfigError(f"{path}: cannot read sim config: {exc.detail}") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: not valid TOML: {exc}") from None
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
        try:
            return cls.from_dict(data)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples as lists), as written into the trial metadata."""
        return _jsonable(asdict(self))


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [_jsonable(v) for v in value]
    return value


def _build(cls: type, data: Any, *, prefix: str) -> Any:
    where = prefix.rstrip(".") or "the sim config"
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    for key in data:
        if key not in known:
            close = difflib.get_close_matches(str(key), sorted(known), n=1)
            hint = f" (did you mean {prefix}{close[0]}?)" if close else ""
            raise ConfigError(f"unknown key {prefix}{key}{hint}")
    kwargs: dict[str, Any] = {}
    for f in fields(cls):
        if f.name not in data:
            continue
        kind = hints[f.name]
        value = data[f.name]
        name = prefix + f.name
        if isinstance(kind, type) and is_dataclass(kind):
            kwargs[f.name] = _build(kind, value, prefix=name + ".")
        else:
            kwargs[f.name] = _coerce(kind, value, name)
    return cls(**kwargs)


def _coerce(kind: Any, value: Any, name: str) -> Any:
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name}: expected true or false, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name}: expected an integer, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{name}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{name}: expected a finite number, got {value!r}")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    origin = typing.get_origin(kind)
    if origin is tuple:
        args = typing.get_args(kind)
        if not isinstance(value, list | tuple) or len(value) != len(args):
            raise ConfigError(f"{name}: expected a list of {len(args)} numbers, got {value!r}")
        return tuple(
            _coerce(a, v, f"{name}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if isinstance(kind, types.UnionType):  # pragma: no cover - no optional fields today
        raise ConfigError(f"{name}: unsupported type")
    raise ConfigError(f"{name}: unsupported type {kind!r}")  # pragma: no cover


def _check(ok: bool, name: str, rule: str, value: object) -> None:
    if not ok:
        raise ConfigError(f"{name} must be {rule}, got {value!r}")


def _validate(c: SimConfig) -> None:
    def positive(section: object, prefix: str, *names: str) -> None:
        for n in names:
            v = getattr(section, n)
            _check(v > 0, f"{prefix}.{n}", "> 0", v)

    def non_negative(section: object, prefix: str, *names: str) -> None:
        for n in names:
            v = getattr(section, n)
            _check(v >= 0, f"{prefix}.{n}", ">= 0", v)

    def fraction(section: object, prefix: str, *names: str) -> None:
        for n in names:
            v = getattr(section, n)
            _check(0 <= v <= 1, f"{prefix}.{n}", "between 0 and 1", v)

    _check(c.physics_rate_hz >= 100, "physics_rate_hz", ">= 100", c.physics_rate_hz)
    _check(
        c.geometry_rate_hz > 0 and c.physics_rate_hz % c.geometry_rate_hz == 0,
        "geometry_rate_hz",
        f"> 0 and divide physics_rate_hz ({c.physics_rate_hz})",
        c.geometry_rate_hz,
    )
    for rate_name, rate in (("camera.fps", c.camera.fps), ("skin.rate_hz", c.skin.rate_hz)):
        steps = c.physics_rate_hz / rate if rate > 0 else 0.0
        _check(
            rate > 0 and abs(steps - round(steps)) < 1e-9,
            rate_name,
            f"> 0 and divide physics_rate_hz ({c.physics_rate_hz})",
            rate,
        )
    _check(c.static_volume_max_ml >= 0, "static_volume_max_ml", ">= 0", c.static_volume_max_ml)

    cup = c.cup
    positive(
        cup,
        "cup",
        "bottom_diameter_mm",
        "top_diameter_mm",
        "height_mm",
        "mass_g",
        "wall_density_g_cm3",
        "youngs_modulus_mpa",
        "constraint_factor",
        "squeeze_saturation_mm",
        "deformation_limit_frac",
    )
    _check(
        cup.top_diameter_mm >= cup.bottom_diameter_mm,
        "cup.top_diameter_mm",
        f">= cup.bottom_diameter_mm ({cup.bottom_diameter_mm})",
        cup.top_diameter_mm,
    )
    fraction(cup, "cup", "perimeter_retention")
    _check(
        0 < cup.grasp_height_mm < cup.height_mm,
        "cup.grasp_height_mm",
        f"inside the cup (0-{cup.height_mm})",
        cup.grasp_height_mm,
    )
    _check(
        0 < cup.contact_angle_deg < 180,
        "cup.contact_angle_deg",
        "in (0, 180)",
        cup.contact_angle_deg,
    )

    liq = c.liquid
    positive(liq, "liquid", "density_kg_m3", "kinematic_viscosity_m2_s", "surface_tension_n_m")
    non_negative(liq, "liquid", "contact_line_damping_ratio", "jet_disturbance_frac")
    fraction(liq, "liquid", "opacity")
    _colour(liq.color_bgr, "liquid.color_bgr")

    pump = c.pump
    positive(
        pump,
        "pump",
        "nominal_flow_ml_s",
        "min_flow_ml_s",
        "max_flow_ml_s",
        "ramp_time_constant_s",
        "flow_noise_time_constant_s",
        "pulsation_hz",
        "nozzle_height_mm",
        "nozzle_diameter_mm",
    )
    non_negative(
        pump,
        "pump",
        "on_latency_s",
        "off_latency_s",
        "flow_noise_frac",
        "pulsation_frac",
        "calibration_sd_frac",
        "nozzle_offset_mm",
    )
    _check(
        pump.min_flow_ml_s <= pump.nominal_flow_ml_s <= pump.max_flow_ml_s,
        "pump.nominal_flow_ml_s",
        f"within [{pump.min_flow_ml_s}, {pump.max_flow_ml_s}]",
        pump.nominal_flow_ml_s,
    )
    _check(
        pump.nozzle_height_mm > cup.height_mm,
        "pump.nozzle_height_mm",
        f"above the cup ({cup.height_mm} mm)",
        pump.nozzle_height_mm,
    )

    g = c.gripper
    positive(
        g,
        "gripper",
        "stroke_mm",
        "min_speed_m_s",
        "max_speed_m_s",
        "max_force_n",
        "force_time_constant_s",
        "finger_width_mm",
        "finger_thickness_mm",
    )
    non_negative(
        g, "gripper", "force_perturbation_sd_n", "force_reading_noise_n", "nominal_force_n"
    )
    _check(
        g.stroke_mm > cup.top_diameter_mm,
        "gripper.stroke_mm",
        f"wider than the cup ({cup.top_diameter_mm} mm)",
        g.stroke_mm,
    )
    _check(
        g.min_speed_m_s <= g.max_speed_m_s,
        "gripper.min_speed_m_s",
        f"<= gripper.max_speed_m_s ({g.max_speed_m_s})",
        g.min_speed_m_s,
    )
    _check(
        g.nominal_force_n <= g.max_force_n,
        "gripper.nominal_force_n",
        f"<= gripper.max_force_n ({g.max_force_n})",
        g.nominal_force_n,
    )

    ct = c.contact
    positive(ct, "contact", "mu_static", "mu_kinetic", "slip_speed_mm_s")
    non_negative(
        ct,
        "contact",
        "mu_sd_frac",
        "tangential_damping_ratio",
        "contact_offset_sd_mm",
        "contact_offset_max_mm",
        "event_hold_s",
    )
    _check(
        ct.mu_kinetic <= ct.mu_static,
        "contact.mu_kinetic",
        f"<= contact.mu_static ({ct.mu_static})",
        ct.mu_kinetic,
    )

    s = c.skin
    positive(
        s,
        "skin",
        "rate_hz",
        "pad_size_mm",
        "taxel_pitch_mm",
        "silicone_thickness_mm",
        "silicone_youngs_modulus_mpa",
        "patch_field_ut",
        "creep_time_constant_s",
        "drift_time_constant_s",
    )
    non_negative(
        s,
        "skin",
        "bulge_coefficient",
        "sensor_depth_mm",
        "patch_moment_sd_frac",
        "patch_tilt_sd_deg",
        "patch_position_sd_mm",
        "sensor_misalignment_sd_deg",
        "axis_gain_sd_frac",
        "taper_pressure_gradient",
        "noise_xy_ut",
        "noise_z_ut",
        "outlier_max_ut",
        "drift_ut_per_sqrt_s",
        "offset_sd_ut",
        "gain_sd_frac",
        "grasp_residual_shear_sd_mm",
        "grasp_residual_compression_sd_mm",
    )
    fraction(s, "skin", "creep_fraction", "outlier_probability")
    _check(
        3 * s.taxel_pitch_mm <= s.pad_size_mm + 1e-9,
        "skin.taxel_pitch_mm",
        f"<= skin.pad_size_mm / 3 ({s.pad_size_mm / 3:g})",
        s.taxel_pitch_mm,
    )
    _check(
        s.pad_size_mm < cup.height_mm,
        "skin.pad_size_mm",
        f"< cup.height_mm ({cup.height_mm})",
        s.pad_size_mm,
    )

    a = c.arm
    positive(a, "arm", "max_speed_m_s", "max_acceleration_m_s2")
    non_negative(a, "arm", "lateral_coupling")

    cam = c.camera
    _check(16 <= cam.width <= 4096, "camera.width", "in 16-4096", cam.width)
    _check(16 <= cam.height <= 4096, "camera.height", "in 16-4096", cam.height)
    _check(10 <= cam.hfov_deg <= 150, "camera.hfov_deg", "in 10-150", cam.hfov_deg)
    non_negative(
        cam,
        "camera",
        "pose_offset_sd_mm",
        "pose_offset_sd_deg",
        "jitter_px",
        "jitter_max_px",
        "exposure_sd_frac",
        "flicker_frac",
        "white_balance_sd_frac",
        "noise_sd_dn",
        "defocus_max_sigma_px",
        "exposure_time_s",
        "clutter_min",
    )
    fraction(cam, "camera", "cup_opacity")
    _check(
        1 <= cam.jpeg_quality_min <= cam.jpeg_quality_max <= 100,
        "camera.jpeg_quality_min",
        f"in 1..camera.jpeg_quality_max ({cam.jpeg_quality_max}) <= 100",
        cam.jpeg_quality_min,
    )
    _check(
        cam.clutter_min <= cam.clutter_max <= 30,
        "camera.clutter_max",
        f"in camera.clutter_min ({cam.clutter_min})..30",
        cam.clutter_max,
    )
    _check(cam.noise_sd_dn <= 20, "camera.noise_sd_dn", "<= 20", cam.noise_sd_dn)
    dist = math.dist(cam.position_mm, cam.look_at_mm)
    _check(dist > 50, "camera.look_at_mm", "at least 50 mm from camera.position_mm", cam.look_at_mm)
    _colour(cam.cup_color_bgr, "camera.cup_color_bgr")


def _colour(value: tuple[int, int, int], name: str) -> None:
    _check(all(0 <= v <= 255 for v in value), name, "three values in 0-255", value)
