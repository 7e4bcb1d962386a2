"""Damaged metadata records through the real commands: one flipped byte in the outcome record
(or a trial record whose values have the wrong shape) is an UNREADABLE line in vt-check, a
skipped and reported log in vt-label, and one line with exit code 2 in vt-replay; never a
ValueError or JSONDecodeError traceback. Each damage is its own case, named after the bug."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from labeling.cli import main as label_main
from recorder.cli import check_main
from replay.cli import replay_main
from schemas.errors import CorruptLogError
from schemas.log import open_log
from schemas.metadata import OUTCOME_RECORD, TRIAL_RECORD, MetadataError, TrialOutcome
from tests.support.logs import START_NS, write_trial_log


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = tmp_path_factory.mktemp("hostile-meta") / "trial_0000.mcap"
    write_trial_log(path, seconds=2.0)
    return path.read_bytes()


def _record_span(data: bytes, name: str) -> tuple[int, int]:
    """Where the metadata record ``name`` lies (its first occurrence: the record itself, not
    the summary's index of it)."""
    start = data.index(name.encode())
    return start, start + 600


def _flip(data: bytes, record: str, old: bytes, new: bytes) -> bytes:
    """``data`` with the first ``old`` inside ``record`` replaced by ``new`` (same length: one
    or two flipped bytes, every length prefix intact)."""
    assert len(old) == len(new)
    start, end = _record_span(data, record)
    at = data.index(old, start, end)
    return data[:at] + new + data[at + len(old) :]


def _value(record: str, key: str, old: str, new: str) -> tuple[str, bytes, bytes]:
    """The metadata value of ``key`` written as ``old`` and flipped to ``new`` (as long). A
    metadata map entry is the key, the value's length (4 bytes, little endian) and the value;
    the value is matched together with what precedes it."""
    assert len(old) == len(new)
    prefix = key.encode() + struct.pack("<I", len(old))
    return record, prefix + old.encode(), prefix + new.encode()


# (record, bytes as written, bytes after the flip)
DAMAGE: dict[str, tuple[str, bytes, bytes]] = {
    "flipped_byte_in_outcome_volume": (OUTCOME_RECORD, b"42.0", b"42/0"),
    "flipped_byte_in_outcome_counts_json": (OUTCOME_RECORD, b'{"/camera', b'z"/camera'),
    "flipped_byte_in_outcome_counts_value": (OUTCOME_RECORD, b'/tactile": 2', b'/tactile": x'),
    "flipped_byte_in_outcome_drops_json": _value(OUTCOME_RECORD, "drops", "{}", "[]"),
    "flipped_byte_in_outcome_status_value": (OUTCOME_RECORD, b"complete", b"complefe"),
    "flipped_byte_in_outcome_status_key": (OUTCOME_RECORD, b"status", b"stbtus"),
    "flipped_byte_in_outcome_end_time": _value(OUTCOME_RECORD, "end_time_ns", "0", ":"),
    "flipped_byte_in_trial_seeds": _value(TRIAL_RECORD, "seeds", "{}", "[]"),
    "flipped_byte_in_trial_rig_config": _value(TRIAL_RECORD, "rig_config", "{}", "[]"),
    "flipped_byte_in_trial_start_time": _value(
        TRIAL_RECORD, "start_time_ns", str(START_NS), "!" + str(START_NS)[1:]
    ),
}


@pytest.fixture(params=sorted(DAMAGE))
def damaged(request: pytest.FixtureRequest, good: bytes, tmp_path: Path) -> Path:
    record, old, new = DAMAGE[request.param]
    path = tmp_path / "damaged" / "trial_0001.mcap"
    path.parent.mkdir()
    path.write_bytes(_flip(good, record, old, new))
    return path


def test_the_reader_raises_a_typed_error(damaged: Path) -> None:
    with pytest.raises(CorruptLogError, match="unreadable vt_liquid"):
        open_log(damaged)


def test_vt_check_reports_one_unreadable_line(
    damaged: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = check_main([str(damaged)])
    out = capsys.readouterr()
    assert code == 2 and "Traceback" not in out.out + out.err
    lines = out.out.strip().splitlines()  # the file's one line, then the totals
    assert len(lines) == 2 and "UNREADABLE" in lines[0] and str(damaged) in lines[0], lines
    assert lines[1].startswith("vt-check: 1 log checked: 0 ok, 0 with problems, 1 unreadable")


def test_vt_label_skips_and_reports_the_log(
    damaged: Path, good: bytes, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (damaged.parent / "trial_0000.mcap").write_bytes(good)
    out = tmp_path / "ds"
    code = label_main([str(damaged.parent), "--out", str(out), "-q"])
    res = capsys.readouterr()
    assert code == 1 and "Traceback" not in res.err, res.err
    reported = [line for line in res.err.splitlines() if str(damaged) in line]
    assert len(reported) == 1 and "unreadable vt_liquid" in reported[0], res.err
    assert "1 trials" in res.out, res.out


def test_vt_replay_is_one_line_and_exit_2(
    damaged: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = replay_main([str(damaged), "--model", str(tmp_path / "model.ckpt")])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and str(damaged) in lines[0], lines


@pytest.mark.parametrize(
    "record",
    [
        {"status": "complete", "counts": '{"/tactile": -1}'},
        {"status": "complete", "counts": '{"/tactile": 1.5}'},
        {"status": "complete", "events": '"slip"'},
        {"status": 3},
        {},
    ],
    ids=["negative_count", "fractional_count", "events_a_string", "status_a_number", "empty"],
)
def test_an_outcome_record_of_the_wrong_shape_is_a_metadata_error(record: dict) -> None:
    with pytest.raises(MetadataError):
        TrialOutcome.from_record(record)


def test_a_whole_outcome_record_still_reads(good: bytes, tmp_path: Path) -> None:
    path = tmp_path / "trial_0000.mcap"
    path.write_bytes(good)
    log = open_log(path)
    assert log.outcome is not None and log.outcome.status == "complete"
    assert log.outcome.final_measured_volume_ml == 42.0 and log.outcome.counts["/tactile"] > 0
