"""The trial log format: round trips, the typed errors of the fault suite, and third-party readers."""

from __future__ import annotations

import io
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from schemas import errors
from schemas import topics as T
from schemas.log import open_log, read_log
from schemas.messages import MESSAGE_TYPES, PumpState, TactileFrame, TrialEvent, VolumeSample
from schemas.metadata import TRIAL_RECORD, TrialMetadata
from tests.support.logs import write_trial_log

BIN = Path(sys.executable).parent
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
i64 = st.integers(min_value=-(2**63), max_value=2**63 - 1)
times = st.integers(min_value=0, max_value=2**62)


def _builds(topic: str, **fields: st.SearchStrategy) -> st.SearchStrategy:
    """Messages of the type the topic registry gives ``topic``, with these field strategies."""
    return st.builds(MESSAGE_TYPES[T.TOPICS[topic].schema], **fields)


MESSAGE_STRATEGIES = {
    T.TACTILE: _builds(
        T.TACTILE,
        capture_time_ns=i64,
        sensor_id=st.text(max_size=12),
        sequence=st.integers(0, 2**64 - 1),
        flux_ut=st.lists(f32, min_size=27, max_size=27),
    ),
    T.GRIPPER_STATE: _builds(
        T.GRIPPER_STATE,
        capture_time_ns=i64,
        position_m=st.floats(allow_nan=False),
        force_n=st.floats(allow_nan=False),
        object_detected=st.booleans(),
        fault=st.integers(0, 2**32 - 1),
    ),
    T.GRIPPER_COMMAND: _builds(
        T.GRIPPER_COMMAND,
        command_time_ns=i64,
        position_m=st.floats(allow_nan=False),
        speed_m_s=st.floats(allow_nan=False),
        force_n=st.floats(allow_nan=False),
        source=st.sampled_from(["protocol", "grasp_controller", "operator"]),
        plan=st.text(max_size=8),
    ),
    T.PUMP_STATE: _builds(
        T.PUMP_STATE,
        capture_time_ns=i64,
        on=st.booleans(),
        commanded_flow_ml_s=st.floats(allow_nan=False),
        source=st.text(max_size=16),
    ),
    T.EVENTS: _builds(
        T.EVENTS,
        event_time_ns=i64,
        kind=st.sampled_from(list(TrialEvent.Kind.values())),
        phase=st.sampled_from(list(T.PHASES)),
        text=st.text(max_size=40),
    ),
    T.GROUND_TRUTH: _builds(
        T.GROUND_TRUTH,
        sample_time_ns=i64,
        volume_ml=st.floats(allow_nan=False),
        source=st.sampled_from(list(VolumeSample.Source.values())),
    ),
    T.ESTIMATE: _builds(
        T.ESTIMATE,
        input_time_ns=i64,
        volume_ml=st.floats(allow_nan=False),
        filtered_volume_ml=st.floats(allow_nan=False),
        class_probabilities=st.lists(f32, max_size=15),
        model_id=st.text(max_size=16),
        latency_ns=i64,
    ),
    T.CAMERA: _builds(
        T.CAMERA,
        frame_id=st.just("camera"),
        format=st.just("jpeg"),
        data=st.binary(max_size=256),
    ),
}


def _mcap_in_memory(messages: list[tuple[str, int, object]], meta: TrialMetadata) -> bytes:
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.NONE)
    w.start(profile=T.PROFILE, library="test")
    channels = {}
    for topic, registered in T.TOPICS.items():
        sid = register_schema(w, MESSAGE_TYPES[registered.schema])
        channels[topic] = w.register_channel(topic, MessageEncoding.Protobuf, sid)
    w.add_metadata(TRIAL_RECORD, meta.to_record())
    for topic, t, msg in messages:
        w.add_message(channels[topic], t, msg.SerializeToString(), t)  # type: ignore[attr-defined]
    w.finish()
    return buf.getvalue()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.sampled_from(sorted(MESSAGE_STRATEGIES)).flatmap(
            lambda topic: st.tuples(st.just(topic), times, MESSAGE_STRATEGIES[topic])
        ),
        min_size=1,
        max_size=20,
    )
)
def test_every_message_type_round_trips_through_mcap_in_memory(messages: list) -> None:
    meta = TrialMetadata(trial_id="rt", rig="sim")
    log = read_log(_mcap_in_memory(messages, meta))
    got = [(m.topic, m.log_time_ns, m.message) for m in log.messages()]
    expected = sorted(messages, key=lambda m: m[1])  # stable: file order on equal times
    assert [(t, ts) for t, ts, _ in got] == [(t, ts) for t, ts, _ in expected]
    for (_, _, a), (_, _, b) in zip(got, expected, strict=True):
        assert a == b
    assert log.status == "truncated"  # no outcome record in this hand-written file


@given(
    st.builds(
        TrialMetadata,
        trial_id=st.text(min_size=1, max_size=20),
        rig=st.sampled_from(["sim", "hardware"]),
        scenario=st.sampled_from(["static", "fill"]),
        premeasured_volume_ml=st.none() | st.floats(0, 300),
        seed=st.none() | st.integers(0, 2**63),
        seeds=st.dictionaries(st.text(min_size=1, max_size=8), st.integers(0, 2**32)),
    )
)
def test_trial_metadata_round_trips(meta: TrialMetadata) -> None:
    assert TrialMetadata.from_record(meta.to_record()) == meta


@pytest.fixture(scope="module")
def good_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:
    path = tmp_path_factory.mktemp("logs") / "trial_0000.mcap"
    written = write_trial_log(path, seconds=4.0, flush_interval_s=0.2)
    return path, written


def test_written_log_reads_back_whole(good_log: tuple[Path, list]) -> None:
    path, written = good_log
    log = open_log(path)
    assert log.status == "complete"
    assert [(m.topic, m.log_time_ns) for m in log.messages()] == sorted(written, key=lambda w: w[1])
    assert log.metadata.trial_id == "trial_0000"
    assert log.outcome is not None and log.outcome.counts[T.TACTILE] == 40


def _vt_check(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(BIN / "vt-check"), str(path)], capture_output=True, text=True, timeout=60
    )


def test_good_log_passes_vt_check_and_rerun(good_log: tuple[Path, list], tmp_path: Path) -> None:
    path, _ = good_log
    res = _vt_check(path)
    assert res.returncode == 0, res.stdout + res.stderr
    assert ": ok (" in res.stdout
    check = subprocess.run(
        [str(BIN / "rerun"), "mcap", "check", str(path)], capture_output=True, text=True
    )
    assert check.returncode == 0, check.stdout + check.stderr
    rrd = tmp_path / "trial.rrd"
    conv = subprocess.run(
        [str(BIN / "rerun"), "mcap", "convert", str(path), "-o", str(rrd)],
        capture_output=True,
        text=True,
    )
    assert conv.returncode == 0, conv.stderr
    printed = subprocess.run(
        [str(BIN / "rerun"), "rrd", "print", str(rrd)], capture_output=True, text=True
    ).stdout
    tactile_chunks = [line for line in printed.splitlines() if " - /tactile - " in line]
    # Decoded by protobuf reflection into a typed column, not the raw-bytes fallback.
    assert any("vt_liquid.TactileFrame:message" in line for line in tactile_chunks), printed
    assert any(
        "EncodedImage:blob" in line for line in printed.splitlines() if "/camera/image" in line
    )


# -- the fault suite ----------------------------------------------------------------------------


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of each top-level record of a whole MCAP file."""
    out, pos = [], 8
    while pos < len(data) - 8:
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        out.append((data[pos], pos, pos + 9 + length))
        pos += 9 + length
    return out


def _another_schema_set(path: Path) -> None:
    from google.protobuf import descriptor_pb2

    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="someone-else")
        fds = descriptor_pb2.FileDescriptorSet()
        sid = w.register_schema("other.Pose", "protobuf", fds.SerializeToString())
        cid = w.register_channel("/pose", MessageEncoding.Protobuf, sid)
        for i in range(5):
            w.add_message(cid, i, b"\x08\x01", i)
        w.finish()


def _faults(good: bytes, tmp: Path) -> dict[str, tuple[bytes, type[errors.LogError]]]:
    records = _records(good)
    first_chunk = next(end for op, _, end in records if op == 0x06)  # Chunk
    data_end = next(start for op, start, _ in records if op == 0x0F)  # DataEnd
    header_only = good[: records[0][2]]
    flipped = bytearray(good)
    flipped[first_chunk - 40] ^= 0x10  # inside the first chunk's message data
    ok, png = cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))
    assert ok
    _another_schema_set(tmp / "other.mcap")
    return {
        "empty": (b"", errors.EmptyLogError),
        "4 bytes": (good[:4], errors.TruncatedLogError),
        "header only": (header_only, errors.TruncatedLogError),
        "cut inside the first chunk": (good[: first_chunk - 100], errors.TruncatedLogError),
        "cut mid-file": (good[: len(good) // 2], errors.TruncatedLogError),
        "cut before the summary": (good[:data_end], errors.TruncatedLogError),
        "one flipped bit in a chunk": (bytes(flipped), errors.CorruptLogError),
        "a PNG renamed .mcap": (png.tobytes(), errors.ForeignLogError),
        "an MCAP of another schema set": (
            (tmp / "other.mcap").read_bytes(),
            errors.ForeignLogError,
        ),
    }


def test_fault_suite_gives_typed_errors_and_one_line_vt_check(
    good_log: tuple[Path, list], tmp_path: Path
) -> None:
    good = good_log[0].read_bytes()
    for name, (data, error) in _faults(good, tmp_path).items():
        path = tmp_path / f"{name.replace(' ', '_')}.mcap"
        path.write_bytes(data)
        with pytest.raises(error):
            open_log(path)
        res = _vt_check(path)
        assert "Traceback" not in res.stderr + res.stdout, name
        lines = (res.stdout + res.stderr).strip().splitlines()
        if error is errors.TruncatedLogError and name not in ("4 bytes", "header only"):
            assert res.returncode == 1, (name, res.stdout)
            assert "run vt-recover" in res.stdout, name
        else:
            assert res.returncode == 2, (name, res.stdout, res.stderr)
            # the file's one line, then the totals
            assert len(lines) == 2 and "UNREADABLE" in lines[0], (name, lines)
            assert lines[1].startswith("vt-check: 1 log checked: 0 ok, 0 with problems, 1 unread")


def test_truncated_log_keeps_every_message_of_its_complete_chunks(
    good_log: tuple[Path, list],
) -> None:
    good = good_log[0].read_bytes()
    whole = open_log(good_log[0])
    for cut in (len(good) // 3, len(good) // 2, len(good) - 300):
        log = read_log(good[:cut], allow_truncated=True)
        assert log.truncation is not None and log.status == "truncated"
        kept = [(m.topic, m.log_time_ns, m.data) for m in log.raw]
        # A prefix of the whole log in file order: nothing of a complete chunk is missing.
        assert kept == [(m.topic, m.log_time_ns, m.data) for m in whole.raw[: len(kept)]]
        assert len(kept) > 0
        # The data before the cut was flushed every 0.2 s of log time.
        assert log.truncation.messages_kept == len(kept)
        assert f"truncated after {len(kept)}" in str(log.truncation)


def test_wrong_format_version_is_refused(tmp_path: Path) -> None:
    meta = TrialMetadata(trial_id="v", rig="sim", format_version="2.0")
    path = tmp_path / "v2.mcap"
    path.write_bytes(_mcap_in_memory([], meta))
    with pytest.raises(
        errors.FormatVersionError, match=r"format version 2\.0; this software reads 1\.x"
    ):
        open_log(path)


def test_registered_topic_with_another_schema_is_refused(tmp_path: Path) -> None:
    buf = io.BytesIO()
    w = Writer(buf)
    w.start(profile=T.PROFILE, library="test")
    sid = register_schema(w, PumpState)
    w.register_channel(T.TACTILE, MessageEncoding.Protobuf, sid)
    w.add_metadata(TRIAL_RECORD, TrialMetadata(trial_id="x", rig="sim").to_record())
    w.finish()
    with pytest.raises(
        errors.SchemaMismatchError, match=r"/tactile recorded as vt_liquid\.PumpState"
    ):
        read_log(buf.getvalue())


def test_vt_check_reports_a_bad_rate_and_missing_topic(tmp_path: Path) -> None:
    from recorder.writer import TrialWriter

    path = tmp_path / "sparse.mcap"
    with TrialWriter(path, TrialMetadata(trial_id="s", rig="sim"), fsync=False) as w:
        for i in range(20):  # tactile at 5 Hz instead of 10
            t = i * 200_000_000
            w.write(T.TACTILE, TactileFrame(sequence=i, flux_ut=[1.0] * 26), log_time_ns=t)
    res = _vt_check(path)
    assert res.returncode == 1
    assert "/tactile: mean rate 5.0 Hz, nominal 10 Hz" in res.stdout
    assert "required topic /camera/image has no messages" in res.stdout
    assert "20 frames without exactly 27 values" in res.stdout


def test_generated_protobuf_code_is_fresh(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[2]
    shutil.copy(root / "schemas/proto/vt_liquid.proto", tmp_path)
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "grpc_tools.protoc",
            f"-I{tmp_path}",
            f"--python_out={tmp_path}",
            f"--pyi_out={tmp_path}",
            str(tmp_path / "vt_liquid.proto"),
        ],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    for name in ("vt_liquid_pb2.py", "vt_liquid_pb2.pyi"):
        assert (tmp_path / name).read_text() == (root / "schemas" / name).read_text(), (
            f"schemas/{name} is stale: run `make schemas` and commit the result"
        )
