"""The rig config: which devices a hardware rig has and how to reach them, from a TOML file.

One table per device (``[camera]``, ``[tactile]``, ``[gripper]``, ``[pump]``, ``[arm]``,
``[scale]``) plus ``[rig]`` for the rig itself; ``docs/hardware.md`` is the reference and
``configs/paper_rig.toml`` an example. Every value is checked here, before any device is
opened: a bad file gives one :class:`schemas.errors.ConfigError` line naming the file, the table
and the key, and saying what would be accepted. Unknown keys are errors too (a misspelt
``baudrate`` must not silently fall back to the default).

``[rig] kind = "sim"`` selects the simulated rig; its ``[sim]`` table is passed through as a
plain dict for the simulator to validate, and no device table is required.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final, Literal

from schemas.errors import ConfigError
from schemas.files import CONFIG_FILE_LIMIT, FileReadError, read_regular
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


@dataclass(frozen=True, slots=True)
class CameraConfig:
    """``[camera]``: an OpenCV ``VideoCapture`` source."""

    source: int | str
    """Device index (0 = /dev/video0), a device path, a stream URL, or a video file (dry run)."""
    width: int = 640
    """Frame width, pixels; a live camera must deliver exactly this (else DeviceError)."""
    height: int = 480
    fps: float = 30.0
    """Requested frame rate; a video file is paced to this rate."""
    exposure: float | None = None
    """Manual exposure in the backend's units (V4L2: 100 us steps); None = auto exposure."""
    jpeg_quality: int = 90
    """JPEG quality 1-100 of the recorded frames."""
    backend: str = "any"
    """OpenCV capture API: "any", "v4l2", "ffmpeg", "gstreamer", ..."""
    loop: bool = True
    """Video files only: start again at the end instead of ending the stream."""
    frame_id: str = "camera"
    """Written into each CompressedImage's ``frame_id``."""
    timeout_s: float = 2.0
    """No frame for this long means the camera has gone (DeviceError)."""
    fourcc: str = ""
    """Pixel format to ask a live camera for, e.g. "MJPG" (USB webcams need it for 30 fps at
    higher resolutions); empty = the driver's default."""
    roi_px: tuple[int, int, int, int] | None = None
    """``(x, y, width, height)``, pixels of the ``width`` x ``height`` frame, where the grasped
    cup sits (the camera rides on the arm, so it is fixed per rig); written into every trial's
    ``camera_roi_px``. None: no region (the labeler uses the whole frame)."""


@dataclass(frozen=True, slots=True)
class TactileConfig:
    """``[tactile]``: the magnetic skin's serial stream (frame formats in docs/hardware.md)."""

    port: str
    baudrate: int = 115200
    format: TactileFormat = "binary"
    """"ascii": 27 numbers per line; "binary": 0xAA 0x55, 27 float32 LE, CRC-16/CCITT-FALSE."""
    sensor_id: str = "skin0"
    rate_hz: float = 10.0
    """The rate the firmware streams at (nominal; ``timeout_s`` should span several periods)."""
    scale_ut_per_count: tuple[float, ...] = (1.0,)
    """One factor for all channels or one per channel (27), converting raw values to uT."""
    timeout_s: float = 1.0
    """No valid frame for this long means the skin has gone (DeviceError)."""
    start_command: str = ""
    """Sent once after opening (e.g. "a" to start a stream); empty = nothing."""


@dataclass(frozen=True, slots=True)
class GripperConfig:
    """``[gripper]``: a Robotiq 2F-85 over Modbus RTU (register map in docs/hardware.md)."""

    port: str
    baudrate: int = 115200
    device_id: int = 9
    """Modbus unit id; the Robotiq default is 9."""
    parity: str = "N"
    stopbits: int = 1
    timeout_s: float = 0.2
    """Per-transaction response timeout."""
    retries: int = 1
    poll_hz: float = 10.0
    """Rate of the state poll published on /gripper/state."""
    activate_timeout_s: float = 10.0
    reactivate: bool = False
    """Reset and activate even when the gripper reports it is already active (fingers move)."""
    stroke_m: float = ROBOTIQ_STROKE_M
    open_counts: int = 0
    """gPO reading with the fingers fully open (calibrate per unit)."""
    closed_counts: int = 255
    """gPO reading with the fingers fully closed (calibrate per unit)."""
    max_force_n: float = ROBOTIQ_FORCE_RANGE_N[1]
    """Upper limit on commanded force, N (at most the 2F-85's 235 N)."""
    max_failed_polls: int = 3
    """Consecutive failed state polls before the gripper counts as gone."""
    open_speed_m_s: float = 0.1
    """Finger speed of :meth:`open` (releasing the container)."""


@dataclass(frozen=True, slots=True)
class PumpConfig:
    """``[pump]``: the pump controller's serial line protocol (docs/hardware.md)."""

    port: str
    baudrate: int = 9600
    timeout_s: float = 0.5
    """How long to wait for each reply."""
    default_flow_ml_s: float = 5.0
    max_flow_ml_s: float = 20.0


@dataclass(frozen=True, slots=True)
class ArmConfig:
    """``[arm]``: a Universal Robots arm over RTDE (``pip install 'vt-liquid[ur]'``)."""

    host: str
    speed_m_s: float = 0.05
    accel_m_s2: float = 0.25
    max_lift_m: float = 0.30
    """Refuse lifts or moves beyond this distance from the grasp pose."""
    frequency_hz: float = 125.0
    """RTDE receive frequency (125 Hz for CB3, up to 500 Hz for e-Series)."""


@dataclass(frozen=True, slots=True)
class ScaleConfig:
    """``[scale]``: a laboratory balance on a serial line (A&D-style replies)."""

    port: str
    baudrate: int = 9600
    command: str = "Q"
    """Sent (with CR LF) to request one reading."""
    timeout_s: float = 1.0
    settle_timeout_s: float = 5.0
    """How long to wait for a stable reading."""
    tare_g: float = 0.0
    """Mass of the empty container; subtracted for the pre-measured volume."""
    density_g_ml: float = 1.0
    """Of the liquid (water: 1.0)."""
    stream_hz: float = 0.0
    """0: weigh at trial start and end only; above 0: also publish readings as ground truth
    at this rate (for a container standing on the balance while it is filled)."""


@dataclass(frozen=True, slots=True)
class RigConfig:
    """A whole rig config file, validated."""

    kind: RigKind = "hardware"
    name: str = ""
    container: str = ""
    """Name of the container used, recorded in each trial's metadata."""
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


def load_rig_config(path: str | Path) -> RigConfig:
    """Read and validate a TOML rig config. Raises :class:`ConfigError` with a one-line fix."""
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        raise ConfigError(f"{path}: no such rig config file")
    try:
        text = read_regular(path, limit=CONFIG_FILE_LIMIT, what="rig config").decode("utf-8")
    except FileReadError as exc:
        raise ConfigError(f"{path}: cannot read rig config: {exc.detail}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: cannot read rig config: {exc}") from None
    return parse_rig_config(text, source=str(path))


def parse_rig_config(text: str, *, source: str = "<rig config>") -> RigConfig:
    """Validate TOML text as a rig config; ``source`` names it in error messages."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    return rig_config_from_dict(data, source=source)


_SECTIONS: Final = ("rig", "camera", "tactile", "gripper", "pump", "arm", "scale", "sim", "grasp")


def rig_config_from_dict(data: dict[str, Any], *, source: str = "<rig config>") -> RigConfig:
    """Validate an already-parsed TOML document."""
    for key, value in data.items():
        if key not in _SECTIONS:
            raise ConfigError(f"{source}: unknown table [{key}]{_suggest(key, _SECTIONS)}")
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: '{key}' must be a table ([{key}]), not a plain value")
    rig = _Table(source, "rig", data.get("rig", {}))
    kind = rig.choice("kind", ("hardware", "sim"), default="hardware")
    name = rig.string("name", default="")
    container = rig.string("container", default="")
    rig.finish()

    parsers = {
        "camera": _camera,
        "tactile": _tactile,
        "gripper": _gripper,
        "pump": _pump,
        "arm": _arm,
        "scale": _scale,
    }
    sections: dict[str, Any] = {}
    for section, parse in parsers.items():
        if section in data:
            sections[section] = parse(_Table(source, section, data[section]))
        elif kind == "hardware" and section in ("camera", "tactile", "gripper"):
            raise ConfigError(
                f"{source}: missing table [{section}]: a hardware rig needs a camera, a tactile "
                f"skin and a gripper (see configs/paper_rig.toml)"
            )
    return RigConfig(
        kind=kind,  # type: ignore[arg-type]
        name=name,
        container=container,
        sim=dict(data.get("sim", {})),
        grasp=dict(data.get("grasp", {})),
        source=source,
        **sections,
    )


# -- sections -----------------------------------------------------------------------------------


def _camera(t: _Table) -> CameraConfig:
    source = t.get("source", required=True, example='source = 0  or  source = "/dev/video0"')
    if isinstance(source, bool) or not isinstance(source, int | str):
        t.fail("source", "must be a device index (integer) or a path/URL (string)", source)
    if isinstance(source, int) and source < 0:
        t.fail("source", "must be a device index >= 0", source)
    if isinstance(source, str) and not source.strip():
        t.fail("source", "must not be empty", source)
    exposure = t.get("exposure", default=None)
    if exposure is not None and exposure != "auto":
        if isinstance(exposure, bool) or not isinstance(exposure, int | float):
            t.fail("exposure", 'must be "auto" or a number in the backend\'s units', exposure)
        exposure = t.number("exposure")
    cfg = CameraConfig(
        source=source,
        width=t.integer("width", default=640, low=16, high=16384),
        height=t.integer("height", default=480, low=16, high=16384),
        fps=t.number("fps", default=30.0, low=0.1, high=1000.0),
        exposure=None if exposure in (None, "auto") else float(exposure),
        jpeg_quality=t.integer("jpeg_quality", default=90, low=1, high=100),
        backend=t.choice("backend", CAMERA_BACKENDS, default="any"),
        loop=t.boolean("loop", default=True),
        frame_id=t.string("frame_id", default="camera"),
        timeout_s=t.number("timeout_s", default=2.0, low=0.05, high=60.0),
        fourcc=t.string("fourcc", default=""),
        roi_px=_roi(t, "roi_px"),
    )
    if cfg.fourcc and len(cfg.fourcc) != 4:
        t.fail("fourcc", 'must be four characters (e.g. "MJPG") or empty', cfg.fourcc)
    if cfg.roi_px is not None:
        x, y, w, h = cfg.roi_px
        if x + w > cfg.width or y + h > cfg.height:
            t.fail(
                "roi_px",
                f"must lie inside the {cfg.width} x {cfg.height} frame "
                f"(x + width <= {cfg.width}, y + height <= {cfg.height})",
                list(cfg.roi_px),
            )
    t.finish()
    return cfg


_MIN_ROI_PX: Final = 8
"""Smallest region side the labeler accepts (``labeling.contract.clip_roi``), px."""


def _roi(t: _Table, key: str) -> tuple[int, int, int, int] | None:
    value = t.get(key, default=None)
    if value is None:
        return None
    shape = "must be [x, y, width, height] in pixels (four whole numbers)"
    if not isinstance(value, list) or len(value) != 4:
        t.fail(key, shape, value)
    if any(isinstance(v, bool) or not isinstance(v, int) for v in value):
        t.fail(key, shape, value)
    x, y, w, h = (int(v) for v in value)
    if x < 0 or y < 0:
        t.fail(key, "must start inside the frame (x >= 0, y >= 0)", value)
    if w < _MIN_ROI_PX or h < _MIN_ROI_PX:
        t.fail(key, f"must be at least {_MIN_ROI_PX} x {_MIN_ROI_PX} pixels", value)
    return x, y, w, h


def _tactile(t: _Table) -> TactileConfig:
    raw_scale = t.get("scale_ut_per_count", default=1.0)
    if isinstance(raw_scale, list):
        if len(raw_scale) != N_CHANNELS:
            t.fail(
                "scale_ut_per_count",
                f"must be one number or a list of {N_CHANNELS} (one per channel), "
                f"got a list of {len(raw_scale)}",
                None,
            )
        scale = tuple(t.number("scale_ut_per_count", value=v) for v in raw_scale)
    else:
        scale = (t.number("scale_ut_per_count", value=raw_scale),)
    if any(s == 0.0 for s in scale):
        t.fail("scale_ut_per_count", "must not be 0", raw_scale)
    cfg = TactileConfig(
        port=t.port(),
        baudrate=t.integer("baudrate", default=115200, low=300, high=12_000_000),
        format=t.choice("format", TACTILE_FORMATS, default="binary"),  # type: ignore[arg-type]
        sensor_id=t.string("sensor_id", default="skin0"),
        rate_hz=t.number("rate_hz", default=10.0, low=0.1, high=10_000.0),
        scale_ut_per_count=scale,
        timeout_s=t.number("timeout_s", default=1.0, low=0.05, high=60.0),
        start_command=t.string("start_command", default=""),
    )
    t.finish()
    return cfg


def _gripper(t: _Table) -> GripperConfig:
    cfg = GripperConfig(
        port=t.port(),
        baudrate=t.integer("baudrate", default=115200, low=300, high=12_000_000),
        device_id=t.integer("device_id", default=9, low=1, high=247),
        parity=t.choice("parity", PARITIES, default="N"),
        stopbits=t.integer("stopbits", default=1, low=1, high=2),
        timeout_s=t.number("timeout_s", default=0.2, low=0.01, high=10.0),
        retries=t.integer("retries", default=1, low=0, high=10),
        poll_hz=t.number("poll_hz", default=10.0, low=0.5, high=200.0),
        activate_timeout_s=t.number("activate_timeout_s", default=10.0, low=0.1, high=120.0),
        reactivate=t.boolean("reactivate", default=False),
        stroke_m=t.number("stroke_m", default=ROBOTIQ_STROKE_M, low=0.001, high=1.0),
        open_counts=t.integer("open_counts", default=0, low=0, high=255),
        closed_counts=t.integer("closed_counts", default=255, low=0, high=255),
        max_force_n=t.number(
            "max_force_n",
            default=ROBOTIQ_FORCE_RANGE_N[1],
            low=ROBOTIQ_FORCE_RANGE_N[0],
            high=ROBOTIQ_FORCE_RANGE_N[1],
        ),
        max_failed_polls=t.integer("max_failed_polls", default=3, low=1, high=1000),
        open_speed_m_s=t.number(
            "open_speed_m_s",
            default=0.1,
            low=ROBOTIQ_SPEED_RANGE_M_S[0],
            high=ROBOTIQ_SPEED_RANGE_M_S[1],
        ),
    )
    if cfg.closed_counts <= cfg.open_counts:
        t.fail(
            "closed_counts",
            f"must be above open_counts ({cfg.open_counts}): 0 is open, 255 closed",
            cfg.closed_counts,
        )
    t.finish()
    return cfg


def _pump(t: _Table) -> PumpConfig:
    max_flow = t.number("max_flow_ml_s", default=20.0, low=0.001, high=10_000.0)
    cfg = PumpConfig(
        port=t.port(),
        baudrate=t.integer("baudrate", default=9600, low=300, high=12_000_000),
        timeout_s=t.number("timeout_s", default=0.5, low=0.01, high=30.0),
        default_flow_ml_s=t.number("default_flow_ml_s", default=5.0, low=0.0, high=max_flow),
        max_flow_ml_s=max_flow,
    )
    t.finish()
    return cfg


def _arm(t: _Table) -> ArmConfig:
    host = t.string("host", required=True, example='host = "192.168.1.10"')
    if not host.strip():
        t.fail("host", "must be the arm's IP address or host name", host)
    cfg = ArmConfig(
        host=host,
        speed_m_s=t.number("speed_m_s", default=0.05, low=0.001, high=1.0),
        accel_m_s2=t.number("accel_m_s2", default=0.25, low=0.001, high=5.0),
        max_lift_m=t.number("max_lift_m", default=0.30, low=0.0, high=1.0),
        frequency_hz=t.number("frequency_hz", default=125.0, low=1.0, high=500.0),
    )
    t.finish()
    return cfg


def _scale(t: _Table) -> ScaleConfig:
    cfg = ScaleConfig(
        port=t.port(),
        baudrate=t.integer("baudrate", default=9600, low=300, high=12_000_000),
        command=t.string("command", default="Q"),
        timeout_s=t.number("timeout_s", default=1.0, low=0.01, high=30.0),
        settle_timeout_s=t.number("settle_timeout_s", default=5.0, low=0.0, high=120.0),
        tare_g=t.number("tare_g", default=0.0, low=0.0, high=1e6),
        density_g_ml=t.number("density_g_ml", default=1.0, low=0.01, high=30.0),
        stream_hz=t.number("stream_hz", default=0.0, low=0.0, high=100.0),
    )
    if not cfg.command.strip():
        t.fail("command", 'must be the scale\'s print command (A&D: "Q")', cfg.command)
    t.finish()
    return cfg


# -- validation helpers -------------------------------------------------------------------------

_MISSING: Final = object()


class _Table:
    """One TOML table being validated; remembers which keys were read to reject the rest."""

    def __init__(self, source: str, name: str, values: dict[str, Any]) -> None:
        self.source = source
        self.name = name
        self.values = values
        self.used: set[str] = set()

    def fail(self, key: str, problem: str, value: object) -> None:
        got = "" if value is None else f", got {value!r}"
        raise ConfigError(f"{self.source}: [{self.name}] {key} {problem}{got}")

    def get(
        self, key: str, *, default: Any = _MISSING, required: bool = False, example: str = ""
    ) -> Any:
        self.used.add(key)
        if key in self.values:
            return self.values[key]
        if required or default is _MISSING:
            hint = f" (e.g. {example})" if example else ""
            raise ConfigError(f"{self.source}: [{self.name}] missing required key '{key}'{hint}")
        return default

    def port(self) -> str:
        port = self.string("port", required=True, example='port = "/dev/ttyUSB0"')
        if not port.strip():
            self.fail("port", "must name the serial device (e.g. /dev/ttyUSB0)", port)
        return port

    def string(
        self, key: str, *, default: Any = _MISSING, required: bool = False, example: str = ""
    ) -> str:
        value = self.get(key, default=default, required=required, example=example)
        if not isinstance(value, str):
            self.fail(key, "must be a string (in quotes)", value)
        return str(value)

    def boolean(self, key: str, *, default: bool) -> bool:
        value = self.get(key, default=default)
        if not isinstance(value, bool):
            self.fail(key, "must be true or false", value)
        return bool(value)

    def choice(self, key: str, choices: tuple[str, ...], *, default: str) -> str:
        value = self.get(key, default=default)
        if value not in choices:
            options = ", ".join(f'"{c}"' for c in choices)
            self.fail(key, f"must be one of {options}", value)
        return str(value)

    def integer(self, key: str, *, default: int, low: int, high: int) -> int:
        value = self.get(key, default=default)
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(key, f"must be a whole number from {low} to {high}", value)
        if not low <= value <= high:
            self.fail(key, f"must be from {low} to {high}", value)
        return int(value)

    def number(
        self,
        key: str,
        *,
        default: Any = _MISSING,
        low: float = -math.inf,
        high: float = math.inf,
        value: Any = _MISSING,
    ) -> float:
        if value is _MISSING:
            value = self.get(key, default=default)
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
        ):
            self.fail(key, "must be a number", value)
        if not low <= value <= high:
            bounds = f"at least {low:g}" if high == math.inf else f"from {low:g} to {high:g}"
            self.fail(key, f"must be {bounds}", value)
        return float(value)

    def finish(self) -> None:
        for key in self.values:
            if key not in self.used:
                known = sorted(self.used)
                raise ConfigError(
                    f"{self.source}: [{self.name}] unknown key '{key}'"
                    f"{_suggest(key, known)} (known keys: {', '.join(known)})"
                )


def _suggest(word: str, options: Any) -> str:
    close = difflib.get_close_matches(word, list(options), n=1)
    return f"; did you mean '{close[0]}'?" if close else ""


def _drop_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _drop_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_drop_none(v) for v in value]
    return value
