"""vt-record on the simulated rig: batches, determinism, resume, refusal to overwrite, options."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import pytest

from recorder.batch import LOCK_NAME, trial_seed
from recorder.cli import record_main
from recorder.writer import partial_path
from schemas import topics as T
from schemas.log import TrialLog, open_log
from schemas.messages import TrialEvent

BIN = Path(sys.executable).parent
QUICK = ["--hold", "1", "-q"]


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _payloads(log: TrialLog) -> list[tuple[str, int, int, int, bytes]]:
    return [(m.topic, m.log_time_ns, m.publish_time_ns, m.sequence, m.data) for m in log.raw]


def _phases(log: TrialLog) -> list[str]:
    return [m.message.phase for m in log.messages([T.EVENTS]) if m.message.kind == TrialEvent.PHASE]


@pytest.fixture(scope="module")
def batch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``vt-record --rig sim --trials 3 --out DIR --seed 1`` through the console script."""
    out = tmp_path_factory.mktemp("batch") / "raw"
    res = subprocess.run(
        [
            str(BIN / "vt-record"),
            "--rig",
            "sim",
            "--trials",
            "3",
            "--out",
            str(out),
            "--seed",
            "1",
            "--hold",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    # The progress display: trial n of N, rates per stream, drops, elapsed and remaining time.
    assert "trial 3/3" in res.stderr and "camera 30.0 Hz" in res.stderr
    assert "tactile 10.0 Hz" in res.stderr and "0 dropped" in res.stderr
    assert "elapsed" in res.stderr and "remaining" in res.stderr
    return out


def test_three_trials_pass_vt_check_and_rerun_mcap_check(batch: Path) -> None:
    logs = sorted(batch.glob("*.mcap"))
    assert [p.name for p in logs] == ["trial_0000.mcap", "trial_0001.mcap", "trial_0002.mcap"]
    check = subprocess.run(
        [str(BIN / "vt-check"), *map(str, logs)], capture_output=True, text=True, timeout=60
    )
    assert check.returncode == 0, check.stdout + check.stderr
    for path in logs:
        res = subprocess.run(
            [str(BIN / "rerun"), "mcap", "check", str(path)],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert res.returncode == 0, res.stdout + res.stderr
    left = [p.name for p in batch.glob(".*") if p.name != LOCK_NAME]  # the batch's lock file stays
    assert not left, "no partial or reserve files left"


def test_trials_follow_the_protocol_and_describe_themselves(batch: Path) -> None:
    volumes = []
    for i, path in enumerate(sorted(batch.glob("*.mcap"))):
        log = open_log(path)
        meta = log.metadata
        assert (
            meta.trial_id == f"sim-static-s1-{i:04d}"
            and meta.rig == "sim"
            and meta.scenario == "static"
        )
        assert meta.batch_index == i and meta.seed == trial_seed(1, i)
        assert meta.seeds and meta.container and meta.started_at
        assert "grip_force_perturbation_n" in meta.rig_config["trial"]
        assert _phases(log) == ["approach", "close", "lift", "hold", "release", "done"]
        commands = [m.message for m in log.messages([T.GRIPPER_COMMAND])]
        assert commands and all(c.source == "protocol" for c in commands)
        assert log.outcome is not None and log.outcome.status == "complete"
        assert log.outcome.counts == log.counts() and not log.outcome.drops
        # Log times are the simulated clock: batch index i starts i hours after the epoch.
        assert meta.start_time_ns == 1_767_225_600_000_000_000 + i * 3600 * 10**9
        assert meta.premeasured_volume_ml is not None
        volumes.append(meta.premeasured_volume_ml)
    assert len(set(volumes)) == 3, "each trial draws its own volume"


@pytest.mark.slow
def test_same_seed_gives_identical_payloads(batch: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    assert record_main(["--trials", "3", "--out", str(again), "--seed", "1", *QUICK]) == 0
    for name in ("trial_0000.mcap", "trial_0001.mcap", "trial_0002.mcap"):
        assert _payloads(open_log(batch / name)) == _payloads(open_log(again / name)), name
    other = tmp_path / "other"
    assert record_main(["--trials", "1", "--out", str(other), "--seed", "2", *QUICK]) == 0
    assert _payloads(open_log(other / "trial_0000.mcap")) != _payloads(
        open_log(batch / "trial_0000.mcap")
    )


def test_resume_continues_without_touching_recorded_trials(
    batch: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "raw"
    assert record_main(["--trials", "2", "--out", str(out), "--seed", "1", *QUICK]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1] == f"vt-record: wrote 2 trial logs in {out} (2 complete)"
    before = {p.name: (_sha(p), p.stat().st_mtime_ns) for p in out.glob("*.mcap")}
    # Settings come from batch.json; --trials extends the batch.
    assert record_main(["--trials", "3", "--out", str(out), "--resume", "-q"]) == 0
    assert capsys.readouterr().out == (
        f"vt-record: wrote 1 trial log in {out} (1 complete); the batch holds 3\n"
    )
    for name, (digest, mtime) in before.items():
        assert (_sha(out / name), (out / name).stat().st_mtime_ns) == (digest, mtime)
    # Trial 2 is the trial 2 of a batch recorded in one go: seeds depend on the index only.
    assert _payloads(open_log(out / "trial_0002.mcap")) == _payloads(
        open_log(batch / "trial_0002.mcap")
    )
    # Nothing left to do is not an error.
    assert record_main(["--trials", "3", "--out", str(out), "--resume", "-q"]) == 0


def test_refuses_to_overwrite_a_batch(
    batch: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = {p.name: _sha(p) for p in batch.glob("*")}
    assert record_main(["--trials", "3", "--out", str(batch), "--seed", "1", *QUICK]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "refusing to overwrite" in err
    assert "--resume" in err and "another --out" in err
    # Resuming with settings that contradict the batch is refused too.
    assert record_main(["--trials", "4", "--out", str(batch), "--seed", "9", "--resume", "-q"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--seed 9 contradicts" in err
    assert {p.name: _sha(p) for p in batch.glob("*")} == before


def test_a_trial_cut_short_blocks_resume_until_recovered(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "raw"
    assert record_main(["--trials", "1", "--out", str(out), "--seed", "3", *QUICK]) == 0
    partial = partial_path(out / "trial_0001.mcap")
    partial.write_bytes((out / "trial_0000.mcap").read_bytes()[:5000])
    assert record_main(["--trials", "2", "--out", str(out), "--resume", "-q"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "vt-recover" in err and partial.name in err
    assert partial.read_bytes() == (out / "trial_0000.mcap").read_bytes()[:5000]


def test_fixed_volume(tmp_path: Path) -> None:
    out = tmp_path / "raw"
    assert record_main(["--trials", "2", "--out", str(out), "--volume", "42", *QUICK]) == 0
    for path in out.glob("*.mcap"):
        meta = open_log(path).metadata
        assert meta.premeasured_volume_ml == 42.0 and meta.scenario == "static"


def test_open_loop_fill_to_a_volume(tmp_path: Path) -> None:
    out = tmp_path / "raw"
    argv = ["--out", str(out), "--fill-to", "30", "--flow", "10", "--hold", "0.5", "-q"]
    assert record_main(argv) == 0
    log = open_log(out / "trial_0000.mcap")
    assert log.metadata.scenario == "fill" and log.metadata.target_volume_ml == 30.0
    assert log.metadata.premeasured_volume_ml == 0.0
    assert _phases(log) == ["approach", "close", "lift", "fill", "hold", "release", "done"]
    states = [(m.log_time_ns, m.message) for m in log.messages([T.PUMP_STATE])]
    on = [t for t, s in states if s.on]
    off = [t for t, s in states if not s.on and t > on[0]]
    assert len(on) == 1 and off and all(s.source == "protocol" for _, s in states)
    # Open loop: the commanded flow runs exactly as long as the volume needs (one physics step).
    commanded_ml = 10.0 * (off[0] - on[0]) / 1e9
    assert commanded_ml == pytest.approx(30.0, abs=10.0 / 600)
    final = log.outcome.final_measured_volume_ml  # type: ignore[union-attr]
    assert final == pytest.approx(30.0, rel=0.15), "the pump delivers roughly what it is told"


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--rig", "hardware"], "needs --config"),
        (["--fill-to", "400"], "--fill-to-ml 400 must lie"),
        (["--volume", "-1"], "--volume-ml must lie"),
        (["--trials", "0"], "--trials must be at least 1"),
        (["--flush-interval", "0"], "--flush-interval-s must lie"),
        (["--flow", "5"], "--flow-ml-s applies to fill trials only (add --fill-to-ml ML)"),
        (["--trials", "two"], "invalid int value"),
        (["--config", "/nonexistent/rig.toml"], "no such rig config"),
    ],
)
def test_bad_options_are_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], match: str
) -> None:
    try:
        rc = record_main(["--out", str(tmp_path / "raw"), "-q", *argv])
    except SystemExit as exc:  # argparse's own usage errors exit from inside parse_args
        rc = int(exc.code or 0)
    assert rc == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and match in err and "Traceback" not in err
    assert not (tmp_path / "raw" / "trial_0000.mcap").exists()


def test_live_view_to_a_file_and_a_broken_one_never_stop_the_recording(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rrd = tmp_path / "live.rrd"
    out = tmp_path / "raw"
    assert record_main(["--out", str(out), "--rerun", str(rrd), *QUICK]) == 0
    assert rrd.stat().st_size > 10_000
    assert open_log(out / "trial_0000.mcap").status == "complete"
    bad = tmp_path / "no" / "such" / "folder" / "live.rrd"
    out2 = tmp_path / "raw2"
    assert record_main(["--out", str(out2), "--rerun", str(bad), *QUICK]) == 0
    assert "live view" in capsys.readouterr().err
    assert open_log(out2 / "trial_0000.mcap").status == "complete"


def test_a_sim_rig_config_sets_the_simulator(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = _sim_config(tmp_path, '[sim]\nname = "bench-sim"\n')
    out = tmp_path / "raw"
    assert record_main(["--config", str(config), "--out", str(out), *QUICK]) == 0
    meta = open_log(out / "trial_0000.mcap").metadata
    assert meta.rig == "sim" and "bench-sim" in meta.rig_name
    config = _sim_config(tmp_path, "[sim]\nphysics_rate_hz = -5\n")
    argv = ["--config", str(config), "--out", str(tmp_path / "raw3"), "-q"]
    _refused_in_one_line(argv, "physics_rate_hz", capsys)


def _sim_config(folder: Path, tables: str = "") -> Path:
    """A rig config of kind "sim" in ``folder`` with further TOML ``tables``."""
    config = folder / "sim.toml"
    config.write_text(f'[rig]\nkind = "sim"\n\n{tables}', encoding="utf-8")
    return config


def _refused_in_one_line(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert record_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err


def test_a_rig_refused_at_start_leaves_no_batch_folder_created_before_the_rig_opened(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The batch folder was once created before the rig was opened: a rig that could not start
    # left an empty batch behind, which the next run refused to overwrite.
    out = tmp_path / "raw"
    # A config for one kind of rig with --rig naming the other is refused.
    argv = ["--rig", "hardware", "--config", str(_sim_config(tmp_path)), "--out", str(out)]
    _refused_in_one_line(argv, "describes a sim rig", capsys)
    assert not out.exists(), "a refused start leaves no folder"


def test_no_camera_records_the_same_fill_without_frames(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--fill-to", "30", "--flow", "10", "--hold", "0.5", "--seed", "4", "-q"]
    assert record_main(["--out", str(tmp_path / "cam"), *argv]) == 0
    assert record_main(["--out", str(tmp_path / "free"), "--no-camera", *argv]) == 0
    cam = open_log(tmp_path / "cam" / "trial_0000.mcap")
    free = open_log(tmp_path / "free" / "trial_0000.mcap")
    assert cam.counts()[T.CAMERA] > 100 and free.counts().get(T.CAMERA, 0) == 0
    for topic in (T.TACTILE, T.GROUND_TRUTH, T.GRIPPER_STATE, T.PUMP_STATE):
        a = [(m.log_time_ns, m.data) for m in cam.raw if m.topic == topic]
        b = [(m.log_time_ns, m.data) for m in free.raw if m.topic == topic]
        assert a and a == b, topic
    assert _phases(free) == _phases(cam)
    assert free.metadata.rig_config["camera"]["enabled"] is False
    assert free.metadata.rig_config["trial"]["camera_enabled"] is False
    assert cam.metadata.rig_config["camera"]["enabled"] is True
    assert free.metadata.trial_id.endswith("-nocam-0000")
    assert free.outcome is not None and free.outcome.status == "complete"
    # The batch remembers it: --resume goes on without a camera, and refuses to add one.
    assert record_main(["--out", str(tmp_path / "free"), "--trials", "2", "--resume", "-q"]) == 0
    assert open_log(tmp_path / "free" / "trial_0001.mcap").counts().get(T.CAMERA, 0) == 0
    argv = ["--out", str(tmp_path / "cam"), "--trials", "2", "--resume", "--no-camera", "-q"]
    assert record_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--no-camera contradicts" in err
    paper_rig = Path(__file__).resolve().parents[2] / "configs" / "paper_rig.toml"
    hw = ["--rig", "hardware", "--config", str(paper_rig), "--no-camera"]
    assert record_main(["--out", str(tmp_path / "hw"), *hw, "-q"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--no-camera applies to the simulated rig only" in err
