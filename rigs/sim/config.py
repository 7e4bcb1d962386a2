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
import operator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final

from rigs.sim.config_sections import (
    ContactConfig,
    CupConfig,
    LiquidConfig,
    SimArmConfig,
    SimCameraConfig,
    SimFaultsConfig,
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
    "SimFaultsConfig",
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
    faults: SimFaultsConfig = field(default_factory=SimFaultsConfig)
    """Injected sensor faults (``rigs.sim.faults``); none by default."""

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


ORDER: Final = """
cup.bottom_diameter_mm <= cup.top_diameter_mm
cup.grasp_height_mm < cup.height_mm
pump.min_flow_ml_s <= pump.nominal_flow_ml_s
pump.nominal_flow_ml_s <= pump.max_flow_ml_s
pump.nozzle_height_mm > cup.height_mm
gripper.stroke_mm > cup.top_diameter_mm
gripper.min_speed_m_s <= gripper.max_speed_m_s
gripper.nominal_force_n <= gripper.max_force_n
contact.mu_kinetic <= contact.mu_static
skin.pad_size_mm < cup.height_mm
camera.jpeg_quality_min <= camera.jpeg_quality_max
camera.clutter_min <= camera.clutter_max
"""
"""The rules that relate one key to another, one ``section.key RELATION section.key`` a line
(each key's own range is in its metadata): the cup fits the gripper and sits under the
nozzle, minimum <= nominal <= maximum."""
_RELATIONS: Final = {"<": operator.lt, "<=": operator.le, ">": operator.gt}


def _validate(c: SimConfig, source: str, table: str) -> None:
    """Check :data:`ORDER` and the rules that are not a plain comparison."""

    def where(section: str) -> str:
        return ".".join(p for p in (table, section) if p)

    for rule in ORDER.strip().splitlines():
        left, relation, right = rule.split()
        (section, key), (other_section, other_key) = left.split("."), right.split(".")
        value = getattr(getattr(c, section), key)
        limit = getattr(getattr(c, other_section), other_key)
        if not _RELATIONS[relation](value, limit):
            other = other_key if other_section == section else f"{other_section}.{other_key}"
            problem = f"must be {relation} {other} ({limit})"
            raise fail(source, where(section), key, problem, value)

    rate = c.physics_rate_hz
    divides = f"must be > 0 and divide physics_rate_hz ({rate})"
    for section, key in (("", "geometry_rate_hz"), ("camera", "fps"), ("skin", "rate_hz")):
        hz = getattr(getattr(c, section) if section else c, key)
        if abs(rate / hz - round(rate / hz)) > 1e-9:
            raise fail(source, where(section), key, divides, hz)
    s, cam = c.skin, c.camera
    rules = (
        (3 * s.taxel_pitch_mm <= s.pad_size_mm + 1e-9, "skin", "taxel_pitch_mm",
         f"must be <= pad_size_mm / 3 ({s.pad_size_mm / 3:g}): 3 x 3 taxels on the pad"),
        (math.dist(cam.position_mm, cam.look_at_mm) > 50, "camera", "look_at_mm",
         "must be at least 50 mm from position_mm"),
    )  # fmt: skip
    for ok, section, key, problem in rules:
        if not ok:
            value = getattr(getattr(c, section), key)
            raise fail(source, where(section), key, problem, value)
    faults = c.faults
    for key, other, what in (
        ("skin_silent_s", "skin_silent_after_s", "how long no tactile frame comes"),
        ("skin_silent_after_s", "skin_silent_s", "when the silence starts"),
    ):
        if getattr(faults, key) is None and getattr(faults, other) is not None:
            problem = f"is needed with {other}: write {key} = SECONDS ({what}), or leave both out"
            raise fail(source, where("faults"), key, problem)
