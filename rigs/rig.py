"""The rig interfaces: what the trial protocol and the closed-loop controllers talk to.

A :class:`Rig` bundles the devices (camera, tactile skin, gripper, pump, optional arm and scale)
and one :class:`Clock`. The simulated rig (``rigs.sim``) and the hardware rig
(``rigs.hardware``) implement the same interfaces, so the protocol and the controllers cannot
tell them apart; only the trial metadata says which rig recorded a log.

Data flows out of a rig through :meth:`Rig.publish`: every sample becomes a
``(topic, log_time_ns, publish_time_ns, message)`` tuple handed to each subscribed sink (the
recorder's writer queue, a live view, a controller). Topics and message types are those of
:mod:`schemas.topics`. ``log_time_ns`` comes from the rig's clock (monotonic, anchored to wall
time at trial start for hardware, simulated time for the simulator); device timestamps go in
``publish_time_ns`` and in the message's own time field.

Time moves on only through :meth:`Rig.wait` and :meth:`Rig.wait_for`: on hardware they sleep
while capture threads publish; in the simulator they advance the physics and publish the samples
that fall due, in log-time order, on the calling thread, so a simulated trial is deterministic.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from google.protobuf.message import Message

LIFT_HEIGHT_M = 0.05
"""How high the trial protocol lifts a grasped container, m. Part of the rig contract: a rig's
camera region (``camera_roi_px``) must hold the container both on the table and lifted."""

Sink = Callable[[str, int, int, Message], None]
"""Receives ``(topic, log_time_ns, publish_time_ns, message)``; must not block for long."""


class Clock(Protocol):
    def now_ns(self) -> int:
        """Current log time, integer nanoseconds since the Unix epoch; never goes backwards."""
        ...


# -- devices ------------------------------------------------------------------------------------
# Each device is commanded from the protocol thread; its samples are published by the rig.


class Camera(Protocol):
    width: int
    height: int
    fps: float


class TactileSensor(Protocol):
    sensor_id: str
    rate_hz: float

    @property
    def bad_frames(self) -> int:
        """Frames rejected so far (bad sync, wrong length, non-finite values)."""
        ...


class Gripper(Protocol):
    def command(self, *, position_m: float, speed_m_s: float, force_n: float) -> None:
        """Move towards ``position_m`` (opening, 0 = closed), stopping at ``force_n`` on contact."""
        ...

    def open(self) -> None: ...

    @property
    def max_force_n(self) -> float: ...


class Pump(Protocol):
    def set(self, *, on: bool, flow_ml_s: float | None = None) -> None:
        """Switch the pump; ``flow_ml_s`` changes the commanded flow (None keeps the current)."""
        ...

    @property
    def flow_ml_s(self) -> float: ...

    @property
    def calibration_tolerance_frac(self) -> float:
        """How far the delivered flow may be from the commanded one, as a fraction: the room the
        fill protocol's safety limit leaves above the labelled range
        (:func:`recorder.protocol.fill_safety_limit_ml`), since it counts commanded volume."""
        ...


class Arm(Protocol):
    def lift(self, height_m: float) -> None:
        """Raise the gripper by ``height_m`` from its grasp pose."""
        ...

    def lower(self) -> None:
        """Return to the grasp pose (the cup back on the table)."""
        ...

    def move(self, *, dx_m: float = 0.0, dy_m: float = 0.0, dz_m: float = 0.0) -> None:
        """A manipulation move relative to the current pose (e.g. carry the cup)."""
        ...


class Scale(Protocol):
    def read_g(self) -> float: ...


# -- trials -------------------------------------------------------------------------------------


@dataclass(slots=True)
class TrialSpec:
    """What the protocol asks of one trial; the rig fills in what it decides (perturbations)."""

    trial_id: str
    scenario: str = "static"
    """"static" (volume already in the cup) or "fill" (the pump runs while holding)."""
    volume_ml: float | None = None
    """Static: the pre-measured volume (None: the rig draws one). Fill: the starting volume."""
    target_ml: float | None = None
    """Fill: the volume to stop at (open-loop protocol or closed-loop controller)."""
    flow_ml_s: float | None = None
    grip_force_n: float | None = None
    """None: the rig's nominal grip force, with its perturbation."""
    hold_s: float = 5.0
    seed: int | None = None
    batch_index: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


class Rig(ABC):
    """A set of devices and a clock. Subclasses: ``SimRig``, ``HardwareRig``."""

    kind: str = ""
    """"sim" or "hardware"; written into the trial metadata."""

    camera: Camera
    tactile: TactileSensor
    gripper: Gripper
    pump: Pump | None = None
    arm: Arm | None = None
    scale: Scale | None = None
    clock: Clock

    def __init__(self) -> None:
        self._sinks: list[Sink] = []
        self._latest: dict[str, tuple[int, int, Message]] = {}
        self._lock = threading.Condition()

    # lifecycle
    @abstractmethod
    def connect(self) -> None:
        """Open every device. Raises :class:`schemas.errors.DeviceError` with the device named."""

    @abstractmethod
    def disconnect(self) -> None:
        """Release every device; safe to call twice and after a failed connect."""

    def __enter__(self) -> Rig:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    @abstractmethod
    def begin_trial(self, spec: TrialSpec) -> dict[str, Any]:
        """Prepare a trial (simulator: build the world from the spec and seed) and start the
        streams. Returns metadata to record: ``container``, ``premeasured_volume_ml``, ``seeds``,
        the resolved ``rig_config``, and any perturbations drawn."""

    @abstractmethod
    def end_trial(self) -> dict[str, Any]:
        """Stop the streams. Returns outcome values: ``final_measured_volume_ml`` where known,
        ``drops`` per stream, ``events`` counts (slips, deformation)."""

    # time
    @abstractmethod
    def wait(self, seconds: float) -> None:
        """Let ``seconds`` of rig time pass while the streams publish."""

    @abstractmethod
    def wait_for(self, topic: str, timeout_s: float = 1.0) -> tuple[int, Message] | None:
        """Block until the next sample on ``topic`` is published; return ``(log_time_ns,
        message)``, or None after ``timeout_s`` of rig time with none."""

    # data out
    def subscribe(self, sink: Sink) -> None:
        self._sinks.append(sink)

    def unsubscribe(self, sink: Sink) -> None:
        if sink in self._sinks:
            self._sinks.remove(sink)

    def publish(self, topic: str, log_time_ns: int, publish_time_ns: int, message: Message) -> None:
        """Hand a sample to every sink and remember it as the topic's latest."""
        with self._lock:
            self._latest[topic] = (log_time_ns, publish_time_ns, message)
            self._lock.notify_all()
        for sink in list(self._sinks):
            sink(topic, log_time_ns, publish_time_ns, message)

    def latest(self, topic: str) -> tuple[int, Message] | None:
        """The newest sample published on ``topic``, as ``(log_time_ns, message)``."""
        with self._lock:
            item = self._latest.get(topic)
        return None if item is None else (item[0], item[2])

    def ground_truth_ml(self) -> float | None:
        """The exact volume where the rig knows it (simulator); None on hardware."""
        return None
