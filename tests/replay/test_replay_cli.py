"""vt-replay end to end: the .rrd and its entities, repeatability, the estimate log, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from recorder.writer import TrialWriter
from replay.cli import replay_main
from replay.filters import FilterConfig
from replay.pipeline import HELD_PHASES
from replay.player import play
from schemas import topics as T
from schemas.log import open_log
from schemas.metadata import TrialOutcome
from tests.support.replay import (
    rewrite_checkpoint,
    rrd_entities,
    run_cli,
    tiny_checkpoint,
    with_interval,
)


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("replay")


@pytest.fixture(scope="module")
def ckpt(work: Path) -> Path:
    return tiny_checkpoint(work)


def _without(src: Path, dst: Path, topic: str) -> Path:
    """A copy of a log with every message on ``topic`` left out."""
    log = open_log(src)
    with_topics = [t for t in log.channels if t != topic]
    writer = TrialWriter(dst, log.metadata, topics=with_topics, fsync=False)
    for raw in log.raw:
        if raw.topic != topic:
            writer.write(raw.topic, log.decode(raw), log_time_ns=raw.log_time_ns)
    writer.close(TrialOutcome(status="complete"))
    return dst


def _estimates(path: Path) -> list[tuple[int, float, float, tuple[float, ...]]]:
    log = open_log(path)
    return [
        (
            m.log_time_ns,
            m.message.volume_ml,
            m.message.filtered_volume_ml,
            tuple(m.message.class_probabilities),
        )
        for m in log.messages([T.ESTIMATE])
    ]


@pytest.fixture(scope="module")
def replayed(fill_log: Path, ckpt: Path, work: Path) -> dict[str, Path]:
    """One vt-replay run through the console script with every output."""
    out = {"rrd": work / "replay.rrd", "json": work / "summary.json", "est": work / "est.mcap"}
    res = run_cli(
        "vt-replay", fill_log, "--model", ckpt, "--rerun", out["rrd"], "--json", out["json"],
        "--out", out["est"], "--plots", work / "plots", "--filter", "--strict-view",
        "--threads", "1",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "MAE over the stable part" in res.stdout
    return out


@pytest.mark.slow
def test_replay_writes_a_verified_rrd_with_every_view(
    replayed: dict[str, Path], fill_log: Path
) -> None:
    rrd = replayed["rrd"]
    verify = run_cli("rerun", "rrd", "verify", rrd)
    assert verify.returncode == 0, verify.stderr
    rows = rrd_entities(rrd)
    counts = open_log(fill_log).counts()
    n_tactile = counts[T.TACTILE]
    assert rows["/camera/image"]["EncodedImage:blob"] == counts[T.CAMERA]
    for entity in ("/tactile/bx", "/tactile/bz"):
        assert rows[entity]["Scalars:scalars"] == n_tactile, entity
    steps = [step for _, step in play(open_log(fill_log)) if step]
    held = [s for s in steps if s.phase in HELD_PHASES]
    assert 0 < len(held) < n_tactile
    # the estimator runs once the cup is held, as in the paper
    assert rows["/volume/estimate"]["Scalars:scalars"] == len(held)
    # the filter starts FilterConfig.start_after_s after the fill began
    start = held[0].time_ns + round(FilterConfig().start_after_s * 1e9)
    assert rows["/volume/filtered"]["Scalars:scalars"] == sum(s.time_ns >= start for s in held)
    # the tiny checkpoint has no interval: its series stay empty
    assert "Scalars:scalars" not in rows.get("/volume/interval_low", {})
    assert rows["/volume/ground_truth"]["Scalars:scalars"] == counts[T.GROUND_TRUTH]
    assert rows["/tactile/bx"]["SeriesLines:names"] == 1
    for entity in ("/commands/pump", "/commands/grip_force", "/volume/target"):
        assert rows[entity]["Scalars:scalars"] > 0, entity
    # each on/off state once, and the last held once more at the trial's end (a step series
    # draws its last change only with a sample after it)
    assert rows["/commands/pump_logged"]["Scalars:scalars"] == counts[T.PUMP_STATE] + 1
    assert rows["/events"]["TextLog:text"] == counts[T.EVENTS]
    assert rows["/volume/events"]["Scalars:scalars"] == counts[T.EVENTS]
    assert "ViewportBlueprint" in run_cli("rerun", "rrd", "print", rrd).stdout
    s = json.loads(replayed["json"].read_text())
    assert s["steps"] == n_tactile
    assert s["latency_ms"]["p50"] > 0
    assert s["filter"] is True
    assert s["target_ml"] == 40.0  # from the log's metadata
    assert s["stop_time_s"] is None or s["stop_estimate_ml"] >= 40.0
    assert Path(s["plot"]).stat().st_size > 10_000


@pytest.mark.slow
def test_replaying_twice_gives_identical_estimates(
    replayed: dict[str, Path], fill_log: Path, ckpt: Path, work: Path
) -> None:
    again = work / "again.mcap"
    argv = [str(fill_log), "--model", str(ckpt), "--out", str(again), "--filter", "--threads", "1"]
    assert replay_main(argv) == 0
    first, second = _estimates(replayed["est"]), _estimates(again)
    held = sum(1 for _, step in play(open_log(fill_log)) if step and step.phase in HELD_PHASES)
    assert len(first) == held  # estimates of the held steps only
    # NaN (no filtered value before the filter starts) must match NaN too
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(np.asarray(a[:3]), np.asarray(b[:3]))
        assert a[3] == b[3]
    assert all(np.isfinite(v) for _, v, _, _ in first)
    assert all(len(p) == 15 for *_, p in first)


@pytest.mark.slow
def test_estimate_log_opens_in_rerun(replayed: dict[str, Path], work: Path) -> None:
    res = run_cli("rerun", "mcap", "convert", replayed["est"], "-o", work / "est.rrd")
    assert res.returncode == 0, res.stderr
    assert "/estimate/volume" in run_cli("rerun", "rrd", "print", work / "est.rrd").stdout


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str], match: str) -> None:
    assert replay_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert err.startswith("vt-replay: error: ")
    assert match in err, err


def test_missing_checkpoint(fill_log: Path, work: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _fails([str(fill_log), "--model", str(work / "nope.ckpt")], capsys, "no such checkpoint")


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"\x80\x04\x95 pickled", "refusing to unpickle"),
        (b"PK\x03\x04 zip", "torch.save"),
        (b"not a checkpoint at all, just text", "not a checkpoint"),
    ],
)
def test_foreign_checkpoint(
    fill_log: Path, work: Path, content: bytes, match: str, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = work / "foreign.ckpt"
    bad.write_bytes(content)
    _fails([str(fill_log), "--model", str(bad)], capsys, match)


def test_a_log_given_as_checkpoint(fill_log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _fails([str(fill_log), "--model", str(fill_log)], capsys, "checkpoint")


def test_checkpoint_of_another_format_version(
    fill_log: Path, ckpt: Path, work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = rewrite_checkpoint(ckpt, work / "v99.ckpt", format_version="99")
    _fails([str(fill_log), "--model", str(bad)], capsys, "format version 99")


def test_checkpoint_whose_input_size_does_not_match(
    fill_log: Path, ckpt: Path, work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = rewrite_checkpoint(ckpt, work / "size.ckpt", info={"input_size": 224})
    _fails([str(fill_log), "--model", str(bad)], capsys, "input size 224 px")


@pytest.mark.parametrize(
    ("info", "match"),
    [
        ({"image_fit": "stretch"}, "image fit 'stretch'"),
        ({"tactile_mean": [0.0] * 9}, "tactile statistics have 9/27 values"),
        ({"stored_size": [8, 8], "image_window_px": None}, "smaller than the input size"),
    ],
)
def test_inconsistent_checkpoints(
    fill_log: Path,
    ckpt: Path,
    work: Path,
    info: dict,
    match: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    bad = rewrite_checkpoint(ckpt, work / "odd.ckpt", info=info)
    _fails([str(fill_log), "--model", str(bad)], capsys, match)


@pytest.mark.parametrize("topic", [T.TACTILE, T.CAMERA])
def test_log_without_a_needed_topic(
    fill_log: Path, ckpt: Path, work: Path, topic: str, capsys: pytest.CaptureFixture[str]
) -> None:
    log = _without(fill_log, work / f"no{topic.replace('/', '_')}.mcap", topic)
    _fails([str(log), "--model", str(ckpt)], capsys, f"no messages on {topic}")


def test_not_a_log(ckpt: Path, work: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = work / "text.mcap"
    bad.write_text("hello")
    _fails([str(bad), "--model", str(ckpt)], capsys, "not an MCAP file")


def test_outputs_are_never_overwritten(
    fill_log: Path, ckpt: Path, work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    taken = work / "taken.rrd"
    taken.write_bytes(b"precious")
    _fails([str(fill_log), "--model", str(ckpt), "--rerun", str(taken)], capsys, "refusing")
    assert taken.read_bytes() == b"precious"


def test_usage_errors_are_one_line(fill_log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        replay_main([str(fill_log)])
    assert exc.value.code == 2
    assert capsys.readouterr().err.count("\n") == 1


@pytest.mark.slow
def test_the_interval_is_shown_and_summarised(fill_log: Path, ckpt: Path, work: Path) -> None:
    ckpt12 = with_interval(ckpt, work / "interval.ckpt", 12.0)
    rrd, summary = work / "interval.rrd", work / "interval.json"
    res = run_cli(
        "vt-replay", fill_log, "--model", ckpt12, "--rerun", rrd, "--json", summary,
        "--target", "20", "--strict-view", "--threads", "1",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "interval: +/- 12.0 ml at level 0.9" in res.stdout
    rows = rrd_entities(rrd)
    n_est = rows["/volume/estimate"]["Scalars:scalars"]
    assert rows["/volume/interval_low"]["Scalars:scalars"] == n_est
    assert rows["/volume/interval_high"]["Scalars:scalars"] == n_est
    s = json.loads(summary.read_text())
    assert s["interval_ml"] == 12.0 and s["interval_level"] == 0.9
    assert 0.0 <= s["interval_coverage"] <= 1.0
    if s["stop_estimate_ml"] is not None:
        assert s["stop_low_ml"] == pytest.approx(max(s["stop_estimate_ml"] - 12.0, 0.0))
        assert s["stop_high_ml"] == pytest.approx(min(s["stop_estimate_ml"] + 12.0, 150.0))
        assert s["estimate_error_at_stop_ml"] == pytest.approx(
            abs(s["stop_estimate_ml"] - s["stop_ground_truth_ml"])
        )


def test_the_interval_stop_rule_needs_an_interval(
    fill_log: Path, ckpt: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [str(fill_log), "--model", str(ckpt), "--stop-rule", "interval"]
    _fails(argv, capsys, "--stop-rule interval needs a checkpoint with an interval")


def test_the_priority_is_vt_fills_and_reaches_the_estimator(
    fill_log: Path, ckpt: Path, work: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # SCHED_FIFO runs on one torch thread: two are refused before the log is replayed (or the
    # scheduling itself is, for a user without CAP_SYS_NICE), one line, exit 2
    argv = [str(fill_log), "--model", str(ckpt), "--rerun", str(work / "prio.rrd")]
    assert replay_main([*argv, "--priority", "fifo", "--threads", "2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--priority fifo" in err, err
    assert not (work / "prio.rrd").exists()
    summary = work / "prio.json"
    argv += ["--json", str(summary), "--priority", "normal", "--threads", "1", "--batch", "1"]
    assert replay_main(argv) == 0
    assert json.loads(summary.read_text())["priority"] == "normal"


def test_summaries_name_each_fill_ending_as_the_docs_do() -> None:
    """vt-fill's and the demo's summaries say "safety limit" where the protocol records
    ``volume_limit`` (docs/results.md, docs/format.md), and every ending the protocol documents
    for ``ProtocolResult.fill_stop`` has its words."""
    import re

    import recorder.protocol
    from replay.cli_common import FILL_STOP_WORDS, fill_stop_words

    source = Path(recorder.protocol.__file__).read_text(encoding="utf-8")
    documented = re.search(r'"""How the fill ended: (.*?)\(', source, re.DOTALL)
    assert documented is not None
    endings = set(re.findall(r'"(\w+)"', documented.group(1)))
    assert endings == {"open_loop", "controller", "safety", "volume_limit", "time_limit"}
    assert set(FILL_STOP_WORDS) == endings
    assert fill_stop_words("volume_limit") == "safety limit"
    assert fill_stop_words("something_new") == "something new"
