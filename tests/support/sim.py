"""Simulated-rig trials run by the recorder's protocol, keeping what they publish (for
tests/rigs/test_sim_*.py)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from google.protobuf.message import Message

from recorder.protocol import ProtocolResult, run_trial
from rigs.rig import LIFT_HEIGHT_M, Rig, TrialSpec
from rigs.sim import SimConfig, SimRig
from schemas import topics
from schemas.messages import TactileFrame, TrialEvent
from schemas.tactile import BX, BZ


@dataclass
class Recording:
    metadata: dict[str, Any] = field(default_factory=dict)
    outcome: dict[str, Any] = field(default_factory=dict)
    messages: list[tuple[str, int, int, Message]] = field(default_factory=list)
    protocol: ProtocolResult = field(default_factory=ProtocolResult)
    phases: dict[str, float] = field(default_factory=dict)
    """Seconds after the trial's start at which each phase of the protocol began."""
    sink_mm: float = 0.0
    """How far the cup slid down through the pads by the end of the hold."""
    level_mm: float = 0.0
    """Flat-surface level at the end of the hold (the simulator's number)."""

    def of(self, topic: str) -> list[tuple[int, Message]]:
        return [(t, m) for name, t, _p, m in self.messages if name == topic]

    def tactile(self) -> tuple[np.ndarray, np.ndarray]:
        """(times in s since trial start, frames as an (n, 27) array)."""
        rows = self.of(topics.TACTILE)
        t0 = self.metadata["start_time_ns"]
        times = np.array([(t - t0) * 1e-9 for t, _m in rows])
        return times, np.array([list(m.flux_ut) for _t, m in rows])

    def window_mean(self, start_s: float, end_s: float) -> np.ndarray:
        t, x = self.tactile()
        sel = (t >= start_s) & (t < end_s)
        assert sel.any(), f"no tactile frames in [{start_s}, {end_s})"
        return x[sel].mean(axis=0)

    def hold_change(self, axis: tuple[int, ...]) -> float:
        """Mean over taxels of the hold-phase mean minus the pre-grasp mean, uT."""
        pre = self.window_mean(0.0, self.phases["close"])
        hold = self.window_mean(self.phases["hold"] + 1.0, self.phases["release"])
        return float((hold - pre)[list(axis)].mean())

    def events(self, kind: int) -> list[Message]:
        return [m for _t, m in self.of(topics.EVENTS) if m.kind == kind]


def drive_trial(
    rig: SimRig,
    *,
    volume_ml: float | None,
    seed: int,
    force_n: float | None = None,
    hold_s: float = 2.0,
    compensate_perturbation: bool = False,
    fill_flow_ml_s: float | None = None,
    fill_to_ml: float | None = None,
) -> Recording:
    """One trial run by the recorder's protocol (:func:`recorder.protocol.run_trial`, default
    :class:`ProtocolConfig`), keeping all it publishes and the log time of each phase.

    ``force_n`` replaces the grip force the rig proposes (the protocol reads it from the trial
    info); ``compensate_perturbation`` commands ``force_n`` minus the trial's drawn force
    perturbation, so the applied setpoint is exactly ``force_n``. ``fill_flow_ml_s`` makes it a
    fill trial, stopped by a closed-loop controller once the simulator's exact volume reaches
    ``fill_to_ml`` (so the stop lands within one tactile period of the target).
    """
    rec = Recording()

    def sink(topic: str, log_ns: int, pub_ns: int, msg: Message) -> None:
        rec.messages.append((topic, log_ns, pub_ns, msg))
        if topic == topics.EVENTS and msg.kind == TrialEvent.PHASE and msg.phase == "release":
            world = rig.world  # the end of the hold, before the arm lowers the cup
            assert world is not None
            rec.sink_mm = world.sink_mm()
            rec.level_mm = world.level_mm

    fill = fill_flow_ml_s is not None
    if fill and fill_to_ml is None:
        raise ValueError("a fill trial needs fill_to_ml")
    spec = TrialSpec(
        trial_id=f"t{seed}",
        scenario="fill" if fill else "static",
        volume_ml=volume_ml,
        target_ml=fill_to_ml if fill else None,
        flow_ml_s=fill_flow_ml_s,
        hold_s=hold_s,
        seed=seed,
    )

    def reached(rig_: Rig, _log_ns: int, _frame: TactileFrame) -> bool:
        assert fill_to_ml is not None
        return (rig_.ground_truth_ml() or 0.0) >= fill_to_ml

    rig.subscribe(sink)
    try:
        rec.metadata = rig.begin_trial(spec)
        info = dict(rec.metadata)
        if force_n is not None:
            info["grip_force_n"] = force_n
        if compensate_perturbation:
            info["grip_force_n"] -= rec.metadata["grip_force_perturbation_n"]
        rec.protocol = run_trial(
            rig, spec, trial_info=info, fill_controller=reached if fill else None
        )
        rec.phases = rec.protocol.phase_starts_s(rec.metadata["start_time_ns"])
        rec.outcome = rig.end_trial()
    finally:
        rig.unsubscribe(sink)
    return rec


def grasp_and_lift(
    rig: SimRig, spec: TrialSpec, *, open_s: float = 0.0, close_s: float = 1.0, lift_s: float = 1.0
) -> dict[str, Any]:
    """Begin the trial, then (in simulated seconds) wait ``open_s`` with the jaws open, close
    on the cup at the rig's grip force for ``close_s``, lift it by the protocol's height and
    wait ``lift_s``: a trial held in the air, for looking at frames or timing the rig. Returns
    the trial info."""
    info = rig.begin_trial(spec)
    rig.wait(open_s)
    rig.gripper.command(position_m=0.0, speed_m_s=0.05, force_n=info["grip_force_n"])
    rig.wait(close_s)
    rig.arm.lift(LIFT_HEIGHT_M)
    rig.wait(lift_s)
    return info


@dataclass
class CupPixels:
    """Where the cup, its water and the jet are drawn in one rendered frame (raw BGR, before
    JPEG), found as the pixels that differ between two renderings of the same trial whose cup
    and water have opposite colours (same seeds: the same scene, pose, shake and noise)."""

    what: str
    """The moment of the trial ("approach", "lifting", "fill", ...)."""
    mask: np.ndarray
    """(height, width) bool."""
    frame: np.ndarray
    """The frame with the default colours (for looking at it)."""


def cup_pixels(
    seed: int,
    *,
    volume_ml: float,
    force_n: float | None = None,
    fill: bool = False,
    threshold: int = 25,
) -> list[CupPixels]:
    """Render a trial's frames at the moments the protocol holds the cup: standing (jaws
    open), grasped, lifting (moving: shake x3, motion blur), lifted, filling (the jet, sloshing),
    lowering. The trial is run by the recorder's protocol on a camera-free rig (a fill: open
    loop at 10 ml/s, 25 ml); the shots are taken as its phases begin and on the tactile frames
    after them, by three renderers drawing the same world."""
    from rigs.sim.camera import CameraRenderer
    from rigs.sim.rig import sub_seeds

    rig = SimRig(camera=False)
    rig.connect()
    spec = TrialSpec(
        trial_id=f"roi{seed}",
        scenario="fill" if fill else "static",
        volume_ml=volume_ml,
        target_ml=volume_ml + 25.0 if fill else None,
        flow_ml_s=10.0 if fill else None,
        hold_s=0.0 if fill else 0.5,
        seed=seed,
    )
    info = rig.begin_trial(spec)
    if force_n is not None:
        info["grip_force_n"] = force_n
    world = rig.world
    assert world is not None
    seeds = sub_seeds(seed)
    base = SimConfig()
    dark = SimConfig.from_dict(
        {"camera": {"cup_color_bgr": [0, 0, 0]}, "liquid": {"color_bgr": [0, 0, 0]}}
    )
    light = SimConfig.from_dict(
        {
            "camera": {"cup_color_bgr": [255, 255, 255], "cup_opacity": 0.6},
            "liquid": {"color_bgr": [255, 255, 255], "opacity": 0.9},
        }
    )

    def renderer(cfg: SimConfig) -> CameraRenderer:
        rngs = np.random.default_rng(seeds["camera"]), np.random.default_rng(seeds["scene"])
        return CameraRenderer(cfg, world, rngs[0], rngs[1])

    views = renderer(base), renderer(dark), renderer(light)
    out: list[CupPixels] = []

    def shot(what: str) -> None:
        frames = [v.render().astype(np.int16) for v in views]
        mask = np.abs(frames[1] - frames[2]).max(axis=2) > threshold
        out.append(CupPixels(what, mask, frames[0].astype(np.uint8)))

    # phase -> what a shot at its start shows; then (what, tactile frames into the phase)
    at_start = {"approach": "approach", "lift": "grasped", "fill": "lifted", "hold": "lifted"}
    during = {
        "lift": [("lifting", 1), ("lifting", 2), ("lifting", 3)],
        "fill": [("fill", 5), ("fill", 10), ("fill", 15), ("fill", 20)],
        "release": [("lowering", 2)],
    }
    phase = [""]
    frames_into = [0]

    def sink(topic: str, _log_ns: int, _pub_ns: int, msg: Message) -> None:
        if topic == topics.EVENTS and msg.kind == TrialEvent.PHASE:
            if msg.phase == "hold" and phase[0] == "fill":
                return  # the cup stays lifted: already shot as the fill began
            phase[0], frames_into[0] = msg.phase, 0
            if msg.phase in at_start:
                shot(at_start[msg.phase])
        elif topic == topics.TACTILE:
            frames_into[0] += 1
            for what, n in during.get(phase[0], []):
                if n == frames_into[0]:
                    shot(what)

    rig.subscribe(sink)
    run_trial(rig, spec, trial_info=info)
    rig.end_trial()
    return out


def new_rig(config: SimConfig | None = None) -> SimRig:
    rig = SimRig(config)
    rig.connect()
    return rig


__all__ = [
    "BX",
    "BZ",
    "CupPixels",
    "Recording",
    "cup_pixels",
    "drive_trial",
    "grasp_and_lift",
    "new_rig",
]
