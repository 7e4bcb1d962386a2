"""Hostile checkpoints through the real commands: each broken file is one case, named after the
bug it guards; every one is a one-line error naming the file and exit code 2, never a traceback
and never a model with other weights."""

from __future__ import annotations

import json
import pickle
import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from replay.cli import replay_main
from tests.support.errors import ENDLESS, assert_one_line_error
from tests.support.logs import write_trial_log
from tests.support.training import write_dataset
from tests.training.tiny import tiny_spec
from training.checkpoint import DIGEST_KEY, save_checkpoint
from training.data import load_dataset
from training.model import build_model
from training.train import make_info


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A valid tactile-only checkpoint, saved by the real API."""
    root = tmp_path_factory.mktemp("hostile-ckpt")
    data = load_dataset(write_dataset(root / "ds", n_trials=3, pairs_per_trial=3, image_size=24))
    spec = tiny_spec(data)
    torch.manual_seed(0)
    model = build_model(spec.config).eval()
    path = root / "model.ckpt"
    save_checkpoint(path, model, make_info(data, np.arange(len(data.pairs)), spec))
    return path


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("hostile-log") / "trial_0000.mcap"
    write_trial_log(path, seconds=2.0)
    return path


def _split(raw: bytes) -> tuple[dict, bytes]:
    (n,) = struct.unpack("<Q", raw[:8])
    return json.loads(raw[8 : 8 + n]), raw[8 + n :]


def _join(header: dict, body: bytes) -> bytes:
    head = json.dumps(header, separators=(",", ":")).encode()
    head += b" " * (-len(head) % 8)
    return struct.pack("<Q", len(head)) + head + body


def _edit(change: Callable[[dict, bytearray], None]) -> Callable[[bytes], bytes]:
    def apply(raw: bytes) -> bytes:
        header, body = _split(raw)
        buf = bytearray(body)
        change(header, buf)
        return _join(header, bytes(buf))

    return apply


def _largest_float(header: dict) -> str:
    floats = [k for k, v in header.items() if k != "__metadata__" and v["dtype"] == "F32"]
    return max(floats, key=lambda k: header[k]["data_offsets"][1] - header[k]["data_offsets"][0])


def _flip_bit(header: dict, body: bytearray) -> None:
    begin, end = header[_largest_float(header)]["data_offsets"]
    body[(begin + end) // 2] ^= 0x04


def _f32_as_i32(header: dict, body: bytearray) -> None:
    header[_largest_float(header)]["dtype"] = "I32"


def _old_checkpoint_flipped(header: dict, body: bytearray) -> None:
    """A checkpoint from before the full digest was stored, then a flipped bit: the model id's
    12 hex digits still catch it."""
    del header["__metadata__"][DIGEST_KEY]
    _flip_bit(header, body)


def _metadata(value: object) -> Callable[[dict, bytearray], None]:
    def change(header: dict, body: bytearray) -> None:
        header["__metadata__"] = value

    return change


def _entry(**fields: object) -> Callable[[dict, bytearray], None]:
    def change(header: dict, body: bytearray) -> None:
        header[_largest_float(header)].update(fields)

    return change


def _offsets_past_the_end(header: dict, body: bytearray) -> None:
    name = _largest_float(header)
    begin, end = header[name]["data_offsets"]
    header[name]["data_offsets"] = [begin + len(body), end + len(body)]


def _overlapping_ranges(header: dict, body: bytearray) -> None:
    name = _largest_float(header)
    begin, end = header[name]["data_offsets"]
    header[name]["data_offsets"] = [max(begin - 4, 0), end - 4] if begin else [4, end + 4]


def _pickle(protocol: int) -> Callable[[bytes], bytes]:
    return lambda raw: pickle.dumps({"weights": [1.0, 2.0]}, protocol=protocol)


def _torch_save(raw: bytes) -> bytes:
    import io

    buf = io.BytesIO()
    torch.save({"w": torch.zeros(3)}, buf)
    return buf.getvalue()


def _header_length_past_the_file(raw: bytes) -> bytes:
    return struct.pack("<Q", len(raw)) + raw[8:]


BROKEN: dict[str, Callable[[bytes], bytes]] = {
    "corrupted_weights_load_silently_one_flipped_bit": _edit(_flip_bit),
    "corrupted_weights_load_silently_f32_relabelled_i32": _edit(_f32_as_i32),
    "corrupted_weights_load_silently_old_checkpoint_without_digest": _edit(_old_checkpoint_flipped),
    "corrupted_weights_load_silently_digest_not_hex": _edit(
        lambda h, b: h["__metadata__"].update({DIGEST_KEY: "zz" * 32})
    ),
    "malformed_header_traceback_metadata_a_string": _edit(_metadata("vt-liquid-model")),
    "malformed_header_traceback_metadata_a_list": _edit(_metadata(["format", "info"])),
    "malformed_header_traceback_metadata_value_a_number": _edit(
        lambda h, b: h["__metadata__"].update({"format_version": 1})
    ),
    "malformed_header_traceback_info_a_list": _edit(
        lambda h, b: h["__metadata__"].update({"info": "[1, 2]"})
    ),
    "malformed_header_traceback_shape_minus_one": _edit(_entry(shape=[-1, -1])),
    "malformed_header_traceback_shape_a_string": _edit(_entry(shape="4x4")),
    "malformed_header_traceback_unknown_dtype": _edit(_entry(dtype="F31")),
    "malformed_header_traceback_offsets_out_of_range": _edit(_offsets_past_the_end),
    "malformed_header_traceback_offsets_reversed": _edit(_entry(data_offsets=[64, 0])),
    "malformed_header_traceback_offsets_overlap": _edit(_overlapping_ranges),
    "malformed_header_traceback_entry_a_number": _edit(
        lambda h, b: h.update({_largest_float(h): 3})
    ),
    "malformed_header_traceback_header_a_list": lambda raw: _join([1, 2], b""),  # type: ignore[arg-type]
    "malformed_header_traceback_header_length_past_the_file": _header_length_past_the_file,
    "malformed_header_traceback_cut_short": lambda raw: raw[:-7],
    "malformed_header_traceback_padded": lambda raw: raw + b"\0" * 8,
    "malformed_header_traceback_empty_file": lambda raw: b"",
    "malformed_header_traceback_text_file": lambda raw: b"hello, this is not a checkpoint",
    "pickle_refused_protocol_2": _pickle(2),
    "pickle_refused_protocol_4": _pickle(4),
    "pickle_refused_protocol_5": _pickle(5),
    "pickle_refused_torch_save_zip": _torch_save,
}


def _replay(log: Path, model: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    code = replay_main([str(log), "--model", str(model)])
    err = capsys.readouterr().err
    return code, err


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_a_broken_checkpoint_is_one_line_and_exit_2(
    case: str, good: Path, log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / f"{case}.ckpt"
    bad.write_bytes(BROKEN[case](good.read_bytes()))
    assert_one_line_error(*_replay(log, bad, capsys), bad)


def _directory(path: Path) -> None:
    """A folder named like the checkpoint, with a checkpoint-named empty file inside."""
    ENDLESS["directory"](path)
    (path / "model.ckpt").write_bytes(b"")


ENDLESS_CHECKPOINTS: dict[str, Callable[[Path], None]] = {
    f"endless_input_checkpoint_is_a_{kind}": _directory if kind == "directory" else make
    for kind, make in ENDLESS.items()
}


@pytest.mark.parametrize("case", sorted(ENDLESS_CHECKPOINTS))
def test_a_checkpoint_that_is_not_a_regular_file_is_refused_unread(
    case: str, log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "model.ckpt"
    ENDLESS_CHECKPOINTS[case](path)
    assert_one_line_error(*_replay(log, path, capsys), path)


def test_the_good_checkpoint_loads(good: Path) -> None:
    """The cases above are broken, not the file they start from."""
    from training.checkpoint import load_checkpoint

    _, info = load_checkpoint(good)
    assert info.model_id.startswith("tactile-reg-")
