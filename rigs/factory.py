"""One factory for every rig: vt-record, vt-fill, the benches and the tests build rigs here."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from rigs.rig import Rig
from schemas.errors import ConfigError

RigKind = Literal["sim", "hardware"]
RIG_KINDS: tuple[RigKind, ...] = ("sim", "hardware")


def check_rig_options(kind: str | None, config_path: object, *, camera: bool | None) -> None:
    """The rig options every command that builds a rig shares, checked before anything runs:
    a hardware rig needs its config, and ``--no-camera`` is the simulator's alone."""
    if kind == "hardware" and config_path is None:
        raise ConfigError("--rig hardware needs --config RIG.toml (see docs/hardware.md)")
    if kind == "hardware" and camera is False:
        raise ConfigError(
            "--no-camera applies to the simulated rig only (a hardware rig records its camera)"
        )


def make_rig(
    kind: RigKind,
    config_path: str | Path | None = None,
    *,
    realtime: bool = False,
    camera: bool | None = None,
) -> Rig:
    """The rig of ``kind``: the simulated rig (with the settings of ``config_path``, if given)
    or the hardware rig the TOML file at ``config_path`` describes.

    Under ``sim`` the file is a rig config with a ``[sim]`` table or a sim settings file whose
    top level is the simulator's (``configs/sim_default.toml``); which one is
    :func:`rigs.hardware.config.config_shape`'s rule. ``realtime`` paces the simulator to the
    wall clock; ``camera=False`` runs it without rendering (None: as the sim config says). Both
    are simulator options; a hardware rig has the devices its config names. A config that
    describes the other kind of rig is a :class:`ConfigError`.
    """
    if kind not in RIG_KINDS:
        raise ConfigError(f"unknown rig kind {kind!r}; expected one of {', '.join(RIG_KINDS)}")
    rig_config = None
    sim_table = "sim"
    if config_path is not None:
        from rigs.hardware.config import config_shape, kind_mismatch, rig_config_from_dict
        from schemas.settings import read_toml

        data = read_toml(config_path, what="rig config")
        rig_config = rig_config_from_dict(data, source=str(config_path), rig=kind)
        if config_shape(data, rig=kind) == "sim settings":
            sim_table = ""
        if rig_config.kind != kind:
            raise ConfigError(kind_mismatch(config_path, rig_config.kind))
    if kind == "sim":
        from rigs.sim import SimConfig, SimRig

        sim_config = None
        if rig_config is not None and rig_config.sim:
            sim_config = SimConfig.from_dict(
                rig_config.sim, source=rig_config.source or str(config_path), table=sim_table
            )
        return SimRig(sim_config, realtime=realtime, camera=camera)
    if rig_config is None:
        raise ConfigError("a hardware rig needs a rig config (--config RIG.toml)")
    from rigs.hardware import HardwareRig

    return HardwareRig(rig_config)


def pump_tolerance_frac(rig: str, rig_config: Mapping[str, Any]) -> float | None:
    """The stated calibration tolerance of the pump a trial log's rig config describes
    (:attr:`rigs.rig.Pump.calibration_tolerance_frac`): the hardware ``[pump]
    calibration_tolerance_frac``, or the simulated pump's from its calibration spread. None
    when the config names no pump."""
    pump = rig_config.get("pump")
    if not isinstance(pump, Mapping):
        return None
    if rig == "sim":
        from rigs.sim.config_sections import CALIBRATION_TOLERANCE_SD

        sd = pump.get("calibration_sd_frac")
        return CALIBRATION_TOLERANCE_SD * float(sd) if isinstance(sd, int | float) else None
    value = pump.get("calibration_tolerance_frac")
    return float(value) if isinstance(value, int | float) else None
