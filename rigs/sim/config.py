"""The simulated rig's config: :class:`SimConfig`, its sections, and the rules across them.

The sections (one dataclass per subsystem, each field's range in its metadata) are in
:mod:`rigs.sim.config_sections`; ``docs/simulation.md`` gives the source of every default and
``configs/sim_default.toml`` lists every key with a comment. A config is read with
:meth:`SimConfig.from_toml` or :meth:`SimConfig.from_dict` (the ``[sim]`` table of a rig
config) through :func:`schemas.settings.load_settings`: unknown keys, wrong types and
out-of-range values raise one :class:`schemas.errors.ConfigError` line naming the file, the
table and the key. The rules that relate keys to each other are :func:`_validate`'s.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from rigs.sim.config_sections import (
    ContactConfig,
    CupConfig,
    LiquidConfig,
    SimArmConfig,
    SimCameraConfig,
    SimGripperConfig,
    SimPumpConfig,
    SkinConfig,
    non_negative,
    positive,
)
from schemas.metadata import MAX_VOLUME_ML
from schemas.settings import fail, load_settings, read_toml, setting

__all__ = [
    "ContactConfig",
    "CupConfig",
    "LiquidConfig",
    "SimArmConfig",
    "SimCameraConfig",
    "SimConfig",
    "SimGripperConfig",
    "SimPumpConfig",
    "SkinConfig",
]


@dataclass(slots=True)
class SimConfig:
    """The whole simulated rig. ``name`` goes into the log as part of ``rig_name``."""

    name: str = "default"
    physics_rate_hz: int = setting(600, low=100)
    """Fixed physics steps per second; camera and tactile rates must divide it."""
    geometry_rate_hz: int = positive(30)
    """Refreshes per second of the quasi-static liquid geometry (the level table of the
    squeezed cup, the level, the sloshing modes' frequencies and damping), on the physics path;
    must divide ``physics_rate_hz``."""
    static_volume_max_ml: float = non_negative(MAX_VOLUME_ML)
    """Static trials without a volume draw it uniformly from [0, this]."""
    cup: CupConfig = field(default_factory=CupConfig)
    liquid: LiquidConfig = field(default_factory=LiquidConfig)
    pump: SimPumpConfig = field(default_factory=SimPumpConfig)
    gripper: SimGripperConfig = field(default_factory=SimGripperConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    skin: SkinConfig = field(default_factory=SkinConfig)
    arm: SimArmConfig = field(default_factory=SimArmConfig)
    camera: SimCameraConfig = field(default_factory=SimCameraConfig)

    @classmethod
    def from_dict(
        cls, data: dict[str, Any], *, source: str = "sim config", table: str = ""
    ) -> SimConfig:
        """Build and validate a config; missing keys take their defaults. ``source`` and
        ``table`` (e.g. ``"sim"`` for a rig config's ``[sim]``) name it in messages."""
        config = load_settings(cls, data, source=source, table=table)
        _validate(config, source, table)
        return config

    @classmethod
    def from_toml(cls, path: str | Path) -> SimConfig:
        """Read a TOML file whose top level is this config (``[cup]``, ``[skin]``, ...)."""
        return cls.from_dict(read_toml(path, what="sim config"), source=str(path))

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples as lists), as written into the trial metadata."""
        return _jsonable(asdict(self))


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [_jsonable(v) for v in value]
    return value


def _validate(c: SimConfig, source: str, table: str) -> None:
    """The rules that relate one key to another (each key's own range is in its metadata)."""

    def rule(ok: bool, section: str, key: str, problem: str, value: object) -> None:
        if not ok:
            where = ".".join(p for p in (table, section) if p)
            raise fail(source, where, key, f"must be {problem}", value)

    rate = c.physics_rate_hz
    rule(
        rate % c.geometry_rate_hz == 0,
        "",
        "geometry_rate_hz",
        f"> 0 and divide physics_rate_hz ({rate})",
        c.geometry_rate_hz,
    )
    for section, key, hz in (("camera", "fps", c.camera.fps), ("skin", "rate_hz", c.skin.rate_hz)):
        steps = rate / hz
        rule(
            abs(steps - round(steps)) < 1e-9,
            section,
            key,
            f"> 0 and divide physics_rate_hz ({rate})",
            hz,
        )

    cup = c.cup
    rule(
        cup.top_diameter_mm >= cup.bottom_diameter_mm,
        "cup",
        "top_diameter_mm",
        f">= bottom_diameter_mm ({cup.bottom_diameter_mm})",
        cup.top_diameter_mm,
    )
    rule(
        cup.grasp_height_mm < cup.height_mm,
        "cup",
        "grasp_height_mm",
        f"inside the cup (0-{cup.height_mm})",
        cup.grasp_height_mm,
    )

    pump = c.pump
    rule(
        pump.min_flow_ml_s <= pump.nominal_flow_ml_s <= pump.max_flow_ml_s,
        "pump",
        "nominal_flow_ml_s",
        f"within [{pump.min_flow_ml_s}, {pump.max_flow_ml_s}] (min_flow_ml_s, max_flow_ml_s)",
        pump.nominal_flow_ml_s,
    )
    rule(
        pump.nozzle_height_mm > cup.height_mm,
        "pump",
        "nozzle_height_mm",
        f"above the cup ({cup.height_mm} mm)",
        pump.nozzle_height_mm,
    )

    g = c.gripper
    rule(
        g.stroke_mm > cup.top_diameter_mm,
        "gripper",
        "stroke_mm",
        f"wider than the cup ({cup.top_diameter_mm} mm)",
        g.stroke_mm,
    )
    rule(
        g.min_speed_m_s <= g.max_speed_m_s,
        "gripper",
        "min_speed_m_s",
        f"<= max_speed_m_s ({g.max_speed_m_s})",
        g.min_speed_m_s,
    )
    rule(
        g.nominal_force_n <= g.max_force_n,
        "gripper",
        "nominal_force_n",
        f"<= max_force_n ({g.max_force_n})",
        g.nominal_force_n,
    )

    ct = c.contact
    rule(
        ct.mu_kinetic <= ct.mu_static,
        "contact",
        "mu_kinetic",
        f"<= mu_static ({ct.mu_static})",
        ct.mu_kinetic,
    )

    s = c.skin
    rule(
        3 * s.taxel_pitch_mm <= s.pad_size_mm + 1e-9,
        "skin",
        "taxel_pitch_mm",
        f"<= pad_size_mm / 3 ({s.pad_size_mm / 3:g})",
        s.taxel_pitch_mm,
    )
    rule(
        s.pad_size_mm < cup.height_mm,
        "skin",
        "pad_size_mm",
        f"< cup.height_mm ({cup.height_mm})",
        s.pad_size_mm,
    )

    cam = c.camera
    rule(
        cam.jpeg_quality_min <= cam.jpeg_quality_max,
        "camera",
        "jpeg_quality_min",
        f"<= jpeg_quality_max ({cam.jpeg_quality_max})",
        cam.jpeg_quality_min,
    )
    rule(
        cam.clutter_min <= cam.clutter_max,
        "camera",
        "clutter_max",
        f">= clutter_min ({cam.clutter_min})",
        cam.clutter_max,
    )
    dist = math.dist(cam.position_mm, cam.look_at_mm)
    rule(dist > 50, "camera", "look_at_mm", "at least 50 mm from position_mm", list(cam.look_at_mm))
