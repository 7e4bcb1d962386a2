"""vt-fill's batches: vt-record's batch machinery (batch.json, ids, --resume) for closed-loop fills."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from recorder.batch import trial_seed
from replay.cli import fill_main
from schemas.log import open_log
from tests.support.replay import FILLED, sim_tactile_checkpoint


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fill_batch")


def _argv(ckpt: Path, out: Path, *extra: str) -> list[str]:
    return [
        "--model", str(ckpt), "--out", str(out), "--flow-ml-s", "15", "--hold-s", "0",
        "--threads", "1", *extra,
    ]  # fmt: skip


@pytest.mark.slow
def test_fill_ids_name_the_batch_so_two_batches_never_collide(work: Path) -> None:
    ckpt = sim_tactile_checkpoint(work)
    a, b = work / "a", work / "b"
    assert fill_main(_argv(ckpt, a, "--target", "20", "--seed", "3")) in FILLED
    assert fill_main(_argv(ckpt, b, "--target", "30", "--seed", "3")) in FILLED
    meta_a, meta_b = (
        open_log(a / "fill_0000.mcap").metadata,
        open_log(b / "fill_0000.mcap").metadata,
    )
    settings = json.loads((a / "batch.json").read_text())
    assert meta_a.trial_id == f"{settings['batch_id']}-0000"
    assert settings["batch_id"].startswith("sim-closedloop-s3-")
    assert meta_a.trial_id != meta_b.trial_id  # same seed, another target: another batch
    assert meta_a.seed == trial_seed(3, 0) == meta_b.seed  # the same world
    assert settings["target_ml"] == 20.0 and settings["seed"] == 3
    assert settings["model_id"].startswith("tactile-reg-") and settings["kind"] == "closedloop"
    assert settings["flow_ml_s"] == 15.0 and settings["camera"] is False


def test_resume_continues_the_batch_and_refuses_other_settings(
    work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = sim_tactile_checkpoint(work)
    out = work / "resumed"
    assert fill_main(_argv(ckpt, out, "--target", "20", "--seed", "5")) in FILLED
    first = (out / "fill_0000.mcap").stat().st_mtime_ns
    capsys.readouterr()
    # without --resume the folder is refused; with other settings too
    assert fill_main(_argv(ckpt, out, "--target", "20", "--seed", "5")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pass --resume" in err, err
    assert fill_main(_argv(ckpt, out, "--target", "25", "--resume")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--target-ml 25.0 contradicts the batch" in err, err
    assert fill_main(_argv(ckpt, out, "--filter", "--resume")) == 2
    assert "--filter contradicts" in capsys.readouterr().err
    # options left out take the batch's values
    argv = ["--model", str(ckpt), "--out", str(out), "--runs", "2", "--resume", "--threads", "1"]
    assert fill_main([*argv, "--json", str(work / "resumed.json")]) in FILLED
    # the fill's line counts what this run does (the one pending fill) and gives the ETA
    shown = capsys.readouterr().out
    assert "[1/1] " in shown and "; ETA 0s" in shown, shown
    summary = json.loads((work / "resumed.json").read_text())
    assert summary["skipped"] == 1 and len(summary["runs_detail"]) == 1
    assert (out / "fill_0000.mcap").stat().st_mtime_ns == first
    second = open_log(out / "fill_0001.mcap").metadata
    assert second.trial_id == f"{summary['batch_id']}-0001" and second.seed == trial_seed(5, 1)
    assert second.target_volume_ml == 20.0
    capsys.readouterr()
    assert fill_main([*argv]) in FILLED
    assert "nothing to do" in capsys.readouterr().err


def test_resume_stops_at_a_fill_cut_short(work: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ckpt = sim_tactile_checkpoint(work)
    out = work / "cut"
    assert fill_main(_argv(ckpt, out, "--target", "20")) in FILLED
    (out / ".fill_0001.mcap.partial").write_bytes(b"\x89MCAP0\r\n")
    assert fill_main(_argv(ckpt, out, "--runs", "2", "--resume")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "vt-recover" in err, err
    assert not (out / "fill_0001.mcap").exists()


def test_a_vt_record_batch_is_not_resumed_as_fills(
    work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = sim_tactile_checkpoint(work)
    out = ckpt.parent / "raw"  # the vt-record batch the checkpoint was trained on
    assert fill_main(_argv(ckpt, out, "--target", "20", "--resume")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "batch settings" in err, err
    assert not list(out.glob("fill_*"))


def test_resume_without_a_batch_needs_the_target(
    work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--model", str(work / "none.ckpt"), "--out", str(work / "empty"), "--resume"]
    assert fill_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--target-ml ML is required" in err, err
    assert not (work / "empty").exists()


def _beside_the_papers_law(
    ckpt: Path, work: Path, name: str, *law: str
) -> tuple[tuple[Path, Path], list[dict[str, Any]]]:
    """One fill to 40 ml in the same world (seed 4) with eq. 4.1 and with the pump-law options
    ``law``: the two batch folders and their summaries."""
    outs = (work / f"{name}0", work / f"{name}1")
    summaries = []
    for out, extra in zip(outs, ((), law), strict=True):
        summary = work / f"{out.name}.json"
        argv = _argv(ckpt, out, "--target", "40", "--seed", "4", "--json", str(summary), *extra)
        assert fill_main(argv) in FILLED
        summaries.append(json.loads(summary.read_text()))
    return outs, summaries


def test_the_stop_lead_is_a_batch_setting_and_stops_the_same_world_earlier(
    work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = sim_tactile_checkpoint(work)
    (_, lead), summaries = _beside_the_papers_law(ckpt, work, "lead", "--stop-lead-s", "1")
    assert "plus 1 s of flow reaches the target" in capsys.readouterr().out
    runs = [s["runs_detail"][0] for s in summaries]
    # the same world at 15 ml/s: a 1 s lead stops at an estimate about 15 ml lower
    assert runs[1]["stop_estimate_ml"] < runs[0]["stop_estimate_ml"] - 8.0
    assert json.loads((lead / "batch.json").read_text())["stop_lead_s"] == 1.0
    # a resumed batch refuses another lead; a lead outside 0-5 s is one line, exit 2
    assert fill_main(_argv(ckpt, lead, "--stop-lead-s", "0.5", "--resume")) == 2
    assert "--stop-lead-s" in capsys.readouterr().err
    assert fill_main(_argv(ckpt, work / "bad", "--target", "30", "--stop-lead-s", "9")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "stop-lead-s" in err[0]


def test_the_stop_confirmation_is_a_batch_setting_and_stops_the_same_world_later(
    work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = sim_tactile_checkpoint(work)
    (paper, confirmed), summaries = _beside_the_papers_law(
        ckpt, work, "confirm", "--stop-confirm", "3"
    )
    assert "reaches the target on 3 consecutive steps" in capsys.readouterr().out
    runs = [s["runs_detail"][0] for s in summaries]
    # the same world at 15 ml/s (1.5 ml a tactile step): two more steps before the stop, or
    # none before the pump's bound (the tiny model's estimates hover at the target)
    assert runs[0]["fill_stop"] == "controller"
    assert runs[1]["final_ml"] > runs[0]["final_ml"] + 2.0
    assert [s["stop_confirm"] for s in summaries] == [1, 3]
    settings = [json.loads((d / "batch.json").read_text()) for d in (paper, confirmed)]
    assert settings[1]["stop_confirm"] == 3 and settings[0]["stop_confirm"] == 1
    assert settings[0]["batch_id"] != settings[1]["batch_id"]
    assert fill_main(_argv(ckpt, confirmed, "--stop-confirm", "2", "--resume")) == 2
    assert "--stop-confirm 2 contradicts" in capsys.readouterr().err
    assert fill_main(_argv(ckpt, work / "bad", "--target", "30", "--stop-confirm", "0")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "stop-confirm" in err[0]


def test_every_batch_setting_names_the_option_vt_fill_shows() -> None:
    """A resumed batch's contradiction names the option as ``vt-fill --help`` spells it."""
    from dataclasses import fields

    from replay.fill_batch import _FLAGS, FillSettings
    from replay.fill_cli import FillConfig
    from schemas.cli import RENAMED, shown_option_of

    own = {f.name for f in fields(FillConfig)}
    keys = {f.name for f in fields(FillSettings)} - {"kind", "batch_id"}
    assert set(_FLAGS) == keys
    for key, flag in _FLAGS.items():
        shown = RENAMED.get(flag, flag)
        if key == "model_id":
            assert shown == shown_option_of(FillConfig, "model")
        elif key == "camera":
            assert shown == "--camera/--no-camera"
        else:
            assert key in own and shown == shown_option_of(FillConfig, key), key
