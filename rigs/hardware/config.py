"""The rig config: which devices a hardware rig has and how to reach them, from a TOML file.

One table per device (``[camera]``, ``[tactile]``, ``[gripper]``, ``[pump]``, ``[arm]``,
``[scale]``) plus ``[rig]`` for the rig itself; ``docs/hardware.md`` is the reference and
``configs/paper_rig.toml`` an example. Every value is checked by :func:`schemas.settings.load_settings`
from the fields' metadata (their one home: defaults, units, ranges), before any device is
opened: a bad file gives one :class:`schemas.errors.ConfigError` line naming the file, the table
and the key, and saying what would be accepted. Unknown keys are errors too (a misspelt
``baudrate`` must not silently fall back to the default). The tables of docs/hardware.md are
rendered from these fields.

The simulated rig (``--rig sim``) takes a file of one of two shapes, told apart by
:func:`config_shape`:

- a *rig config* with a ``[sim]`` table (the simulator's settings) and, optionally, ``[rig]``
  (``kind = "sim"``, or no kind: the ``--rig`` given) and ``[grasp]``; no device table;
- a *sim settings file*, the simulator's settings at the top level (``[cup]``, ``[skin]``, ...,
  like ``configs/sim_default.toml``): a file with neither ``[rig]`` nor ``[sim]``.

Either way the settings are passed through as a plain dict for the simulator to validate.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Final, Literal

from schemas.errors import ConfigError
from schemas.settings import fail, load_settings, parse_toml, read_toml, setting, suggest
from schemas.tactile import N_CHANNELS

TactileFormat = Literal["ascii", "binary"]
RigKind = Literal["hardware", "sim"]

CAMERA_BACKENDS: Final = ("any", "v4l2", "ffmpeg", "gstreamer", "dshow", "msmf", "avfoundation")
TACTILE_FORMATS: Final = ("ascii", "binary")
PARITIES: Final = ("N", "E", "O")

# Robotiq 2F-85 ranges (instruction manual, "Specifications"): 0-85 mm stroke, 20-150 mm/s,
# 20-235 N grip force.
ROBOTIQ_STROKE_M: Final = 0.085
ROBOTIQ_SPEED_RANGE_M_S: Final = (0.020, 0.150)
ROBOTIQ_FORCE_RANGE_N: Final = (20.0, 235.0)


def _baud(default: int) -> Any:
    """A serial line's baud rate: the rates a port may be set to."""
    return setting(default, unit="baud", low=300, high=12_000_000)


def _port(what: str = "serial device, e.g. /dev/ttyUSB0") -> Any:
    """The required serial device of a device on a serial line."""
    return setting(
        example='port = "/dev/ttyUSB0"',
        help=what,
        nonblank="must name the serial device (e.g. /dev/ttyUSB0)",
    )


@dataclass(frozen=True, slots=True)
class CameraConfig:
    """``[camera]``: an OpenCV ``VideoCapture`` source."""

    source: int | str = setting(
        expect="a device index (integer) or a path/URL (string)",
        nonblank="must not be empty",
        example='source = 0  or  source = "/dev/video0"',
        help="device index (0 = /dev/video0), a device path, a stream URL, or a video file "
        "(dry run)",
    )
    width: int = setting(640, unit="px", low=16, high=16384)
    """Frame width; a live camera must deliver exactly this (else DeviceError)."""
    height: int = setting(480, unit="px", low=16, high=16384, help="frame height")
    fps: float = setting(30.0, unit="Hz", low=0.1, high=1000.0)
    """Requested frame rate; a video file is paced to this rate."""
    exposure: float | None = setting(None, none_word="auto")
    """Manual exposure in the backend's units (V4L2: 100 us steps); "auto" = auto exposure."""
    jpeg_quality: int = setting(90, low=1, high=100)
    """JPEG quality of the recorded frames."""
    backend: str = setting("any", choices=CAMERA_BACKENDS)
    """OpenCV capture API."""
    loop: bool = setting(True)
    """Video files only: start again at the end instead of ending the stream."""
    frame_id: str = setting("camera")
    """Written into each CompressedImage's ``frame_id``."""
    timeout_s: float = setting(2.0, unit="s", low=0.05, high=60.0)
    """No frame for this long means the camera has gone (DeviceError)."""
    fourcc: str = setting("")
    """Pixel format to ask a live camera for, four characters, e.g. "MJPG" (USB webcams need it
    for 30 fps at higher resolutions); empty = the driver's default."""
    roi_px: tuple[int, int, int, int] | None = setting(
        None, unit="px", expect="[x, y, width, height] in pixels (four whole numbers)"
    )
    """``[x, y, width, height]`` of the ``width`` x ``height`` frame where the grasped cup sits
    (the camera rides on the arm, so it is fixed per rig), inside the frame, at least 8 x 8;
    written into every trial's ``camera_roi_px``. None: no region (the labeler uses the whole
    frame)."""


@dataclass(frozen=True, slots=True)
class TactileConfig:
    """``[tactile]``: the magnetic skin's serial stream (frame formats in docs/hardware.md)."""

    port: str = _port()
    baudrate: int = _baud(115200)
    format: TactileFormat = setting("binary")
    """"ascii": 27 numbers per line; "binary": 0xAA 0x55, 27 float32 LE, CRC-16/CCITT-FALSE."""
    sensor_id: str = setting(
        "", help="the skin unit's identity, written into each TactileFrame's sensor_id"
    )
    """Name each hand-made skin (e.g. the date it was cast: "skin-2026-03-a") and change it when
    the skin is replaced: models remember the skins they were trained on, and vt-replay, vt-fill
    and vt-eval say when a log's skin is not among them. "" (the default): the USB serial
    number of the port's adapter (``usb-<serial>``) where the system reports one, else
    ``port-<device path>``, which two skins on one port would share: name the skin."""
    rate_hz: float = setting(10.0, unit="Hz", low=0.1, high=10_000.0)
    """The rate the firmware streams at (nominal; ``timeout_s`` should span several periods)."""
    scale_ut_per_count: tuple[float, ...] = setting((1.0,), unit="uT/count")
    """One factor for all channels or one per channel (27), converting raw values to uT; not 0."""
    timeout_s: float = setting(1.0, unit="s", low=0.05, high=60.0)
    """No valid frame for this long means the skin has gone (DeviceError)."""
    start_command: str = setting("")
    """Sent once after opening (e.g. "a" to start a stream); empty = nothing."""


@dataclass(frozen=True, slots=True)
class GripperConfig:
    """``[gripper]``: a Robotiq 2F-85 over Modbus RTU (register map in docs/hardware.md)."""

    port: str = _port('the RS-485 adapter, e.g. "/dev/vt-gripper"')
    baudrate: int = _baud(115200)
    device_id: int = setting(9, low=1, high=247)
    """Modbus unit id; the Robotiq default is 9."""
    parity: str = setting("N", choices=PARITIES)
    stopbits: int = setting(1, low=1, high=2)
    timeout_s: float = setting(0.2, unit="s", low=0.01, high=10.0)
    """Per-transaction response timeout."""
    retries: int = setting(1, low=0, high=10)
    """pymodbus retries per transaction."""
    poll_hz: float = setting(10.0, unit="Hz", low=0.5, high=200.0)
    """Rate of the state poll published on /gripper/state."""
    activate_timeout_s: float = setting(10.0, unit="s", low=0.1, high=120.0)
    """How long activation may take."""
    reactivate: bool = setting(False)
    """Reset and activate even when the gripper reports it is already active (fingers move)."""
    stroke_m: float = setting(ROBOTIQ_STROKE_M, unit="m", low=0.001, high=1.0)
    """Full opening."""
    open_counts: int = setting(0, low=0, high=255)
    """gPO reading with the fingers fully open (calibrate per unit)."""
    closed_counts: int = setting(255, low=0, high=255)
    """gPO reading with the fingers fully closed (calibrate per unit); above ``open_counts``."""
    max_force_n: float = setting(
        ROBOTIQ_FORCE_RANGE_N[1],
        unit="N",
        low=ROBOTIQ_FORCE_RANGE_N[0],
        high=ROBOTIQ_FORCE_RANGE_N[1],
    )
    """Upper limit on commanded force (at most the 2F-85's 235 N)."""
    max_failed_polls: int = setting(3, low=1, high=1000)
    """Consecutive failed state polls before the gripper counts as gone."""
    open_speed_m_s: float = setting(
        0.1, unit="m/s", low=ROBOTIQ_SPEED_RANGE_M_S[0], high=ROBOTIQ_SPEED_RANGE_M_S[1]
    )
    """Finger speed of :meth:`open` (releasing the container)."""


@dataclass(frozen=True, slots=True)
class PumpConfig:
    """``[pump]``: the pump controller's serial line protocol (docs/hardware.md)."""

    port: str = _port()
    baudrate: int = _baud(9600)
    timeout_s: float = setting(0.5, unit="s", low=0.01, high=30.0)
    """How long to wait for each reply."""
    default_flow_ml_s: float = setting(5.0, unit="ml/s", low=0.0, high=10_000.0)
    """Flow set on connect (at most ``max_flow_ml_s``)."""
    max_flow_ml_s: float = setting(20.0, unit="ml/s", low=0.001, high=10_000.0)
    """Flows above this are refused before sending."""
    calibration_tolerance_frac: float = setting(0.12, low=0.0, high=1.0)
    """How far the delivered flow may be from the commanded one (fraction; weigh what the pump
    delivers to know it): the fill safety limit stops at the labelled range times 1 + this."""


@dataclass(frozen=True, slots=True)
class ArmConfig:
    """``[arm]``: a Universal Robots arm over RTDE (``pip install 'vt-liquid[ur]'``)."""

    host: str = setting(
        example='host = "192.168.1.10"',
        help="the arm's IP address or host name",
        nonblank="must be the arm's IP address or host name",
    )
    speed_m_s: float = setting(0.05, unit="m/s", low=0.001, high=1.0, help="moveL tool speed")
    accel_m_s2: float = setting(
        0.25, unit="m/s^2", low=0.001, high=5.0, help="moveL tool acceleration"
    )
    max_lift_m: float = setting(0.30, unit="m", low=0.0, high=1.0)
    """Refuse lifts or moves beyond this distance from the grasp pose."""
    frequency_hz: float = setting(125.0, unit="Hz", low=1.0, high=500.0)
    """RTDE receive frequency (125 Hz for CB3, up to 500 Hz for e-Series)."""


@dataclass(frozen=True, slots=True)
class ScaleConfig:
    """``[scale]``: a laboratory balance on a serial line (A&D-style replies)."""

    port: str = _port()
    baudrate: int = _baud(9600)
    command: str = setting("Q", nonblank='must be the scale\'s print command (A&D: "Q")')
    """Sent (with CR LF) to request one reading (A&D: "Q")."""
    timeout_s: float = setting(1.0, unit="s", low=0.01, high=30.0)
    """How long to wait for each reply."""
    settle_timeout_s: float = setting(5.0, unit="s", low=0.0, high=120.0)
    """How long to wait for a stable reading."""
    tare_g: float = setting(0.0, unit="g", low=0.0, high=1e6)
    """Mass of the empty container; subtracted for the pre-measured volume."""
    density_g_ml: float = setting(1.0, unit="g/ml", low=0.01, high=30.0)
    """Of the liquid (water: 1.0)."""
    stream_hz: float = setting(0.0, unit="Hz", low=0.0, high=100.0)
    """0: weigh at trial start and end only; above 0: also publish readings as ground truth
    at this rate (for a container standing on the balance while it is filled)."""


@dataclass(frozen=True, slots=True)
class RigConfig:
    """A whole rig config file, validated; ``kind``, ``name`` and ``container`` are the
    ``[rig]`` table."""

    kind: RigKind = setting("hardware")
    """"sim": the simulated rig; its ``[sim]`` table holds the simulator's settings, and it
    takes no device table. Left out: the ``--rig`` given (hardware where none is)."""
    name: str = setting("")
    """Recorded as the trial's ``rig_name``."""
    container: str = setting("")
    """Recorded as the trial's ``container`` (a trial spec's ``extra["container"]`` overrides
    it)."""
    camera: CameraConfig | None = None
    tactile: TactileConfig | None = None
    gripper: GripperConfig | None = None
    pump: PumpConfig | None = None
    arm: ArmConfig | None = None
    scale: ScaleConfig | None = None
    sim: dict[str, Any] = field(default_factory=dict)
    """``[sim]``: passed through to the simulated rig unvalidated."""
    grasp: dict[str, Any] = field(default_factory=dict)
    """``[grasp]``: the grasp controller's plans, passed through (``replay.controllers``
    validates them)."""
    source: str = ""
    """Where the config was read from (for messages)."""

    def to_dict(self) -> dict[str, Any]:
        """The config as plain JSON-able values (absent sections and unset values omitted)."""
        return _drop_none(asdict(self))


def load_rig_config(path: str | Path, *, rig: RigKind | None = None) -> RigConfig:
    """Read and validate a TOML rig config (or sim settings file, :func:`config_shape`) for the
    ``--rig`` given (None: not known). Raises :class:`ConfigError` with a one-line fix."""
    return rig_config_from_dict(read_toml(path, what="rig config"), source=str(path), rig=rig)


def parse_rig_config(
    text: str, *, source: str = "<rig config>", rig: RigKind | None = None
) -> RigConfig:
    """Validate TOML text as a rig config; ``source`` names it in error messages."""
    return rig_config_from_dict(parse_toml(text, source=source), source=source, rig=rig)


DEVICES: Final = {
    "camera": CameraConfig,
    "tactile": TactileConfig,
    "gripper": GripperConfig,
    "pump": PumpConfig,
    "arm": ArmConfig,
    "scale": ScaleConfig,
}
_SECTIONS: Final = ("rig", *DEVICES, "sim", "grasp")
_RIG_KEYS: Final = ("kind", "name", "container")
SIM_SETTINGS_KEYS: Final = (
    "name",
    "physics_rate_hz",
    "geometry_rate_hz",
    "static_volume_max_ml",
    "cup",
    "liquid",
    "pump",
    "gripper",
    "contact",
    "skin",
    "arm",
    "camera",
    "faults",
)
"""The top level of a sim settings file: the fields of :class:`rigs.sim.SimConfig` (a test
keeps the two equal)."""
_SIM_ONLY: Final = tuple(k for k in SIM_SETTINGS_KEYS if k not in _SECTIONS)
"""Keys only a sim settings file has at its top level: in a rig config they go under [sim]."""
_SIM_SHAPES: Final = (
    'a rig config with a [sim] table ([rig] kind = "sim" optional), or the simulator\'s '
    "settings at the top level (like configs/sim_default.toml)"
)
"""The two shapes of file ``--rig sim --config`` takes, as messages name them."""

ConfigShape = Literal["rig config", "sim settings"]


def config_shape(data: dict[str, Any], *, rig: RigKind | None = None) -> ConfigShape:
    """Which shape the parsed file ``data`` has, for the ``--rig`` given (None: not known).

    A file with a ``[rig]`` or a ``[sim]`` table is a rig config. Any other file is a sim
    settings file under ``--rig sim``, and, whatever ``--rig`` says, when it holds a key only
    a sim settings file has (``name``, ``[cup]``, ``[skin]``, ``[faults]``, ...); else it is a
    rig config (a hardware rig's, by default).
    """
    if "rig" in data or "sim" in data:
        return "rig config"
    if rig == "sim" or any(key in _SIM_ONLY for key in data):
        return "sim settings"
    return "rig config"


def _sim_settings(data: dict[str, Any], source: str, rig: RigKind | None) -> RigConfig:
    """A sim settings file as the rig config of the simulated rig it describes."""
    hardware = [key for key in data if key in _SECTIONS and key not in SIM_SETTINGS_KEYS]
    if hardware:
        key = hardware[0]
        if rig == "sim":
            raise ConfigError(
                f"{source}: [{key}] is a hardware rig's table, and --rig sim takes {_SIM_SHAPES}"
            )
        raise ConfigError(
            f"{source}: mixes a sim settings file's tables ([{_first_sim_only(data)}]) with a "
            f"rig config's ([{key}]): in a rig config the simulator's settings go under [sim] "
            f"([sim.{_first_sim_only(data)}])"
        )
    return RigConfig(kind="sim", sim=dict(data), source=source)


def _first_sim_only(data: dict[str, Any]) -> str:
    return next(key for key in data if key in _SIM_ONLY)


def _unknown(key: str, value: Any, source: str) -> ConfigError:
    """The error for a top-level key no rig config has, saying what to write instead."""
    if key in _SIM_ONLY:
        if isinstance(value, dict):
            return ConfigError(
                f"{source}: [{key}] is a simulator setting: in a rig config it goes under "
                f"[sim] (write [sim.{key}])"
            )
        return ConfigError(
            f"{source}: {key} is a simulator setting: in a rig config it goes in the [sim] table"
        )
    return ConfigError(f"{source}: unknown table [{key}]{suggest(key, _SECTIONS)}")


def kind_mismatch(source: str | Path, described: str) -> str:
    """The one line for a config of one kind of rig given with ``--rig`` naming the other."""
    if described == "hardware":
        return (
            f'{source} describes a hardware rig ([rig] kind = "hardware") but --rig is sim: for '
            'the simulated rig write [rig] kind = "sim" and its settings under [sim], or use '
            "--rig hardware"
        )
    return (
        f"{source} describes a sim rig but --rig is hardware: use --rig sim, or a hardware "
        "rig config with its device tables (like configs/paper_rig.toml)"
    )


def rig_config_from_dict(
    data: dict[str, Any], *, source: str = "<rig config>", rig: RigKind | None = None
) -> RigConfig:
    """Validate an already-parsed TOML document for the ``--rig`` given (None: not known): a
    rig config, or a sim settings file (:func:`config_shape`). A rig config without ``[rig]
    kind`` is of the kind ``rig`` names (hardware when None)."""
    if config_shape(data, rig=rig) == "sim settings":
        sim = _sim_settings(data, source, rig)
        if rig == "hardware":
            raise ConfigError(kind_mismatch(source, "sim"))
        return sim
    for key, value in data.items():
        if key not in _SECTIONS:
            raise _unknown(key, value, source)
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: '{key}' must be a table ([{key}]), not a plain value")
    table = data.get("rig", {})
    if rig is not None and isinstance(table, dict) and "kind" not in table:
        table = {**table, "kind": rig}
    rig_table = load_settings(RigConfig, table, source=source, table="rig", keys=_RIG_KEYS)
    if rig is not None and rig_table.kind != rig:
        raise ConfigError(kind_mismatch(source, rig_table.kind))
    sections: dict[str, Any] = {}
    for section, cls in DEVICES.items():
        if section not in data:
            if rig_table.kind == "hardware" and section in ("camera", "tactile", "gripper"):
                hint = " (a [sim] table is the simulated rig's: use --rig sim)" * ("sim" in data)
                raise ConfigError(
                    f"{source}: missing table [{section}]: a hardware rig needs a camera, a "
                    f"tactile skin and a gripper (see configs/paper_rig.toml){hint}"
                )
        elif rig_table.kind == "sim":
            raise ConfigError(
                f"{source}: [{section}] is a hardware device table, which the simulated rig "
                f"has no use for: its settings go under [sim] (write [sim.{section}])"
                if section in SIM_SETTINGS_KEYS
                else f"{source}: [{section}] is a hardware device table, which the simulated "
                "rig has no use for: leave it out"
            )
        else:
            sections[section] = load_settings(cls, data[section], source=source, table=section)
    for section, cfg in sections.items():
        if section in _CHECKS:
            _CHECKS[section](cfg, source)
    return replace(
        rig_table,
        sim=dict(data.get("sim", {})),
        grasp=dict(data.get("grasp", {})),
        source=source,
        **sections,
    )


# -- rules across keys, and beyond a key's type and range ----------------------------------------


_MIN_ROI_PX: Final = 8
"""Smallest region side the labeler accepts (``labeling.contract.clip_roi``), px."""


def _camera(cfg: CameraConfig, source: str) -> None:
    if isinstance(cfg.source, int) and cfg.source < 0:
        raise fail(source, "camera", "source", "must be a device index >= 0", cfg.source)
    if cfg.fourcc and len(cfg.fourcc) != 4:
        raise fail(
            source, "camera", "fourcc", 'must be four characters (e.g. "MJPG") or empty', cfg.fourcc
        )
    if cfg.roi_px is None:
        return
    x, y, w, h = cfg.roi_px
    problem = ""
    if x < 0 or y < 0:
        problem = "must start inside the frame (x >= 0, y >= 0)"
    elif w < _MIN_ROI_PX or h < _MIN_ROI_PX:
        problem = f"must be at least {_MIN_ROI_PX} x {_MIN_ROI_PX} pixels"
    elif x + w > cfg.width or y + h > cfg.height:
        problem = (
            f"must lie inside the {cfg.width} x {cfg.height} frame "
            f"(x + width <= {cfg.width}, y + height <= {cfg.height})"
        )
    if problem:
        raise fail(source, "camera", "roi_px", problem, list(cfg.roi_px))


def _tactile(cfg: TactileConfig, source: str) -> None:
    scale = cfg.scale_ut_per_count
    if len(scale) not in (1, N_CHANNELS):
        raise fail(
            source,
            "tactile",
            "scale_ut_per_count",
            f"must be one number or a list of {N_CHANNELS} (one per channel), "
            f"got a list of {len(scale)}",
        )
    if any(s == 0.0 for s in scale):
        shown = scale[0] if len(scale) == 1 else list(scale)
        raise fail(source, "tactile", "scale_ut_per_count", "must not be 0", shown)


def _gripper(cfg: GripperConfig, source: str) -> None:
    if cfg.closed_counts <= cfg.open_counts:
        problem = f"must be above open_counts ({cfg.open_counts}): 0 is open, 255 closed"
        raise fail(source, "gripper", "closed_counts", problem, cfg.closed_counts)


def _pump(cfg: PumpConfig, source: str) -> None:
    if cfg.default_flow_ml_s > cfg.max_flow_ml_s:
        problem = f"must be from 0 to {cfg.max_flow_ml_s:g} (max_flow_ml_s)"
        raise fail(source, "pump", "default_flow_ml_s", problem, cfg.default_flow_ml_s)


_CHECKS: Final[dict[str, Any]] = {
    "camera": _camera,
    "tactile": _tactile,
    "gripper": _gripper,
    "pump": _pump,
}
"""The rules beyond each key's type, range and non-blankness (those are in the fields)."""


def _drop_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _drop_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_drop_none(v) for v in value]
    return value
