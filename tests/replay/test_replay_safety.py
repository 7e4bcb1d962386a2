"""The pour's guard: the estimate against the pump, frozen sensors, novel estimates; the pump's
bound relative to the target; and the stops in a closed-loop fill on the simulated rig."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from recorder.protocol import fill_bound_ml
from replay.cli import fill_main
from replay.safety import FROZEN_FRAMES, NOVEL_STEPS, PourCheck, PourGuard, pour_guard
from schemas import topics as T
from schemas.log import open_log
from schemas.messages import TrialEvent
from tests.support.replay import sim_tactile_checkpoint

RNG = np.random.default_rng(0)


def _frame() -> np.ndarray:
    return RNG.normal(0.0, 2.0, 27).astype(np.float32)


def test_the_check_lets_an_estimate_within_the_tolerance_through() -> None:
    check = PourCheck(start_ml=10.0, tolerance_frac=0.12, band_ml=5.0)
    # 50 ml delivered: 60 expected, 0.12 x 50 + 5 = 11 ml allowed either side
    for _ in range(50):
        assert check.step(70.5, 50.0) is None
        assert check.step(49.5, 50.0) is None


def test_the_check_stops_after_its_steps_of_disagreement_and_names_both_volumes() -> None:
    check = PourCheck(start_ml=0.0, tolerance_frac=0.12, band_ml=5.0, steps=10)
    stops = [check.step(30.0, 60.0) for _ in range(10)]
    assert stops[:9] == [None] * 9
    stop = stops[9]
    assert stop is not None and not stop.fault
    assert "estimate disagrees with the pump" in stop.reason
    assert "30.0 ml estimated" in stop.reason and "60.0 ml delivered" in stop.reason
    assert "below" in stop.reason


def test_one_agreeing_step_restarts_the_count_and_a_missing_estimate_is_not_judged() -> None:
    check = PourCheck(start_ml=0.0, tolerance_frac=0.1, band_ml=2.0, steps=3)
    assert check.step(0.0, 50.0) is None
    assert check.step(0.0, 50.0) is None
    assert check.step(50.0, 50.0) is None  # agrees: the count starts again
    assert check.step(math.nan, 50.0) is None
    assert check.step(0.0, 50.0) is None
    assert check.step(0.0, 50.0) is None
    assert check.step(0.0, 50.0) is not None


def test_a_frozen_skin_is_a_fault_after_identical_frames() -> None:
    guard = PourGuard(None)
    frame = _frame()
    assert guard.sensors(_frame(), None) is None
    got = [guard.sensors(frame.copy(), None) for _ in range(FROZEN_FRAMES)]
    assert got[: FROZEN_FRAMES - 1] == [None] * (FROZEN_FRAMES - 1)
    stop = got[-1]
    assert stop is not None and stop.fault and "tactile sensor frozen" in stop.reason


def test_a_frozen_camera_stops_only_a_model_that_reads_it() -> None:
    jpeg = b"\xff\xd8same frame"
    blind = PourGuard(None, watch_camera=False)
    seeing = PourGuard(None, watch_camera=True)
    for _ in range(FROZEN_FRAMES):
        assert blind.sensors(_frame(), jpeg) is None
        last = seeing.sensors(_frame(), jpeg)
    assert last is not None and "camera frozen" in last.reason


def test_consecutive_novel_estimates_stop_and_the_stop_is_given_once() -> None:
    guard = PourGuard(None)
    kwargs = {"sensor_stop": None, "estimate_ml": 10.0, "delivered_ml": 10.0}
    for _ in range(NOVEL_STEPS - 1):
        assert guard.step(novel=True, **kwargs) is None
    assert guard.step(novel=False, **kwargs) is None  # the run restarts
    got = [guard.step(novel=True, **kwargs) for _ in range(NOVEL_STEPS)]
    assert got[-1] is not None and "estimate unfamiliar" in got[-1].reason
    assert guard.stopped is got[-1]
    assert guard.step(novel=True, **kwargs) is None


def test_the_band_is_twice_the_interval() -> None:
    guard = pour_guard(
        uses_tactile=True, uses_image=False, interval_ml=4.0, start_ml=0.0, tolerance_frac=0.1
    )
    assert guard.check is not None and guard.check.band_ml == 8.0
    assert guard.watch_tactile and not guard.watch_camera


def test_the_pumps_bound_follows_the_target() -> None:
    assert fill_bound_ml(40.0, 0.0, 0.12) == pytest.approx(44.8)
    assert fill_bound_ml(140.0, 20.0, 0.12) == pytest.approx(134.4)


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("safety")


def _fill_with(work: Path, name: str, config: str, *extra: str) -> tuple[int, dict, Path]:
    ckpt = sim_tactile_checkpoint(work)
    rig = work / f"{name}.toml"
    rig.write_text(config)
    out, summary = work / name, work / f"{name}.json"
    argv = [
        "--rig", "sim", "--config", str(rig), "--model", str(ckpt), "--target-ml", "80",
        "--flow-ml-s", "15", "--hold-s", "0.3", "--out", str(out), "--seed", "11",
        "--json", str(summary), "--threads", "1", "--no-camera", "-q", *extra,
    ]  # fmt: skip
    code = fill_main(argv)
    return code, json.loads(summary.read_text()), out / "fill_0000.mcap"


def test_a_frozen_skin_in_a_fill_stops_the_pump_with_the_reason_in_log_and_summary(
    work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, summary, path = _fill_with(
        work, "frozen", '[rig]\nkind = "sim"\n\n[sim.faults]\nskin_freeze_after_s = 1.0\n'
    )
    assert code == 1
    run = summary["runs_detail"][0]
    assert run["fill_stop"] == "safety" and "tactile sensor frozen" in run["reason"]
    assert "pump stopped early" in capsys.readouterr().out
    log = open_log(path)
    assert log.outcome is not None and log.outcome.status == "complete"
    assert "tactile sensor frozen" in log.outcome.reason
    faults = [m for m in log.messages([T.EVENTS]) if m.message.kind == TrialEvent.FAULT]
    assert faults and "tactile sensor frozen" in faults[0].message.text
    # the pump went off within 1 s of the freeze becoming visible (1 s after it started)
    fill_start = next(
        m.log_time_ns
        for m in log.messages([T.EVENTS])
        if m.message.kind == TrialEvent.PHASE and m.message.phase == "fill"
    )
    off = next(
        m.log_time_ns for m in log.messages([T.PUMP_STATE]) if not m.message.on and
        m.log_time_ns > fill_start
    )  # fmt: skip
    assert (off - fill_start) / 1e9 < 1.0 + 1.0
    assert run["final_ml"] < 80.0


def test_a_silent_skin_in_a_fill_stops_the_pump(work: Path) -> None:
    code, summary, _ = _fill_with(
        work,
        "silent",
        '[rig]\nkind = "sim"\n\n[sim.faults]\nskin_silent_after_s = 1.0\nskin_silent_s = 3.0\n',
    )
    assert code == 1
    run = summary["runs_detail"][0]
    assert run["fill_stop"] == "safety" and "silent" in run["reason"]
    assert run["final_ml"] < 80.0


def test_a_late_fused_volume_takes_the_weight_the_estimator_chooses() -> None:
    import torch

    from training.inference import volumes_from_outputs
    from training.model import ModelConfig

    out = {
        "volume": torch.tensor([0.5, 0.5, 0.5]),
        "volume_touch": torch.tensor([0.2, 0.2, 0.2]),
        "volume_image": torch.tensor([0.6, 0.6, 0.6]),
    }
    config = ModelConfig(modality="fused", task="reg", n_classes=15)
    weights = np.asarray([math.nan, 1.0, 0.0], np.float32)  # own, image alone, touch alone
    got = volumes_from_outputs(
        out, config=config, max_volume_ml=100.0, bin_width_ml=10.0, image_weight=weights
    )
    np.testing.assert_allclose(got.numpy(), [50.0, 60.0, 20.0], rtol=1e-6)


def test_the_guard_knows_a_frozen_camera_without_stopping_a_model_that_can_go_on() -> None:
    guard = pour_guard(
        uses_tactile=True,
        uses_image=True,
        interval_ml=4.0,
        start_ml=0.0,
        tolerance_frac=0.1,
        late_fused=True,
    )
    for _ in range(FROZEN_FRAMES):
        assert guard.sensors(_frame(), b"same") is None
    assert guard.camera_frozen
