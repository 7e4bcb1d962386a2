"""The hardware rig: real devices behind the :class:`rigs.rig.Rig` interface.

Built from a validated :class:`rigs.hardware.config.RigConfig`. Each streaming device (camera,
tactile skin, gripper state poll, optionally the balance) has its own capture thread that
publishes through :meth:`Rig.publish`; commands (gripper, pump, arm) run on the caller's
thread. The pump's state is published on /pump/state whenever a command changes it.

A device that fails or goes silent for its ``timeout_s`` ends the trial: its
:class:`DeviceError`, naming the device, is raised from the next :meth:`HardwareRig.wait` or
:meth:`HardwareRig.wait_for` on the protocol thread (and reported by
:meth:`HardwareRig.end_trial`). :meth:`HardwareRig.disconnect` always releases every device
and is safe to call twice; the pump is switched off first.
"""

from __future__ import annotations

import logging
import time
from typing import Any, Protocol

from google.protobuf.message import Message

from rigs.hardware.camera import OpenCVCamera
from rigs.hardware.capture import CaptureStream
from rigs.hardware.clock import MonotonicClock
from rigs.hardware.config import RigConfig
from rigs.hardware.pump import SerialPump
from rigs.hardware.robotiq import Robotiq2F85
from rigs.hardware.scale import SerialScale
from rigs.hardware.streams import (
    CameraStream,
    GripperStream,
    ScaleStream,
    StreamWiring,
    TactileStream,
)
from rigs.hardware.tactile import SerialTactileSensor
from rigs.hardware.ur import URArm
from rigs.rig import Rig, TrialSpec
from schemas.errors import ConfigError, DeviceError
from schemas.topics import PUMP_STATE, TACTILE
from schemas.vt_liquid_pb2 import PumpState

_log = logging.getLogger(__name__)

_POLL_S = 0.02
"""How often wait()/wait_for() look at the streams' health."""
_JOIN_S = 2.0
"""How long end_trial() waits for each capture thread to finish its current read."""


class _Device(Protocol):
    @property
    def name(self) -> str: ...

    def connect(self) -> None: ...

    def close(self) -> None: ...


class HardwareRig(Rig):
    """Camera, tactile skin, Robotiq 2F-85, and the optional pump, UR arm and balance."""

    kind = "hardware"
    camera: OpenCVCamera
    tactile: SerialTactileSensor
    gripper: Robotiq2F85
    pump: SerialPump | None
    arm: URArm | None
    scale: SerialScale | None
    clock: MonotonicClock

    def __init__(self, config: RigConfig, *, clock: MonotonicClock | None = None) -> None:
        if config.kind != "hardware":
            raise ConfigError(f"{config.source}: [rig] kind is {config.kind!r}, not 'hardware'")
        if config.camera is None or config.tactile is None or config.gripper is None:
            raise ConfigError(
                f"{config.source}: a hardware rig needs [camera], [tactile] and [gripper]"
            )
        super().__init__()
        self.config = config
        self.clock = clock or MonotonicClock()
        self.camera = OpenCVCamera(config.camera)
        self.tactile = SerialTactileSensor(config.tactile)
        self.gripper = Robotiq2F85(config.gripper)
        self.pump = SerialPump(config.pump, on_change=self._publish_pump) if config.pump else None
        self.arm = URArm(config.arm) if config.arm else None
        self.scale = SerialScale(config.scale) if config.scale else None
        self._streams: list[CaptureStream] = []
        self._fault: DeviceError | None = None
        self._connected = False

    # -- lifecycle -----------------------------------------------------------------------------

    def connect(self) -> None:
        """Open every configured device; on any failure release those opened and re-raise."""
        if self._connected:
            return
        try:
            for device in self._devices():
                device.connect()
        except BaseException:
            self.disconnect()
            raise
        self._connected = True

    def disconnect(self) -> None:
        """Stop the streams and release every device, pump first; never raises."""
        try:
            self._stop_streams()
        finally:
            self._connected = False
            for device in reversed(self._devices()):
                try:
                    device.close()
                except Exception as exc:  # keep releasing the rest
                    _log.warning("%s: error while closing: %s", device.name, exc)

    def _devices(self) -> list[_Device]:
        """In connect order; released in reverse (so the pump goes off first)."""
        optional: list[_Device | None] = [self.scale, self.arm, self.pump]
        devices: list[_Device] = [self.camera, self.tactile, self.gripper]
        return devices + [d for d in optional if d is not None]

    # -- trials --------------------------------------------------------------------------------

    def begin_trial(self, spec: TrialSpec) -> dict[str, Any]:
        """Anchor the clock, weigh (if there is a balance and no volume given), mark the arm's
        grasp pose, start the streams and wait for a first sample from each."""
        if not self._connected:
            raise DeviceError("hardware rig: begin_trial() before connect()")
        if self._streams:
            raise DeviceError("hardware rig: begin_trial() while a trial is running")
        self.clock.anchor()
        self._fault = None
        with self._lock:
            self._latest.clear()
        meta: dict[str, Any] = {
            "container": str(spec.extra.get("container", self.config.container)),
            "premeasured_volume_ml": spec.volume_ml,
            "premeasured_volume_source": "spec" if spec.volume_ml is not None else "none",
            "seeds": {},
            "rig_name": self.config.name,
        }
        if self.scale is not None:
            grams = self.scale.read_g()
            meta["scale_start_g"] = grams
            if spec.volume_ml is None:
                meta["premeasured_volume_ml"] = self.scale.volume_ml(grams)
                meta["premeasured_volume_source"] = "scale"
        if self.arm is not None:
            self.arm.mark_grasp_pose()
        self._streams = self._make_streams()
        try:
            for stream in self._streams:
                stream.start()
            self._await_first_samples()
        except BaseException:
            self._stop_streams()
            raise
        if self.pump is not None:
            self._publish_pump(self.pump.state(source="protocol"))
        meta["rig_config"] = {**self.config.to_dict(), "devices": self._device_info()}
        return meta

    def end_trial(self) -> dict[str, Any]:
        """Stop the streams. Returns ``drops``, ``bad_frames`` and ``counts`` per topic, the
        ``final_measured_volume_ml`` (balance, if any) and ``fault`` (message, if one ended
        the trial)."""
        streams = list(self._streams)
        self._stop_streams()
        outcome: dict[str, Any] = {
            "drops": {s.topic: s.drops for s in streams},
            "counts": {s.topic: s.samples for s in streams},
            "bad_frames": {
                TACTILE: sum(s.bad_frames for s in streams if isinstance(s, TactileStream))
            },
            "events": {},
            "final_measured_volume_ml": None,
        }
        if self.scale is not None and self._fault is None:
            try:
                grams = self.scale.read_g()
                outcome["scale_end_g"] = grams
                outcome["final_measured_volume_ml"] = self.scale.volume_ml(grams)
            except DeviceError as exc:
                self._fault = exc
        if self._fault is not None:
            outcome["fault"] = str(self._fault)
        return outcome

    def _make_streams(self) -> list[CaptureStream]:
        wiring = StreamWiring(clock=self.clock, publish=self.publish, on_fault=self._on_fault)
        streams: list[CaptureStream] = [
            CameraStream(self.camera, wiring),
            TactileStream(self.tactile, wiring),
            GripperStream(self.gripper, wiring),
        ]
        if self.scale is not None and self.scale.config.stream_hz > 0:
            streams.append(ScaleStream(self.scale, wiring, rate_hz=self.scale.config.stream_hz))
        return streams

    def _await_first_samples(self) -> None:
        deadline = {s.topic: time.monotonic() + s.timeout_s for s in self._streams}
        waiting = {s.topic: s for s in self._streams}
        while waiting:
            self._raise_fault()
            for topic in list(waiting):
                if self.latest(topic) is not None:
                    del waiting[topic]
                elif time.monotonic() > deadline[topic]:
                    stream = waiting[topic]
                    raise DeviceError(
                        f"{stream.device}: no sample within {stream.timeout_s:g} s of the trial "
                        f"start"
                    )
            time.sleep(_POLL_S)

    def _stop_streams(self) -> None:
        streams, self._streams = self._streams, []
        for stream in streams:
            stream.request_stop()
        for stream in streams:
            if not stream.join(_JOIN_S):
                _log.warning("%s: capture thread still blocked in a read", stream.device)

    def _device_info(self) -> dict[str, Any]:
        info: dict[str, Any] = {"camera": dict(self.camera.info)}
        if self.pump is not None:
            info["pump"] = {"identity": self.pump.identity}
        return info

    # -- time ----------------------------------------------------------------------------------

    def wait(self, seconds: float) -> None:
        """Sleep ``seconds`` while the streams publish; raises the first device fault."""
        deadline = time.monotonic() + max(0.0, seconds)
        while True:
            self._raise_fault()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            with self._lock:
                self._lock.wait_for(lambda: self._fault is not None, min(remaining, _POLL_S))

    def wait_for(self, topic: str, timeout_s: float = 1.0) -> tuple[int, Message] | None:
        """Block until a sample newer than the current latest arrives on ``topic``."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._lock:
            before = self._latest.get(topic)
        while True:
            self._raise_fault()
            with self._lock:
                current = self._latest.get(topic)
                if current is not None and current is not before:
                    return current[0], current[2]
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None

                def newer() -> bool:
                    return self._fault is not None or self._latest.get(topic) is not before

                self._lock.wait_for(newer, min(remaining, _POLL_S))

    @property
    def fault(self) -> DeviceError | None:
        """The device error that ended the current trial, if any."""
        return self._fault

    def _on_fault(self, error: DeviceError) -> None:
        with self._lock:
            if self._fault is None:
                self._fault = error
            self._lock.notify_all()

    def _raise_fault(self) -> None:
        if self._fault is None:
            now_ns = time.monotonic_ns()
            for stream in self._streams:
                silent_ns = stream.silent_for_ns(now_ns)
                if silent_ns > stream.timeout_s * 1e9:
                    self._on_fault(
                        DeviceError(
                            f"{stream.device}: no sample for {silent_ns / 1e9:.1f} s "
                            f"(unplugged or stalled?)"
                        )
                    )
                    break
        if self._fault is not None:
            raise self._fault

    # -- pump state ----------------------------------------------------------------------------

    def _publish_pump(self, state: PumpState) -> None:
        now_ns = self.clock.now_ns()
        state.capture_time_ns = now_ns
        self.publish(PUMP_STATE, now_ns, now_ns, state)
