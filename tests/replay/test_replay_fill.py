"""vt-fill on the simulated rig: ordinary logs, estimates in them, the stop within one period."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from replay.cli import fill_main, replay_main
from replay.cli_common import EARLY_STOPS
from replay.player import ground_truth_at, ground_truth_series
from schemas import topics as T
from schemas.log import open_log
from schemas.messages import TrialEvent
from schemas.tactile import MIN_BASELINE_FRAMES
from tests.support.replay import (
    BIN,
    FILLED,
    run_cli,
    sim_tactile_checkpoint,
    tiny_checkpoint,
    with_interval,
)

PERIOD_NS = 100_000_000  # the skin's 10 Hz
TARGET_ML = 40.0


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fill")


@pytest.fixture(scope="module")
def fills(work: Path) -> tuple[Path, dict]:
    ckpt = sim_tactile_checkpoint(work)
    out, summary = work / "fills", work / "fills.json"
    argv = [
        "--rig", "sim", "--model", str(ckpt), "--target", str(TARGET_ML), "--runs", "2",
        "--flow-ml-s", "15", "--hold-s", "0.5", "--out", str(out), "--seed", "4",
        "--json", str(summary), "--threads", "1",
    ]  # fmt: skip
    code = fill_main(argv)
    result = json.loads(summary.read_text())
    # the tiny model may leave a fill to the pump's bound: vt-fill then says so with exit 1
    early = [r for r in result["runs_detail"] if r["fill_stop"] in EARLY_STOPS]
    assert code == (1 if early else 0)
    assert all(r["reason"] for r in early)
    return out, result


def test_fills_are_ordinary_logs_that_pass_vt_check(fills: tuple[Path, dict]) -> None:
    out, summary = fills
    logs = sorted(out.glob("fill_*.mcap"))
    assert len(logs) == 2 == summary["runs"]
    res = run_cli("vt-check", *logs)
    assert res.returncode == 0, res.stdout + res.stderr
    for path in logs:
        log = open_log(path)
        assert log.metadata.scenario == "fill"
        assert log.metadata.target_volume_ml == TARGET_ML
        assert log.metadata.rig == "sim"


def test_every_fill_frame_has_an_estimate_and_the_stop_follows_within_one_period(
    fills: tuple[Path, dict],
) -> None:
    out, _ = fills
    for path in sorted(out.glob("fill_*.mcap")):
        log = open_log(path)
        fill_start = next(
            m.log_time_ns
            for m in log.messages([T.EVENTS])
            if m.message.kind == TrialEvent.PHASE and m.message.phase == "fill"
        )
        estimates = [m for m in log.messages([T.ESTIMATE])]
        assert estimates, path
        tactile_in_fill = [
            m.log_time_ns for m in log.messages([T.TACTILE]) if m.log_time_ns > fill_start
        ]
        stops = [
            m
            for m in log.messages([T.PUMP_STATE])
            if m.message.source == "pump_controller" and not m.message.on
        ]
        assert len(stops) == 1, path
        stop = stops[0]
        # eq. 4.1: the pump runs until the first estimate at or above the target ...
        reached = [e for e in estimates if e.message.volume_ml >= TARGET_ML]
        assert reached, path
        first = reached[0]
        assert all(
            e.message.volume_ml < TARGET_ML for e in estimates if e.log_time_ns < first.log_time_ns
        )
        # ... and the command reaches the pump within one tactile period of that frame.
        assert 0 <= stop.log_time_ns - first.message.input_time_ns < PERIOD_NS
        # One estimate per tactile frame of the fill, up to the stop.
        assert [e.message.input_time_ns for e in estimates] == [
            t for t in tactile_in_fill if t <= first.message.input_time_ns
        ]
        assert first.message.model_id.startswith("tactile-reg-")
        assert first.message.latency_ns > 0


def test_grasp_plans_reach_the_gripper_as_named_commands(fills: tuple[Path, dict]) -> None:
    out, _ = fills
    log = open_log(sorted(out.glob("fill_*.mcap"))[0])
    grasp = [
        m.message
        for m in log.messages([T.GRIPPER_COMMAND])
        if m.message.source == "grasp_controller"
    ]
    assert grasp
    assert {c.plan for c in grasp} <= {"light", "medium", "heavy"}
    nominal = next(
        m.message.force_n
        for m in log.messages([T.GRIPPER_COMMAND])
        if m.message.source == "protocol" and m.message.plan != "open"
    )
    forces = {c.plan: c.force_n for c in grasp}
    if "light" in forces:
        assert forces["light"] < nominal
    if "heavy" in forces:
        assert forces["heavy"] > nominal


def test_summary_gives_the_papers_error_and_the_estimates_error_at_the_stop(
    fills: tuple[Path, dict],
) -> None:
    _, summary = fills
    variant = summary["variants"]["grasp controller"]
    assert variant["runs"] == 2
    detail = summary["runs_detail"]
    for run in detail:
        assert run["fill_stop"] == "controller"
        # the paper's E = |Ve - Vg|: the expected (target) volume against the volume in the
        # cup after the pump stopped (the simulator's exact final volume)
        assert run["final_source"] == "rig"
        assert run["error_ml"] == pytest.approx(abs(TARGET_ML - run["final_ml"]))
        assert run["overshoot_ml"] == pytest.approx(run["final_ml"] - TARGET_ML)
        # the estimate's own error at the stop: against the log's ground truth at that frame
        log = open_log(Path(run["log"]))
        stop_frame = next(
            m.message.input_time_ns for m in reversed(list(log.messages([T.ESTIMATE])))
        )
        gt_t, gt = ground_truth_series(log)
        truth = float(ground_truth_at(np.asarray([stop_frame]), gt_t, gt)[0])
        assert run["stop_ground_truth_ml"] == pytest.approx(truth)
        assert run["estimate_error_at_stop_ml"] == pytest.approx(
            abs(run["stop_estimate_ml"] - truth)
        )
        # Vg - Ve split in two signed terms: the estimate against the truth at the stop, and
        # what reached the cup after it (the pump chain's dead time, positive)
        assert run["estimate_minus_truth_at_stop_ml"] == pytest.approx(
            run["stop_estimate_ml"] - truth
        )
        assert run["after_stop_ml"] == pytest.approx(run["final_ml"] - truth)
        assert run["after_stop_ml"] > 0.0
        assert run["stop_low_ml"] is None and run["truth_in_interval_at_stop"] is None
        assert run["baseline_frames"] >= MIN_BASELINE_FRAMES
    errors = [r["error_ml"] for r in detail]
    assert variant["error_ml"]["mean"] == pytest.approx(sum(errors) / 2)
    assert summary["error_ml"] == variant["error_ml"]
    at_stop = [r["estimate_error_at_stop_ml"] for r in detail]
    assert variant["estimate_error_at_stop_ml"]["mean"] == pytest.approx(sum(at_stop) / 2)
    after = [r["after_stop_ml"] / r["flow_ml_s"] for r in detail]
    assert variant["after_stop_s"]["mean"] == pytest.approx(sum(after) / 2)
    assert variant["after_stop_ml"]["n"] == variant["estimate_minus_truth_at_stop_ml"]["n"] == 2
    assert summary["stop_rule"] == "estimate" and summary["interval_ml"] is None
    assert {"slips", "deformations", "grasp_success_rate", "overshoot_ml"} <= set(variant)
    assert "abs_overshoot_ml" not in variant  # that is E now


def test_a_tactile_only_model_fills_without_the_camera(fills: tuple[Path, dict]) -> None:
    out, summary = fills
    assert summary["camera"] is False
    assert all(r["camera"] is False for r in summary["runs_detail"])
    for path in sorted(out.glob("fill_*.mcap")):
        log = open_log(path)
        assert log.counts().get(T.CAMERA, 0) == 0
        assert log.metadata.rig_config["camera"]["enabled"] is False


def test_camera_options_override_the_choice(work: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ckpt = sim_tactile_checkpoint(work)
    out, summary = work / "with_camera", work / "with_camera.json"
    argv = [
        "--model", str(ckpt), "--target", "20", "--flow-ml-s", "15", "--hold-s", "0",
        "--out", str(out), "--threads", "1", "--camera", "--json", str(summary),
    ]  # fmt: skip
    code = fill_main(argv)
    result = json.loads(summary.read_text())
    assert code == (1 if result["runs_detail"][0]["fill_stop"] in EARLY_STOPS else 0)
    assert "camera off" not in capsys.readouterr().out
    assert result["camera"] is True
    assert open_log(out / "fill_0000.mcap").counts()[T.CAMERA] > 10
    image_model = tiny_checkpoint(work)
    argv = ["--model", str(image_model), "--target", "20", "--out", str(work / "nocam")]
    assert fill_main([*argv, "--no-camera"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "reads camera frames" in err, err
    assert not (work / "nocam").exists()


@pytest.mark.slow
def test_fill_with_an_image_model_logs_estimates(work: Path) -> None:
    ckpt = tiny_checkpoint(work)
    out = work / "fused"
    argv = [
        "--model", str(ckpt), "--target", "10", "--flow-ml-s", "15", "--hold-s", "0",
        "--out", str(out), "--threads", "1", "--no-grasp",
    ]  # fmt: skip
    assert fill_main(argv) == 0
    log = open_log(out / "fill_0000.mcap")
    assert log.counts()[T.CAMERA] > 10  # a model that reads images gets the camera
    estimates = list(log.messages([T.ESTIMATE]))
    assert estimates
    assert all(e.message.model_id.startswith("fused-multi-") for e in estimates)
    assert not [
        m for m in log.messages([T.GRIPPER_COMMAND]) if m.message.source == "grasp_controller"
    ]


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--target", "200"], "at most 150"),
        (["--target", "30", "--runs", "0"], "--trials 0"),
        (["--target", "30", "--rig", "hardware"], "needs --config"),
        (["--target", "30", "--flow-ml-s", "-1"], "positive flow"),
        (["--target", "30", "--rig", "hardware", "--config", "x.toml", "--no-camera"], "sim"),
    ],
)
def test_bad_fill_options_are_one_line_errors(
    work: Path, extra: list[str], match: str, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--model", str(work / "none.ckpt"), "--out", str(work / "bad"), *extra]
    assert fill_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and match in err, err


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--camera", "--no-camera"], "not allowed with"),
        (["--stop-rule", "bound"], "invalid choice"),
    ],
)
def test_fill_usage_errors_are_one_line(
    work: Path, extra: list[str], match: str, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--model", str(work / "none.ckpt"), "--target", "30", "--out", str(work / "bad")]
    with pytest.raises(SystemExit) as exc:
        fill_main([*argv, *extra])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and match in err, err


def test_fill_refuses_a_folder_that_holds_fills(
    fills: tuple[Path, dict], work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, _ = fills
    before = sorted(p.stat().st_mtime_ns for p in out.glob("*.mcap"))
    assert fill_main(["--model", str(work / "x.ckpt"), "--target", "30", "--out", str(out)]) == 2
    assert "holds 2 fill logs; pass --resume" in capsys.readouterr().err
    assert sorted(p.stat().st_mtime_ns for p in out.glob("*.mcap")) == before


def _sigint_ignored() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.slow
def test_ctrl_c_closes_the_fill_as_interrupted_and_stops_the_batch(work: Path) -> None:
    """Even in a process started with SIGINT ignored (a test suite run as a background job of a
    shell without job control passes that on; Python then installs no KeyboardInterrupt handler
    of its own), the batch's own handler turns Ctrl-C into a fill closed as interrupted."""
    ckpt = sim_tactile_checkpoint(work)
    out = work / "interrupted"
    with subprocess.Popen(
        [
            str(BIN / "vt-fill"), "--model", str(ckpt), "--target", "140", "--flow-ml-s", "2",
            "--runs", "3", "--out", str(out), "--threads", "1", "--realtime",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_sigint_ignored,
    ) as proc:  # fmt: skip
        try:
            partial = out / ".fill_0000.mcap.partial"
            deadline = time.monotonic() + 60
            # the trial is under way once its log has data in it (not only created)
            while time.monotonic() < deadline and proc.poll() is None:
                if partial.exists() and partial.stat().st_size > 0:
                    break
                time.sleep(0.1)
            assert partial.exists(), proc.communicate()
            time.sleep(1.0)
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=90)
        finally:
            if proc.poll() is None:  # never leave it running into the next test
                proc.kill()
                proc.communicate()
    assert proc.returncode == 130, err
    assert "interrupted" in err and err.count("\n") == 1, err
    assert "--resume continues the batch" in err, err
    log = open_log(out / "fill_0000.mcap")
    assert log.status == "interrupted"
    assert not (out / "fill_0001.mcap").exists()
    assert json.loads((out / "batch.json").read_text())["target_ml"] == 140.0


def test_replaying_a_fill_log_reproduces_the_live_estimates_and_stop(work: Path) -> None:
    ckpt = sim_tactile_checkpoint(work)
    out = work / "live"
    argv = [
        "--model", str(ckpt), "--target", "50", "--flow-ml-s", "15", "--hold-s", "0.3",
        "--out", str(out), "--threads", "1", "--filter", "--seed", "9",
        "--json", str(work / "live.json"),
    ]  # fmt: skip
    assert fill_main(argv) in FILLED
    live_stop = json.loads((work / "live.json").read_text())["runs_detail"][0]["fill_stop"]
    live_log = out / "fill_0000.mcap"
    replayed = work / "replayed.mcap"
    summary = work / "replayed.json"
    argv = [str(live_log), "--model", str(ckpt), "--filter", "--out", str(replayed)]
    assert replay_main([*argv, "--json", str(summary), "--threads", "1"]) == 0

    def series(path: Path) -> dict[int, tuple[float, float]]:
        return {
            m.message.input_time_ns: (m.message.volume_ml, m.message.filtered_volume_ml)
            for m in open_log(path).messages([T.ESTIMATE])
        }

    live, again = series(live_log), series(replayed)
    assert live
    # live steps are all fill steps: every one has an estimate, and the filter's output from
    # FilterConfig.start_after_s (1 s) after the fill's first frame on
    first = min(live)
    assert all(np.isfinite(v[0]) for v in live.values())
    assert all(np.isfinite(v[1]) == (t - first >= 1_000_000_000) for t, v in live.items())
    times = sorted(live)
    # the replay runs the network on batches of steps, the live fill one step at a time: the
    # same inputs, float32 sums in another order (NaN, the filter not started, matches NaN)
    np.testing.assert_allclose(
        np.asarray([again[t] for t in times]),
        np.asarray([live[t] for t in times]),
        rtol=1e-5,
        atol=1e-4,
    )
    stop = next(
        m.log_time_ns
        for m in open_log(live_log).messages([T.PUMP_STATE])
        if m.message.source == "pump_controller"
    )
    s = json.loads(summary.read_text())
    first_tactile = next(open_log(live_log).messages([T.TACTILE])).log_time_ns
    # the replay runs the same guard: where it stopped the live fill, it stops the replay at
    # the same step (the tiny model may underestimate until the guard trips)
    assert (s["guard_stop"] is not None) == (live_stop == "safety")
    if s["guard_stop"] is not None:
        assert s["guard_stop_time_s"] == pytest.approx((stop - first_tactile) / 1e9)
        return
    assert s["stop_time_s"] == pytest.approx((stop - first_tactile) / 1e9)
    assert s["stop_estimate_ml"] == pytest.approx(live[max(live)][1])  # filtered, at the stop


def test_the_interval_stop_rule_stops_once_the_lower_end_reaches_the_target(
    work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = with_interval(sim_tactile_checkpoint(work), work / "interval.ckpt", 6.0)
    base = [
        "--model", str(ckpt), "--target", "30", "--flow-ml-s", "10", "--hold-s", "0.3",
        "--threads", "1", "--seed", "4",
    ]  # fmt: skip
    runs = {}
    for rule in ("estimate", "interval"):
        summary = work / f"rule_{rule}.json"
        argv = [*base, "--out", str(work / f"rule_{rule}"), "--json", str(summary)]
        assert fill_main([*argv, "--stop-rule", rule]) == 0
        s = json.loads(summary.read_text())
        assert s["stop_rule"] == rule and s["interval_ml"] == 6.0 and s["interval_level"] == 0.9
        (runs[rule],) = s["runs_detail"]
    assert "interval: +/- 6.0 ml" in capsys.readouterr().out
    est, itv = runs["estimate"], runs["interval"]
    for run in (est, itv):
        assert run["fill_stop"] == "controller"
        assert run["stop_low_ml"] == pytest.approx(run["stop_estimate_ml"] - 6.0)
        assert run["stop_high_ml"] == pytest.approx(run["stop_estimate_ml"] + 6.0)
        assert isinstance(run["truth_in_interval_at_stop"], bool)
    assert est["stop_estimate_ml"] >= 30.0
    assert itv["stop_low_ml"] >= 30.0  # the lower end reached the target
    # the same world: never an earlier stop (the same one when the estimate jumps past both
    # thresholds in one step, as this small model's can)
    assert itv["final_ml"] >= est["final_ml"]
    assert itv["stop_estimate_ml"] >= 36.0

    # A replay of the interval-rule fill, with the same rule, stops at the same frame.
    replayed = work / "rule_replayed.json"
    argv = [itv["log"], "--model", str(ckpt), "--stop-rule", "interval", "--json", str(replayed)]
    assert replay_main([*argv, "--threads", "1"]) == 0
    again = json.loads(replayed.read_text())
    assert again["stop_estimate_ml"] == pytest.approx(itv["stop_estimate_ml"])
    assert again["stop_ground_truth_ml"] == pytest.approx(itv["stop_ground_truth_ml"])


def test_the_interval_stop_rule_needs_an_interval(
    work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [
        "--model", str(sim_tactile_checkpoint(work)), "--target", "30", "--stop-rule",
        "interval", "--out", str(work / "no_interval"),
    ]  # fmt: skip
    assert fill_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs a checkpoint with an interval" in err, err
    assert not list((work / "no_interval").glob("*.mcap"))
