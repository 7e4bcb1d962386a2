"""Read glitches of the skin: one channel jumping between frames is replaced, a load change is
not; the pipeline hands the estimator the cleaned frame."""

from __future__ import annotations

import math

import numpy as np

from replay.controllers import GraspPlans
from replay.estimator import Estimate
from replay.pipeline import Pipeline
from replay.player import Step
from schemas.tactile import GLITCH_JUMP_UT, N_CHANNELS, despike


def test_a_single_channel_spike_is_replaced_by_the_previous_value() -> None:
    prev = np.linspace(0, 50, N_CHANNELS).astype(np.float32)
    frame = prev + 0.5
    frame[7] += 200.0
    clean, replaced = despike(prev, frame)
    assert replaced.tolist() == [i == 7 for i in range(N_CHANNELS)]
    assert clean[7] == prev[7]
    assert np.allclose(np.delete(clean, 7), np.delete(frame, 7))


def test_a_load_change_moving_many_channels_is_kept() -> None:
    prev = np.zeros(N_CHANNELS, np.float32)
    frame = np.full(N_CHANNELS, 2 * GLITCH_JUMP_UT, np.float32)
    clean, replaced = despike(prev, frame)
    assert not replaced.any() and np.array_equal(clean, frame)


def test_two_channels_jumping_with_the_rest_of_the_frame_moving_are_kept() -> None:
    prev = np.zeros(N_CHANNELS, np.float32)
    frame = np.full(N_CHANNELS, GLITCH_JUMP_UT / 2, np.float32)
    frame[[3, 4]] = 3 * GLITCH_JUMP_UT
    _, replaced = despike(prev, frame)
    assert not replaced.any()


class _Recording:
    uses_image = False
    uses_tactile = True
    needs_baseline = False
    reads_grip_force = False
    grip_window_s = 0.0
    model_id = "recording"
    interval_ml = None

    def __init__(self) -> None:
        self.seen: list[np.ndarray] = []

    def interval(self, volume_ml: float) -> tuple[float, float]:
        return math.nan, math.nan

    def estimate(self, image, tactile, *, input_time_ns, **_kw) -> Estimate:  # type: ignore[no-untyped-def]
        self.seen.append(np.array(tactile))
        return Estimate(float(tactile[0]), None, 0, input_time_ns)


def _step(i: int, frame: np.ndarray) -> Step:
    return Step(
        index=i, time_ns=i * 100_000_000, tactile_ut=frame, image=None, image_time_ns=None,
        pump_on=True, flow_ml_s=5.0, phase="fill", phase_since_ns=0, grip_force_n=4.0,
    )  # fmt: skip


def _pipeline_and_frames(jump_ut: float) -> tuple[_Recording, Pipeline, np.ndarray, np.ndarray]:
    """A pipeline on a recording estimator, a flat frame and a copy with channel 0 moved."""
    est = _Recording()
    pipe = Pipeline(est, target_ml=80.0, plans=GraspPlans.around(4.0))  # type: ignore[arg-type]
    base = np.full(N_CHANNELS, 10.0, np.float32)
    moved = base.copy()
    moved[0] += jump_ut
    return est, pipe, base, moved


def test_the_pipeline_estimates_from_the_cleaned_frame() -> None:
    est, pipe, base, spiked = _pipeline_and_frames(250.0)
    decisions = [pipe.step(_step(i, f)) for i, f in enumerate([base, spiked, base])]
    assert [float(s[0]) for s in est.seen] == [10.0, 10.0, 10.0]
    assert pipe.glitches == 1
    assert all(d.pump_command is not False for d in decisions)  # the spike did not stop it


def test_a_jump_that_persists_is_taken_one_frame_late() -> None:
    est, pipe, base, moved = _pipeline_and_frames(100.0)
    for i, f in enumerate([base, moved, moved, moved]):
        pipe.step(_step(i, f))
    assert [float(s[0]) for s in est.seen] == [10.0, 10.0, 110.0, 110.0]
