"""``SimRig``: the simulated rig behind the same interfaces as the hardware rig.

Time is simulated: it moves only inside :meth:`SimRig.wait` and :meth:`SimRig.wait_for`, which
step the world at ``physics_rate_hz`` and publish every sample that falls due, in log-time
order, on the calling thread. The log time of step ``n`` of a trial is
``SIM_EPOCH_NS + batch_index * 3600 s + n / physics_rate_hz``; camera, tactile, gripper and
ground-truth samples land exactly on steps (their rates divide the physics rate), so a trial is
a pure function of its spec, seed and config, bytes for bytes.
"""

from __future__ import annotations

import dataclasses
import math
import secrets
import time
from typing import Any, Final

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.message import Message
from google.protobuf.timestamp_pb2 import Timestamp

from rigs.rig import Rig, TrialSpec
from rigs.sim.camera import CameraRenderer
from rigs.sim.config import SimConfig
from rigs.sim.cup import CupGeometry
from rigs.sim.devices import SimArm, SimCamera, SimGripper, SimPump, SimTactile, finite
from rigs.sim.faults import TrialFaults
from rigs.sim.roi import camera_roi_px
from rigs.sim.skin import SkinSensor, SkinTrial
from rigs.sim.world import Draws, World
from schemas import vt_liquid_pb2 as pb
from schemas.errors import ConfigError, DeviceError
from schemas.topics import CAMERA, EVENTS, GRIPPER_STATE, GROUND_TRUTH, PUMP_STATE, TACTILE

SIM_EPOCH_NS: Final = 1_767_225_600 * 1_000_000_000
"""2026-01-01T00:00:00Z in ns: log time zero of batch 0 (batch ``b`` starts ``b`` hours later)."""

BATCH_SPACING_NS: Final = 3600 * 1_000_000_000

SEED_NAMES: Final = (
    "perturbation",
    "volume",
    "pump",
    "liquid",
    "skin",
    "camera",
    "scene",
    "gripper",
    "faults",
)
"""Named sub-seeds drawn from a trial's seed, one generator per subsystem (a name added at the
end leaves the others' seeds as they were: ``SeedSequence.spawn`` numbers its children)."""

_EVENT_KINDS: Final = {"slip": pb.TrialEvent.SLIP, "deformation": pb.TrialEvent.DEFORMATION}


def sub_seeds(seed: int) -> dict[str, int]:
    """The named sub-seeds of a trial seed (stable: a log's seeds reproduce its trial)."""
    children = np.random.SeedSequence(seed).spawn(len(SEED_NAMES))
    return {
        name: int(child.generate_state(1)[0])
        for name, child in zip(SEED_NAMES, children, strict=True)
    }


class _SimClock:
    def __init__(self, rig: SimRig) -> None:
        self._rig = rig

    def now_ns(self) -> int:
        return self._rig._time_ns(self._rig._n)


class SimRig(Rig):
    """The simulated rig (``kind = "sim"``).

    ``camera``: False gives a camera-free rig (no frame drawn, encoded or published; for
    tactile-only evaluation), True one with a camera, None what ``config.camera.enabled`` says.
    The physics does not depend on it: the tactile, gripper, pump, event and ground-truth
    streams of a seed are identical value for value either way. ``realtime``: pace the waits
    to the wall clock.
    """

    kind = "sim"
    camera: SimCamera
    tactile: SimTactile
    gripper: SimGripper
    pump: SimPump
    arm: SimArm

    def __init__(
        self, config: SimConfig | None = None, *, realtime: bool = False, camera: bool | None = None
    ) -> None:
        super().__init__()
        cfg = config if config is not None else SimConfig()
        if camera is not None and camera != cfg.camera.enabled:
            cfg = dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, enabled=camera))
        self.config = cfg
        self.realtime = realtime
        self.geometry = CupGeometry.from_config(self.config.cup)
        self.skin_sensor = SkinSensor(self.config.skin)
        self.camera = SimCamera(self)
        self.tactile = SimTactile(self)
        self.gripper = SimGripper(self)
        self.pump = SimPump(self)
        self.arm = SimArm(self)
        self.scale = None
        self.clock = _SimClock(self)
        rate = self.config.physics_rate_hz
        self._steps_per_frame = round(rate / self.config.camera.fps)
        self._camera_on = self.config.camera.enabled
        self.camera_roi_px = camera_roi_px(self.config)
        """``[x, y, width, height]`` (px) of the frame where the grasped cup, its water and the
        jet just above it are in every trial of this rig (``rigs.sim.roi``)."""
        self._steps_per_tactile = round(rate / self.config.skin.rate_hz)
        self._base_ns = SIM_EPOCH_NS
        self._n = 0
        self._published_n = -1
        self._world: World | None = None
        self._skin: SkinTrial | None = None
        self._renderer: CameraRenderer | None = None
        self._grip_rng: np.random.Generator | None = None
        self._faults: TrialFaults | None = None
        self._wall0 = 0.0
        self._connected = False

    # -- lifecycle ---------------------------------------------------------------------------

    def connect(self) -> None:
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False
        self._world = None

    @property
    def world(self) -> World | None:
        """The running trial's world (for tests and plots), None between trials."""
        return self._world

    @property
    def renderer(self) -> CameraRenderer | None:
        """The running trial's camera renderer; None between trials and on a camera-free rig."""
        return self._renderer

    @property
    def camera_enabled(self) -> bool:
        """Whether this rig draws and publishes camera frames (``config.camera.enabled``)."""
        return self._camera_on

    def begin_trial(self, spec: TrialSpec) -> dict[str, Any]:
        cfg = self.config
        if spec.scenario not in ("static", "fill"):
            raise ConfigError(f"scenario must be 'static' or 'fill', got {spec.scenario!r}")
        if spec.batch_index < 0:
            raise ConfigError(f"batch_index must be >= 0, got {spec.batch_index}")
        seed = spec.seed if spec.seed is not None else secrets.randbits(63)
        if seed < 0:
            raise ConfigError(f"seed must be >= 0, got {seed}")
        seeds = sub_seeds(seed)
        rngs = {name: np.random.default_rng(s) for name, s in seeds.items()}
        brim = self.geometry.brim_volume_ml()
        if spec.volume_ml is None:
            volume = (
                float(rngs["volume"].uniform(0.0, cfg.static_volume_max_ml))
                if spec.scenario == "static"
                else 0.0
            )
        else:
            volume = float(spec.volume_ml)
            if not math.isfinite(volume) or not 0.0 <= volume <= brim:
                raise ConfigError(
                    f"volume_ml must be within 0-{brim:.0f} ml (the cup's brim), got {spec.volume_ml!r}"
                )
        if spec.grip_force_n is not None:
            f = spec.grip_force_n
            if not math.isfinite(f) or not 0.0 < f <= cfg.gripper.max_force_n:
                raise ConfigError(
                    f"grip_force_n must be in (0, {cfg.gripper.max_force_n}] N, got {f!r}"
                )
        pr = rngs["perturbation"]
        ct = cfg.contact
        lim = ct.contact_offset_max_mm
        mu_scale = float(np.exp(pr.normal(0.0, ct.mu_sd_frac)))
        draws = Draws(
            volume_ml=volume,
            grip_force_perturbation_n=float(pr.normal(0.0, cfg.gripper.force_perturbation_sd_n)),
            contact_offset_along_gravity_mm=float(
                np.clip(pr.normal(0.0, ct.contact_offset_sd_mm), -lim, lim)
            ),
            contact_offset_along_finger_mm=float(
                np.clip(pr.normal(0.0, ct.contact_offset_sd_mm), -lim, lim)
            ),
            mu_static=ct.mu_static * mu_scale,
            mu_kinetic=ct.mu_kinetic * mu_scale,
        )
        world = World(cfg, self.geometry, draws, pump_rng=rngs["pump"], liquid_rng=rngs["liquid"])
        skin = SkinTrial(
            self.skin_sensor,
            rngs["skin"],
            offset_along_finger_mm=draws.contact_offset_along_finger_mm,
            cup_radius_mm=self.geometry.outer_radius_mm(world.contact_mm),
        )
        # The camera draws from its own generators only, so leaving it out changes nothing else.
        renderer = (
            CameraRenderer(cfg, world, rngs["camera"], rngs["scene"]) if self._camera_on else None
        )
        self._base_ns = SIM_EPOCH_NS + spec.batch_index * BATCH_SPACING_NS
        self._n = 0
        self._published_n = -1
        self._world, self._skin, self._renderer = world, skin, renderer
        self._grip_rng = rngs["gripper"]
        self._faults = TrialFaults(cfg.faults, rngs["faults"])
        self._pump_source = "protocol"
        self._wall0 = time.monotonic()
        info: dict[str, Any] = {
            "container": cfg.cup.name,
            "premeasured_volume_ml": volume,
            "seed": seed,
            "seeds": {"trial": seed, **seeds},
            "rig_config": cfg.to_dict(),
            "rig_name": f"vt-liquid simulator ({cfg.name})",
            "scenario": spec.scenario,
            "start_time_ns": self._base_ns,
            "grip_force_n": spec.grip_force_n
            if spec.grip_force_n is not None
            else cfg.gripper.nominal_force_n,
            "grip_force_perturbation_n": draws.grip_force_perturbation_n,
            "contact_offset_along_gravity_mm": draws.contact_offset_along_gravity_mm,
            "contact_offset_along_finger_mm": draws.contact_offset_along_finger_mm,
            "mu_static": draws.mu_static,
            "mu_kinetic": draws.mu_kinetic,
            "friction_limit_per_newton_grip": 2.0 * world.mu_s_down,
            "pump_calibration": world.pump.calibration,
            "skin_gain": skin.gain,
            "camera_enabled": self._camera_on,
            "camera_roi_px": list(self.camera_roi_px),
            "cup_brim_volume_ml": brim,
            "cup_wall_mm": self.geometry.wall_mm,
            "physics_rate_hz": cfg.physics_rate_hz,
        }
        if renderer is not None:
            info["camera_exposure"] = renderer.exposure
            info["camera_defocus_px"] = renderer.defocus
            info["camera_jpeg_quality"] = renderer.quality
        return info

    def end_trial(self) -> dict[str, Any]:
        world = self.world_or_fail()
        out = {
            "final_measured_volume_ml": world.volume_ml,
            "drops": {},
            "events": {"slip": world.slip_count, "deformation": world.deformation_count},
            "spilled_ml": world.spilled_ml,
        }
        self._world = None
        self._skin = None
        self._renderer = None
        self._faults = None
        return out

    def ground_truth_ml(self) -> float | None:
        return self._world.volume_ml if self._world is not None else None

    # -- time --------------------------------------------------------------------------------

    def _time_ns(self, n: int) -> int:
        return self._base_ns + (n * 1_000_000_000) // self.config.physics_rate_hz

    def world_or_fail(self) -> World:
        """The running trial's world; a DeviceError between trials (commands need a trial)."""
        if self._world is None:
            raise DeviceError("simulated rig: no trial running (call begin_trial first)")
        return self._world

    def wait(self, seconds: float) -> None:
        """Advance ``seconds`` of simulated time (rounded to whole physics steps)."""
        finite(seconds, "wait seconds")
        if seconds < 0:
            raise ConfigError(f"wait seconds must be >= 0, got {seconds}")
        if self._world is None:
            if self.realtime:
                time.sleep(seconds)
            return
        steps = round(seconds * self.config.physics_rate_hz)
        # A positive wait always lets time pass: a caller waiting out a remainder shorter than
        # half a step would otherwise never see the clock move.
        end = self._n + (max(steps, 1) if seconds > 0 else steps)
        self._publish_due()
        while self._n < end:
            self._advance()
        self._pace()

    def wait_for(self, topic: str, timeout_s: float = 1.0) -> tuple[int, Message] | None:
        """Step until the next sample on ``topic``; None after ``timeout_s`` of simulated time."""
        finite(timeout_s, "wait_for timeout_s")
        if self._world is None:
            return None
        end = self._n + round(max(timeout_s, 0.0) * self.config.physics_rate_hz)
        got = self._publish_due(topic)
        while got is None and self._n < end:
            got = self._advance(topic)
        self._pace()
        return got

    def _advance(self, topic: str | None = None) -> tuple[int, Message] | None:
        world = self._world
        assert world is not None
        world.step()
        n = self._n = world.n
        if (
            (not self._camera_on or n % self._steps_per_frame)
            and n % self._steps_per_tactile
            and not world.events
        ):
            self._published_n = n  # nothing falls due on this step
            return None
        return self._publish_due(topic)

    def _pace(self) -> None:
        if self.realtime:
            ahead = self._wall0 + self._n / self.config.physics_rate_hz - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)

    # -- publishing --------------------------------------------------------------------------

    def _publish_due(self, topic: str | None = None) -> tuple[int, Message] | None:
        """Publish the samples of the current step (once); return the one on ``topic``."""
        n = self._n
        if self._published_n >= n:
            return None
        self._published_n = n
        world = self._world
        assert world is not None
        t_ns = self._time_ns(n)
        hit: tuple[int, Message] | None = None
        if n == 0:
            hit = self._emit(PUMP_STATE, t_ns, self._pump_msg(t_ns), topic, hit)
        if self._camera_on and n % self._steps_per_frame == 0:
            hit = self._emit(CAMERA, t_ns, self._camera_msg(t_ns), topic, hit)
        if n % self._steps_per_tactile == 0:
            tactile = self._tactile_msg(t_ns)
            if tactile is not None:  # None: an injected silence (rigs.sim.faults)
                hit = self._emit(TACTILE, t_ns, tactile, topic, hit)
            gt = pb.VolumeSample(
                sample_time_ns=t_ns, volume_ml=world.volume_ml, source=pb.VolumeSample.SIMULATOR
            )
            hit = self._emit(GROUND_TRUTH, t_ns, gt, topic, hit)
            hit = self._emit(GRIPPER_STATE, t_ns, self._gripper_msg(t_ns), topic, hit)
        if world.events:
            for ev in world.events:
                msg = pb.TrialEvent(event_time_ns=t_ns, kind=_EVENT_KINDS[ev.kind], text=ev.text)
                hit = self._emit(EVENTS, t_ns, msg, topic, hit)
            world.events.clear()
        if self.realtime:
            self._pace()
        return hit

    def _emit(
        self, name: str, t_ns: int, msg: Message, topic: str | None, hit: tuple[int, Message] | None
    ) -> tuple[int, Message] | None:
        self.publish(name, t_ns, t_ns, msg)
        if hit is None and name == topic:
            return (t_ns, msg)
        return hit

    def publish_pump_state(self, source: str) -> None:
        """Publish the pump's state now, saying who commanded it (``source``)."""
        t_ns = self._time_ns(self._n)
        self._pump_source = source
        if self.world_or_fail().pump.on and self._faults is not None:
            self._faults.pump_switched_on(t_ns)  # the injected faults' clock starts here
        self.publish(PUMP_STATE, t_ns, t_ns, self._pump_msg(t_ns))

    def _pump_msg(self, t_ns: int) -> pb.PumpState:
        pump = self.world_or_fail().pump
        return pb.PumpState(
            capture_time_ns=t_ns,
            on=pump.on,
            commanded_flow_ml_s=pump.flow_ml_s,
            source=self._pump_source,
        )

    def _camera_msg(self, t_ns: int) -> CompressedImage:
        renderer = self._renderer
        faults = self._faults
        assert renderer is not None and faults is not None
        data = faults.camera(t_ns, lambda: renderer.encode(renderer.render()))
        stamp = Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)
        return CompressedImage(
            timestamp=stamp, frame_id=self.config.camera.frame_id, data=data, format="jpeg"
        )

    def _tactile_msg(self, t_ns: int) -> pb.TactileFrame | None:
        """The skin's frame at ``t_ns``; None while an injected fault silences it."""
        world = self._world
        skin = self._skin
        faults = self._faults
        assert world is not None and skin is not None and faults is not None
        seq = skin.sequence
        flux = skin.frame(
            normal_n=world.creep_normal_n,
            shear_x_n=world.creep_shear_x_n,
            shear_y_n=world.creep_shear_y_n,
            torque_nmm=world.creep_torque_nmm,
            in_contact=world.force_n > 0.0,
            dt_s=1.0 / self.config.skin.rate_hz,
        )
        published = faults.tactile(t_ns, flux)
        if published is None:
            return None
        return pb.TactileFrame(
            capture_time_ns=t_ns,
            sensor_id=self.config.skin.skin_id,
            sequence=seq,
            flux_ut=published.tolist(),
        )

    def _gripper_msg(self, t_ns: int) -> pb.GripperState:
        world = self._world
        rng = self._grip_rng
        assert world is not None and rng is not None
        force = world.force_n
        reading = (
            max(
                0.0,
                force + self.config.gripper.force_reading_noise_n * float(rng.standard_normal()),
            )
            if force > 0
            else 0.0
        )
        return pb.GripperState(
            capture_time_ns=t_ns,
            position_m=world.gripper.q_mm * 1e-3,
            force_n=reading,
            object_detected=force > 0.0 and force >= 0.8 * world.gripper.setpoint_n,
            fault=0,
        )
