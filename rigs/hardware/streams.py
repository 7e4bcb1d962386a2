"""The hardware rig's capture streams: camera, tactile skin, gripper state, scale.

Every sample gets two times: ``log_time_ns`` is the rig clock when it was published, and
``publish_time_ns`` (also written into the message's own time field) is when the device
captured it, mapped into the same clock: a camera buffer timestamp, the arrival of a tactile
frame's last byte, the middle of a gripper status transaction.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.message import Message

from rigs.hardware.camera import OpenCVCamera
from rigs.hardware.capture import CaptureStream, FaultHandler
from rigs.hardware.clock import MonotonicClock
from rigs.hardware.robotiq import Robotiq2F85
from rigs.hardware.scale import SerialScale
from rigs.hardware.tactile import SerialTactileSensor
from rigs.rig import Sink
from schemas.errors import DeviceError
from schemas.topics import CAMERA, GRIPPER_STATE, GROUND_TRUTH, TACTILE
from schemas.vt_liquid_pb2 import TactileFrame, VolumeSample


@dataclass(frozen=True, slots=True)
class StreamWiring:
    """What every capture stream of a rig is connected to."""

    clock: MonotonicClock
    publish: Sink
    on_fault: FaultHandler


class _DeviceStream(CaptureStream):
    """A capture stream that publishes what its device read, stamped in the rig's clock."""

    def __init__(self, wiring: StreamWiring, *, device: str, topic: str, timeout_s: float) -> None:
        super().__init__(device=device, topic=topic, timeout_s=timeout_s, on_fault=wiring.on_fault)
        self.clock = wiring.clock
        self.publish = wiring.publish

    def emit(self, capture_ns: int, msg: Message) -> None:
        """Publish ``msg`` on this stream's topic, captured at ``capture_ns`` (log time now)."""
        self.publish(self.topic, self.clock.now_ns(), capture_ns, msg)

    def midpoint_ns(self, before_monotonic_ns: int) -> int:
        """The middle of a transaction that began at ``before_monotonic_ns`` and ends now, in
        the rig's clock: when a polled device took its reading."""
        return self.clock.from_monotonic_ns((before_monotonic_ns + time.monotonic_ns()) // 2)


class CameraStream(_DeviceStream):
    """JPEG frames on /camera/image; ``drops`` are the camera's ``missed_frames``."""

    def __init__(self, camera: OpenCVCamera, wiring: StreamWiring) -> None:
        super().__init__(
            wiring, device=camera.name, topic=CAMERA, timeout_s=camera.config.timeout_s
        )
        self.camera = camera
        self._missed_before = 0

    def prepare(self) -> None:
        self.camera.start()
        self._missed_before = self.camera.missed_frames

    def step(self) -> int:
        got = self.camera.read()
        if got is None:
            return 0
        frame, stamp_ns = got
        self.drops = self.camera.missed_frames - self._missed_before
        capture_ns = self.clock.from_monotonic_ns(stamp_ns)
        msg = CompressedImage(
            frame_id=self.camera.config.frame_id, data=self.camera.encode(frame), format="jpeg"
        )
        msg.timestamp.FromNanoseconds(capture_ns)
        self.emit(capture_ns, msg)
        return 1


class TactileStream(_DeviceStream):
    """Frames on /tactile. ``sequence`` also advances past bad frames, so gaps show losses."""

    def __init__(self, sensor: SerialTactileSensor, wiring: StreamWiring) -> None:
        super().__init__(
            wiring, device=sensor.name, topic=TACTILE, timeout_s=sensor.config.timeout_s
        )
        self.sensor = sensor
        self.sequence = 0
        self._bad_seen = 0
        self.bad_frames = 0
        """Bad frames during this stream."""

    def prepare(self) -> None:
        self.sensor.flush()
        self._bad_seen = self.sensor.bad_frames

    def step(self) -> int:
        frames = self.sensor.read_frames()
        bad = self.sensor.bad_frames - self._bad_seen
        if bad:
            self._bad_seen += bad
            self.bad_frames += bad
            self.drops += bad
            self.sequence += bad
        for received_ns, values in frames:
            self.sequence += 1
            capture_ns = self.clock.from_monotonic_ns(received_ns)
            msg = TactileFrame(
                capture_time_ns=capture_ns,
                sensor_id=self.sensor.sensor_id,
                sequence=self.sequence,
                flux_ut=values,
            )
            self.emit(capture_ns, msg)
        return len(frames)


class _PolledStream(_DeviceStream):
    """A device read on a fixed schedule; a missed slot counts as a drop."""

    def __init__(
        self, wiring: StreamWiring, *, rate_hz: float, device: str, topic: str, timeout_s: float
    ) -> None:
        super().__init__(wiring, device=device, topic=topic, timeout_s=timeout_s)
        self.period_ns = round(1e9 / rate_hz)
        self._due_ns = 0

    def prepare(self) -> None:
        self._due_ns = time.monotonic_ns()

    def step(self) -> int:
        if not self.sleep_until(self._due_ns):
            return 0
        late_slots = (time.monotonic_ns() - self._due_ns) // self.period_ns
        if late_slots > 0:
            self.drops += late_slots
            self._due_ns += late_slots * self.period_ns
        self._due_ns += self.period_ns
        return self.poll()

    def poll(self) -> int:
        raise NotImplementedError


class GripperStream(_PolledStream):
    """Status polls at ``poll_hz`` on /gripper/state; ``max_failed_polls`` in a row end it."""

    def __init__(self, gripper: Robotiq2F85, wiring: StreamWiring) -> None:
        cfg = gripper.config
        super().__init__(
            wiring,
            rate_hz=cfg.poll_hz,
            device=gripper.name,
            topic=GRIPPER_STATE,
            # a dead gripper is reported by the failed polls; this catches a blocked port
            timeout_s=cfg.max_failed_polls * (cfg.retries + 1) * cfg.timeout_s + 2.0 / cfg.poll_hz,
        )
        self.gripper = gripper
        self.failed_in_a_row = 0

    def poll(self) -> int:
        before_ns = time.monotonic_ns()
        try:
            status = self.gripper.read_status()
        except DeviceError as exc:
            self.failed_in_a_row += 1
            self.drops += 1
            if self.failed_in_a_row >= self.gripper.config.max_failed_polls:
                raise DeviceError(
                    f"{exc} ({self.failed_in_a_row} state polls in a row failed)"
                ) from None
            return 0
        self.failed_in_a_row = 0
        capture_ns = self.midpoint_ns(before_ns)
        self.emit(capture_ns, self.gripper.state_message(status, capture_time_ns=capture_ns))
        return 1


class ScaleStream(_PolledStream):
    """Balance readings (stable or not) as ground-truth volume, for a cup standing on it."""

    def __init__(self, scale: SerialScale, wiring: StreamWiring, *, rate_hz: float) -> None:
        super().__init__(
            wiring,
            rate_hz=rate_hz,
            device=scale.name,
            topic=GROUND_TRUTH,
            timeout_s=3 * scale.config.timeout_s + 2.0 / rate_hz,
        )
        self.scale = scale

    def poll(self) -> int:
        before_ns = time.monotonic_ns()
        grams = self.scale.read_any_g()
        capture_ns = self.midpoint_ns(before_ns)
        msg = VolumeSample(
            sample_time_ns=capture_ns,
            volume_ml=self.scale.volume_ml(grams),
            source=VolumeSample.SCALE,
        )
        self.emit(capture_ns, msg)
        return 1
