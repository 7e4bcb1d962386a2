"""vt-recover: a log cut short is rebuilt from its complete chunks, never over anything."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from recorder.cli import recover_main
from recorder.recover import default_output, recover_log
from recorder.seal import SpaceReserve, reserve_path, seal_in_place
from recorder.writer import partial_path
from schemas.errors import LogError, OutputExistsError
from schemas.log import open_log, read_log
from schemas.metadata import RECOVERY_RECORD, TrialOutcome
from schemas.validate import check_log
from tests.support.logs import write_trial_log

BIN = Path(sys.executable).parent


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def cut_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[tuple[str, int]]]:
    """A 4 s trial whose writer stopped without a summary (its partial file), 0.25 s chunks."""
    folder = tmp_path_factory.mktemp("cut")
    written = write_trial_log(folder / "trial_0003.mcap", seconds=4.0, close=False)
    partial = partial_path(folder / "trial_0003.mcap")
    assert partial.exists()
    return partial, written


def test_default_output_names() -> None:
    assert default_output(Path("raw/.trial_0003.mcap.partial")) == Path("raw/trial_0003.mcap")
    assert default_output(Path("raw/trial_0003.mcap")) == Path("raw/trial_0003.recovered.mcap")
    assert default_output(Path("x/odd")) == Path("x/odd.recovered.mcap")


def test_partial_log_is_rebuilt_whole_and_marked_recovered(
    cut_log: tuple[Path, list[tuple[str, int]]], tmp_path: Path
) -> None:
    partial, written = cut_log
    before = _sha(partial)
    cut = open_log(partial, allow_truncated=True)
    assert cut.truncation is not None
    out = tmp_path / "trial_0003.mcap"
    report = recover_log(partial, out)

    assert _sha(partial) == before, "the input must not change"
    log = open_log(out)  # whole: opens without allow_truncated
    assert log.truncation is None
    assert log.status == "recovered"
    assert log.recovery is not None and log.recovery["messages_kept"] == str(len(cut.raw))
    assert RECOVERY_RECORD in log.metadata_records
    assert [(m.topic, m.log_time_ns, m.data) for m in log.raw] == [
        (m.topic, m.log_time_ns, m.data) for m in cut.raw
    ]
    assert log.metadata == cut.metadata
    assert log.outcome is not None and log.outcome.counts == cut.counts()
    # Every message kept is one that was written, and they form a prefix in log time.
    kept = sorted((m.log_time_ns, m.topic) for m in log.raw)
    assert kept == sorted((t, topic) for topic, t in written)[: len(kept)]
    assert report.messages_kept == len(cut.raw)
    assert "kept" in report.line() and str(out) in report.line()
    report_check = check_log(out)
    assert report_check.readable and not report_check.needs_recovery
    assert report_check.status == "recovered"


def test_recovered_log_passes_rerun_mcap_check(
    cut_log: tuple[Path, list[tuple[str, int]]], tmp_path: Path
) -> None:
    out = recover_log(cut_log[0], tmp_path / "r.mcap").output
    res = subprocess.run(
        [str(BIN / "rerun"), "mcap", "check", str(out)], capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 0, res.stdout + res.stderr


CUTS = settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
"""Hypothesis settings of the cut tests: 25 cuts each, sharing the function-scoped fixture."""


@CUTS
@given(fraction=st.floats(min_value=0.0, max_value=1.0))
def test_any_cut_keeps_exactly_the_complete_chunks(
    cut_log: tuple[Path, list[tuple[str, int]]], tmp_path: Path, fraction: float
) -> None:
    """Cut the partial file at any byte: the rebuilt log holds what the complete chunks held,
    which is a prefix of what was written."""
    partial, written = cut_log
    data = partial.read_bytes()
    size = max(1, int(len(data) * fraction))
    src = tmp_path / f".cut_{size}.mcap.partial"
    src.write_bytes(data[:size])
    try:
        expected = read_log(data[:size], allow_truncated=True).raw
    except LogError:
        with pytest.raises(LogError):
            recover_log(src, tmp_path / f"out_{size}.mcap")
        return
    if not expected:
        with pytest.raises(LogError, match="nothing to keep"):
            recover_log(src, tmp_path / f"out_{size}.mcap")
        return
    out = recover_log(src, tmp_path / f"out_{size}.mcap").output
    got = open_log(out).raw
    assert [(m.topic, m.log_time_ns, m.data) for m in got] == [
        (m.topic, m.log_time_ns, m.data) for m in expected
    ]
    in_write_order = [(topic, t) for topic, t in written]
    kept = {(m.topic, m.log_time_ns) for m in got}
    # No holes: everything written before the last kept message was kept.
    last = max(i for i, key in enumerate(in_write_order) if key in kept)
    assert all(key in kept for key in in_write_order[: last + 1])


def test_never_overwrites_an_existing_output(
    cut_log: tuple[Path, list[tuple[str, int]]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "taken.mcap"
    out.write_bytes(b"precious")
    with pytest.raises(OutputExistsError):
        recover_log(cut_log[0], out)
    assert recover_main([str(cut_log[0]), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "refusing to overwrite" in err
    assert out.read_bytes() == b"precious"
    assert not list(tmp_path.glob(".taken.mcap.*")), "no temporary file left behind"


def test_default_output_beside_a_partial(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    final = tmp_path / "trial_0007.mcap"
    write_trial_log(final, seconds=1.0, trial_id="trial_0007", close=False)
    assert recover_main([str(partial_path(final))]) == 0
    printed = capsys.readouterr().out
    assert "trial_0007" in printed and "kept" in printed
    assert open_log(final).status == "recovered"
    assert partial_path(final).exists(), "the input stays"
    # A second run refuses: the output now exists.
    assert recover_main([str(partial_path(final))]) == 2


def test_whole_log_needs_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "whole.mcap"
    write_trial_log(path, seconds=1.0)
    assert recover_main([str(path)]) == 0
    assert "nothing to recover" in capsys.readouterr().out
    assert not default_output(path).exists()


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"", "empty"),
        (b"not an mcap file at all", "not an MCAP"),
        (b"\x89MCAP0\r\n", "truncated"),
    ],
)
def test_unrecoverable_input_is_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: bytes, match: str
) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    assert recover_main([str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and match in err and "Traceback" not in err


def test_missing_file_via_the_console_script(tmp_path: Path) -> None:
    res = subprocess.run(
        [str(BIN / "vt-recover"), str(tmp_path / "none.mcap")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and "no such file" in res.stderr


# -- sealing in place (the recorder's answer to a full disk) -------------------------------------


@CUTS
@given(fraction=st.floats(min_value=0.02, max_value=1.0))
def test_sealing_in_place_keeps_exactly_the_complete_chunks(
    cut_log: tuple[Path, list[tuple[str, int]]], tmp_path: Path, fraction: float
) -> None:
    partial, _ = cut_log
    data = partial.read_bytes()
    size = int(len(data) * fraction)
    path = tmp_path / f"cut_{size}.mcap"
    path.write_bytes(data[:size])
    try:
        expected = read_log(data[:size], allow_truncated=True).raw
    except LogError:
        return  # cut inside the header or the trial record: nothing a trial log could hold
    report = seal_in_place(path, TrialOutcome(status="incomplete", reason="disk full"))
    log = open_log(path)  # whole now: footer, summary, outcome
    assert log.truncation is None and log.status == "incomplete"
    assert [(m.topic, m.log_time_ns, m.data) for m in log.raw] == [
        (m.topic, m.log_time_ns, m.data) for m in expected
    ]
    assert report.messages_kept == len(expected) and log.outcome is not None
    assert log.outcome.counts == log.counts()
    # The rebuilt summary indexes what is there (the mcap library's indexed reader agrees).
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(expected)
        assert sum(1 for _ in reader.iter_messages()) == len(expected)


def test_a_sealed_log_passes_rerun_mcap_check(
    cut_log: tuple[Path, list[tuple[str, int]]], tmp_path: Path
) -> None:
    path = tmp_path / "sealed.mcap"
    path.write_bytes(cut_log[0].read_bytes())
    seal_in_place(path, TrialOutcome(status="incomplete", reason="disk full"))
    res = subprocess.run(
        [str(BIN / "rerun"), "mcap", "check", str(path)], capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 0, res.stdout + res.stderr
    with pytest.raises(LogError, match="nothing to seal"):
        seal_in_place(path, TrialOutcome(status="incomplete"))


def test_space_reserve_holds_its_bytes_until_released(tmp_path: Path) -> None:
    final = tmp_path / "trial_0000.mcap"
    reserve = SpaceReserve(reserve_path(final), size=128 * 1024)
    assert reserve.path.stat().st_blocks * 512 >= 128 * 1024, "really allocated, not sparse"
    reserve.release()
    reserve.release()
    assert not reserve.path.exists()
