"""The simulated camera, measured in its own JPEG frames (never from the simulator's numbers)."""

from __future__ import annotations

import itertools
from typing import Any

import cv2
import numpy as np
import pytest

from rigs.rig import TrialSpec
from rigs.sim import SimConfig, SimRig
from rigs.sim.roi import camera_roi_px, pinhole
from schemas import topics
from tests.support.sim import cup_pixels, drive_trial, grasp_and_lift, new_rig


def _decode(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return img.astype(np.int16)


def _frame_at(rig: SimRig, seconds: float, **trial: Any) -> np.ndarray:
    """The frame at ``seconds`` of a trial held from 1.0 s on (lifted at 1.2 s)."""
    frames: dict[int, bytes] = {}

    def sink(topic: str, t: int, _p: int, msg: Any) -> None:
        if topic == topics.CAMERA:
            frames[t] = msg.data

    rig.subscribe(sink)
    grasp_and_lift(rig, TrialSpec(trial_id="cam", **trial), open_s=0.2, lift_s=seconds - 1.2)
    rig.end_trial()
    rig.unsubscribe(sink)
    return _decode(frames[max(frames)])


def test_level_line_moves_up_the_image_as_the_volume_rises() -> None:
    # Same seed: the same scene, pose, lighting and noise; only the water differs. The liquid's
    # top in the cup's column is found where a frame differs from the empty cup's frame.
    empty = _frame_at(new_rig(), 2.5, volume_ml=0.0, seed=31)
    tops = []
    for volume in (25.0, 60.0, 95.0, 130.0):
        frame = _frame_at(new_rig(), 2.5, volume_ml=volume, seed=31)
        diff = np.abs(frame - empty).sum(axis=2)
        changed = diff > 60
        cols = np.nonzero(changed.sum(axis=0) > 10)[0]
        column = int(np.median(cols))
        profile = diff[:, column - 2 : column + 3].mean(axis=1)
        rows = np.nonzero(profile > 60)[0]
        tops.append(int(rows[0]))
    assert all(b < a for a, b in itertools.pairwise(tops)), tops
    assert tops[0] - tops[-1] > 30  # tens of pixels over 25-130 ml


def _liquid_bottom_rows(rec_frames: list[bytes]) -> list[int]:
    """Lowest row of dyed water (blue excess over red) in the cup's column, per frame."""
    out = []
    for data in rec_frames:
        img = _decode(data)
        excess = img[:, :, 0] - img[:, :, 2]
        mask = excess > 40
        cols = np.nonzero(mask.sum(axis=0) > 10)[0]
        column = int(np.median(cols))
        rows = np.nonzero(mask[:, column - 2 : column + 3].mean(axis=1) > 0.5)[0]
        out.append(int(rows[-1]))
    return out


@pytest.mark.parametrize("fraction, sinks", [(0.7, True), (1.6, False)])
def test_cup_sinks_in_the_image_when_it_slips(fraction: float, sinks: bool) -> None:
    config = SimConfig.from_dict({"camera": {"clutter_min": 0, "clutter_max": 0}})
    probe = SimRig(config)
    md = probe.begin_trial(TrialSpec(trial_id="p", volume_ml=150.0, seed=22))
    weight_n = (10.0 + 150.0 * 0.998) * 1e-3 * 9.80665
    force = fraction * weight_n / md["friction_limit_per_newton_grip"]
    rec = drive_trial(
        SimRig(config),
        volume_ml=150.0,
        seed=22,
        force_n=force,
        compensate_perturbation=True,
        hold_s=1.5,
    )
    start, end = rec.phases["hold"], rec.phases["release"]
    t0 = rec.metadata["start_time_ns"]
    frames = [m.data for t, m in rec.of(topics.CAMERA) if start <= (t - t0) * 1e-9 <= end]
    # median over a few frames at each end: camera shake moves single frames by a pixel or two
    first = float(np.median(_liquid_bottom_rows(frames[:5])))
    last = float(np.median(_liquid_bottom_rows(frames[-5:])))
    bottoms = [first, last]
    moved = last - first
    if sinks:
        assert moved > 5, bottoms
    else:
        assert abs(moved) <= 1, bottoms


def test_pump_stream_falls_from_the_nozzle_to_the_cup() -> None:
    def run(pump: bool) -> np.ndarray:
        rig = new_rig()
        frames: list[bytes] = []
        rig.subscribe(
            lambda topic, t, p, m: frames.append(m.data) if topic == topics.CAMERA else None
        )
        grasp_and_lift(rig, TrialSpec(trial_id="s", scenario="fill", volume_ml=40.0, seed=12))
        if pump:
            rig.pump.set(on=True, flow_ml_s=8.0)
        rig.wait(0.6)
        rig.end_trial()
        return _decode(frames[-1])

    diff = np.abs(run(True) - run(False)).sum(axis=2) > 40
    rows = np.nonzero(diff.any(axis=1))[0]
    cols = np.nonzero(diff.any(axis=0))[0]
    assert len(rows) > 0
    # a thin vertical jet from near the top of the frame down into the cup
    assert rows[0] < 120 and rows[-1] - rows[0] > 100
    upper = diff[rows[0] : rows[0] + 60]
    width = np.nonzero(upper.any(axis=0))[0]
    assert width[-1] - width[0] < 15 and len(cols) > 0


def test_nuisances_vary_between_trials() -> None:
    a = _frame_at(new_rig(), 1.5, volume_ml=50.0, seed=1)
    b = _frame_at(new_rig(), 1.5, volume_ml=50.0, seed=2)
    # lighting, white balance and the scene change with the seed
    assert np.abs(a.mean(axis=(0, 1)) - b.mean(axis=(0, 1))).max() > 2.0


@pytest.mark.slow
def test_the_camera_region_holds_the_cup_its_water_and_the_jet_over_many_seeds() -> None:
    # Rendered frames (raw, before JPEG) of 24 trials: static and fill, empty to full, nominal
    # grips, 2 N, 20 N and 0.4 N (slipping); the cup standing, grasped, lifting, lifted, filling
    # and lowering; each trial with its own camera mount error, shake, defocus, motion blur.
    cfg = SimConfig()
    roi = camera_roi_px(cfg)
    assert roi == SimRig().camera_roi_px
    x, y, w, h = roi
    assert min(x, y) >= 0 and x + w <= 640 and y + h <= 480 and w < 640 / 2
    nozzle_x = cfg.pump.nozzle_offset_mm * 1e-3
    jet = np.array([[nozzle_x, 0.0, 0.05 + 0.09], [nozzle_x, 0.0, 0.05 + 0.09 + 0.02]])
    rim_px, above_px = pinhole(cfg).project(jet)
    jet_px = float(rim_px[1] - above_px[1])
    assert 30.0 < jet_px < 50.0  # 20 mm of jet, in pixels
    rng = np.random.default_rng(5)
    closest = 10**6
    shots = 0
    for seed in range(24):
        fill = seed % 2 == 1
        volume = float(rng.uniform(0.0, 60.0 if fill else 150.0))
        force = (0.4, 20.0, None, 2.0)[seed % 4]  # 0.4 N: the cup slips and drops
        for shot in cup_pixels(seed, volume_ml=volume, force_n=force, fill=fill):
            ys, xs = np.nonzero(shot.mask)
            rows = np.bincount(ys, minlength=480)
            top = int(np.nonzero(rows > 20)[0][0])  # the cup's top edge in this frame
            near = ys >= top - jet_px  # the cup, its water, and the jet's last 20 mm
            where = f"seed {seed}, {shot.what}"
            assert near.sum() > 2000, where
            assert x <= xs[near].min() and xs[near].max() < x + w, where
            assert y <= ys[near].min() and ys[near].max() < y + h, where
            # Higher up there is only the jet, leaving the region through its top edge.
            if shot.what == "fill":
                assert (~near).any(), where
            if (~near).any():
                assert fill and x <= xs[~near].min() and xs[~near].max() < x + w, where
            closest = min(
                closest,
                int(xs[near].min() - x),
                int(x + w - 1 - xs[near].max()),
                int(ys[near].min() - y),
                int(y + h - 1 - ys[near].max()),
            )
            shots += 1
    assert shots >= 24 * 7 and closest >= 5, closest


@pytest.mark.parametrize("seed", [100, 101, 17])
def test_the_region_blurred_where_it_moved_gives_the_frames_of_a_whole_blur(seed: int) -> None:
    # Two renderers with the same seeds draw the same world frame by frame through a grasp,
    # a lift (shake, motion blur) and a fill (the surface and the jet move): one re-blurs
    # only the boxes around what moved since its last frame, the other the whole region.
    from rigs.sim.camera import CameraRenderer
    from rigs.sim.rig import sub_seeds

    rig = SimRig(camera=False)
    spec = TrialSpec(trial_id="blur", scenario="fill", volume_ml=40.0, seed=seed)
    seeds = sub_seeds(seed)
    rig.begin_trial(spec)
    world = rig.world
    assert world is not None

    def renderer() -> CameraRenderer:
        rngs = np.random.default_rng(seeds["camera"]), np.random.default_rng(seeds["scene"])
        return CameraRenderer(rig.config, world, rngs[0], rngs[1])

    fast, whole = renderer(), renderer()
    whole._region_blur.incremental = False
    rig.gripper.command(position_m=0.0, speed_m_s=0.05, force_n=8.0)
    plan = [(0.8, None), (1.0, "lift"), (4.0, "pump")]
    frames = reused = 0
    for seconds, action in plan:
        if action == "lift":
            rig.arm.lift(0.05)
        elif action == "pump":
            rig.pump.set(on=True, flow_ml_s=8.0)
        for _ in range(round(seconds * 30)):
            rig.wait(1 / 30)
            key = fast._region_blur._key
            a = fast.render().copy()
            reused += key is not None and key == fast._region_blur._key
            assert np.array_equal(a, whole.render()), f"frame {frames}"
            frames += 1
    assert frames == 174 and reused > 60, reused
