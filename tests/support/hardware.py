"""The hardware rig on emulated devices: a video file as the camera, the skin, pump and balance
on pseudo-terminals, the gripper behind a pymodbus RTU server, and the TOML config naming them.

:func:`start_emulated_bench` starts the emulators; the fixtures of tests/conftest.py wrap it.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from rigs.hardware.emulators import (
    PtyDevice,
    PumpEmulator,
    Robotiq2F85Emulator,
    Robotiq2F85Model,
    ScaleEmulator,
    TactileEmulator,
    write_test_video,
)

Tuning = Mapping[str, Mapping[str, str]]
"""Per config table, extra ``key = value`` lines (values as TOML literals)."""

QUICK_TUNING: Tuning = {
    "camera": {"jpeg_quality": "80", "timeout_s": "1.0"},
    "tactile": {"timeout_s": "0.5"},
    # an emulated gripper answers in a Python thread beside the rig's: 0.1 s was missed on a busy
    # test machine, and an answer that comes after its request gave up fails the next poll too
    "gripper": {"timeout_s": "0.3", "retries": "0", "poll_hz": "10.0", "max_failed_polls": "2"},
    "pump": {"timeout_s": "0.3"},
    "scale": {"tare_g": "30.0", "timeout_s": "0.3"},
}
"""Short device timeouts (s), so that a vanished device ends a test within a second."""


@dataclass
class EmulatedBench:
    """Every emulated device of one hardware rig, and the config file pointing at them."""

    video: Path
    size: tuple[int, int]
    """Camera frame (width, height), px."""
    skin_port: PtyDevice
    skin: TactileEmulator
    pump_port: PtyDevice
    pump: PumpEmulator
    gripper: Robotiq2F85Emulator
    config: Path
    scale_port: PtyDevice | None = None
    scale: ScaleEmulator | None = None
    name: str = "emulated bench"
    container: str = "test cup"
    tuning: Tuning = field(default_factory=lambda: QUICK_TUNING)
    extra: list[str] = field(default_factory=list)
    """Further config text appended as it is (e.g. an ``[arm]`` table)."""

    def write_config(self, **overrides: str) -> Path:
        """Write the config; ``overrides`` replace a table's port (or source) line, e.g.
        ``pump='port = "/dev/none"'``."""
        ports = {
            "camera": f'source = "{self.video}"',
            "tactile": f'port = "{self.skin_port.path}"',
            "gripper": f'port = "{self.gripper.port}"',
            "pump": f'port = "{self.pump_port.path}"',
        }
        if self.scale_port is not None:
            ports["scale"] = f'port = "{self.scale_port.path}"'
        ports.update(overrides)
        width, height = self.size
        fixed = {
            "camera": {"width": str(width), "height": str(height), "fps": "30.0"},
            "tactile": {"format": '"binary"', "rate_hz": str(self.skin.rate_hz)},
        }
        text = f'[rig]\nname = "{self.name}"\ncontainer = "{self.container}"\n'
        for table, port in ports.items():
            lines = {**fixed.get(table, {}), **self.tuning.get(table, {})}
            text += f"\n[{table}]\n{port}\n" + "".join(f"{k} = {v}\n" for k, v in lines.items())
        self.config.write_text(text + "\n".join(self.extra), encoding="utf-8")
        return self.config

    def stop(self) -> None:
        """Stop every emulator and close its pseudo-terminal."""
        self.skin.stop()
        self.pump.stop()
        if self.scale is not None:
            self.scale.stop()
        self.gripper.stop()
        for port in (self.skin_port, self.pump_port, self.scale_port):
            if port is not None:
                port.close()


@contextmanager
def start_emulated_bench(
    folder: Path,
    *,
    size: tuple[int, int] = (160, 120),
    video_frames: int = 15,
    skin_rate_hz: float = 20.0,
    object_counts: int = 150,
    scale_g: float | None = 130.0,
    name: str = "emulated bench",
    container: str = "test cup",
    tuning: Tuning = QUICK_TUNING,
) -> Iterator[EmulatedBench]:
    """Start the emulators (files in ``folder``), write the config, stop them all on exit.

    ``object_counts``: where the emulated fingers meet the object while closing (Robotiq
    position counts, 0 open to 255 closed); ``scale_g``: the balance's reading, None for a rig
    without a balance."""
    width, height = size
    video = write_test_video(
        folder / "cam.avi", frames=video_frames, width=width, height=height, fps=30.0
    )
    skin_port, pump_port = PtyDevice(), PtyDevice()
    scale_port = PtyDevice() if scale_g is not None else None
    model = Robotiq2F85Model(object_counts=object_counts, activation_s=0.05)
    bench = EmulatedBench(
        video=video,
        size=size,
        skin_port=skin_port,
        skin=TactileEmulator(skin_port, fmt="binary", rate_hz=skin_rate_hz).start(),
        pump_port=pump_port,
        pump=PumpEmulator(pump_port),
        gripper=Robotiq2F85Emulator(model).start(),
        config=folder / "rig.toml",
        scale_port=scale_port,
        scale=ScaleEmulator(scale_port, grams=scale_g)
        if scale_port and scale_g is not None
        else None,
        name=name,
        container=container,
        tuning=tuning,
    )
    try:
        bench.write_config()
        yield bench
    finally:
        bench.stop()
