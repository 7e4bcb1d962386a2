"""Checkpoints: self-describing round trips, and refusal of anything unsafe or foreign."""

from __future__ import annotations

import json
import pickle
import struct
from dataclasses import fields
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest
import torch

from labeling.contract import fit_image
from schemas.errors import CheckpointError
from tests.support.training import draw_frame, write_dataset
from tests.training.tiny import tiny_spec
from training.checkpoint import (
    CALIBRATION_KEY,
    CHECKPOINT_FORMAT_VERSION,
    DIGEST_KEY,
    ModelInfo,
    load_calibrated,
    load_checkpoint,
    load_train_state,
    read_info,
    save_checkpoint,
    save_train_state,
    tensors_digest,
)
from training.data import LoadedDataset, load_dataset
from training.inference import predict, predict_batch
from training.model import build_model
from training.tensorfile import read_tensor_file
from training.train import FitSpec, make_info


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> LoadedDataset:
    return load_dataset(
        write_dataset(
            tmp_path_factory.mktemp("ck") / "ds", n_trials=3, pairs_per_trial=3, image_size=24
        )
    )


def _info(
    data: LoadedDataset, modality: str = "fused", task: str = "multi"
) -> tuple[torch.nn.Module, ModelInfo]:
    spec = tiny_spec(data, modality, task)
    torch.manual_seed(0)
    model = build_model(spec.config)
    # non-trivial BatchNorm statistics, so the round trip covers buffers too
    model.train()
    with torch.no_grad():
        model(torch.randn(4, 3, 16, 16) if spec.config.uses_image else None, torch.randn(4, 27))
    return model.eval(), make_info(data, np.arange(len(data.pairs)), spec)


def _saved(
    data: LoadedDataset, path: Path, modality: str = "tactile", task: str = "reg"
) -> tuple[torch.nn.Module, ModelInfo]:
    """:func:`_info`'s model saved at ``path``; returns it and the saved info (with its id)."""
    model, info = _info(data, modality, task)
    return model, save_checkpoint(path, model, info)  # type: ignore[arg-type]


def test_a_checkpoint_round_trips_to_identical_predictions(
    data: LoadedDataset, tmp_path: Path
) -> None:
    model, info = _info(data)
    path = tmp_path / "model.ckpt"
    saved = save_checkpoint(path, model, info)  # type: ignore[arg-type]
    assert (
        saved.model_id.startswith("fused-multi-")
        and len(saved.model_id) == len("fused-multi-") + 12
    )
    loaded, got = load_checkpoint(path)
    assert got == saved
    assert got.tactile_mean == pytest.approx(data.pairs.tactile_ut.mean(0).tolist(), abs=1e-4)
    assert (got.input_size, got.resize_size, got.stored_size) == (16, 18, (24, 24))
    assert got.bin_width_ml == 10.0 and got.max_volume_ml == 150.0 and got.n_classes == 15
    a, b = model.state_dict(), loaded.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    # the backbone is built without memory and assigned from the file: nothing is left unset,
    # and the weights are ordinary trainable tensors (in-place updates work)
    tensors = [*loaded.parameters(), *loaded.buffers()]
    assert not any(t.is_meta for t in tensors)
    assert all(p.requires_grad for p in loaded.parameters())
    with torch.no_grad():
        next(loaded.parameters()).add_(0.0)
    images = data.pairs.image_jpeg[:4]
    before = predict_batch(model, info, images, data.pairs.tactile_ut[:4])  # type: ignore[arg-type]
    after = predict_batch(loaded, got, images, data.pairs.tactile_ut[:4])
    assert np.array_equal(before[0], after[0]) and before[1] is not None and after[1] is not None
    assert np.array_equal(before[1], after[1])
    # one observation, a raw BGR frame of the camera's size: the same preprocessing path
    frame = draw_frame(60.0, 150.0, 64, np.random.default_rng(0))
    volume, probs = predict(loaded, got, frame, data.pairs.tactile_ut[0])
    assert 0.0 <= volume <= 150.0 and probs is not None and probs.shape == (15,)
    ok, jpeg = cv2.imencode(".jpg", frame)
    assert ok
    assert predict(loaded, got, jpeg.tobytes(), data.pairs.tactile_ut[0])[0] == pytest.approx(
        volume, abs=5.0
    )


class _CreatesAFile:
    """Unpickling this calls ``open(path, "w")``: arbitrary code at load time."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self) -> tuple[object, tuple[str, str]]:
        return (open, (str(self.path), "w"))


def test_a_pickled_object_is_refused_without_being_executed(
    data: LoadedDataset, tmp_path: Path
) -> None:
    # the payload is live: a plain unpickle does create the file
    proof = tmp_path / "proof"
    pickle.loads(pickle.dumps(_CreatesAFile(proof))).close()
    assert proof.exists()

    marker = tmp_path / "executed"
    model, _ = _info(data, "tactile", "reg")
    payload = {"state_dict": model.state_dict(), "evil": _CreatesAFile(marker)}
    as_zip = tmp_path / "zip.ckpt"
    torch.save(payload, as_zip)
    as_pickle = tmp_path / "raw.ckpt"
    as_pickle.write_bytes(pickle.dumps(payload))
    for path in (as_zip, as_pickle):
        with pytest.raises(CheckpointError, match="refusing to unpickle"):
            load_checkpoint(path)
    # the loaders that do read torch.save files use the weights-only unpickler
    with pytest.raises(CheckpointError, match="weights-only"):
        read_tensor_file(as_zip)  # --pretrained
    with pytest.raises(CheckpointError, match="weights-only"):
        load_train_state(as_zip)  # resume
    assert not marker.exists()


def test_training_state_round_trips(data: LoadedDataset, tmp_path: Path) -> None:
    model, _ = _info(data, "tactile", "multi")
    opt = torch.optim.AdamW(model.parameters())
    model(None, torch.randn(4, 27))["volume"].sum().backward()
    opt.step()
    save_train_state(
        tmp_path / "last.pt",
        {
            "epoch": 3,
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "history": [{"epoch": 0, "val_mae_ml": None}],
        },
    )
    state = load_train_state(tmp_path / "last.pt")
    assert state["epoch"] == 3 and state["history"][0]["val_mae_ml"] is None
    opt.load_state_dict(state["optimizer"])


def _rewrite_metadata(src: Path, dst: Path, **changes: str) -> Path:
    raw = src.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    header["__metadata__"].update(changes)
    head = json.dumps(header).encode()
    head += b" " * (-len(head) % 8)
    dst.write_bytes(struct.pack("<Q", len(head)) + head + raw[8 + n :])
    return dst


def test_another_format_version_or_a_foreign_file_is_refused(
    data: LoadedDataset, tmp_path: Path
) -> None:
    good = tmp_path / "model.ckpt"
    _saved(data, good, "tactile", "cls")
    newer = _rewrite_metadata(
        good, tmp_path / "v2.ckpt", format_version=str(CHECKPOINT_FORMAT_VERSION + 1)
    )
    with pytest.raises(
        CheckpointError,
        match=f"format version {CHECKPOINT_FORMAT_VERSION + 1}, this software reads versions 1 and 2",
    ):
        load_checkpoint(newer)
    with pytest.raises(CheckpointError, match="not a vt-liquid model checkpoint"):
        load_checkpoint(_rewrite_metadata(good, tmp_path / "other.ckpt", format="someone-else"))
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(_rewrite_metadata(good, tmp_path / "info.ckpt", info="{not json"))
    info_raw = json.loads(json.loads(_header(good))["__metadata__"]["info"])
    info_raw["config"]["n_classes"] = 7
    with pytest.raises(CheckpointError, match="do not match"):
        load_checkpoint(_rewrite_metadata(good, tmp_path / "shape.ckpt", info=json.dumps(info_raw)))
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(good.read_bytes()[:-10])
    with pytest.raises(CheckpointError, match="inconsistent"):
        load_checkpoint(cut)
    (tmp_path / "text.ckpt").write_text("hello, this is not a checkpoint")
    with pytest.raises(CheckpointError, match="header length"):
        load_checkpoint(tmp_path / "text.ckpt")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "absent.ckpt")


def _header(path: Path) -> bytes:
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    return raw[8 : 8 + n]


def test_a_valid_checkpoint_whose_header_length_starts_with_0x80_is_not_refused_as_a_pickle(
    data: LoadedDataset, tmp_path: Path
) -> None:
    good = tmp_path / "model.ckpt"
    model, info = _saved(data, good, "tactile", "reg")
    # pad the info until the 8-byte header length starts with 0x80, a pickle's protocol mark
    for pad in range(0, 256, 8):
        odd = _rewrite_metadata(good, tmp_path / "odd.ckpt", padding=" " * pad)
        if odd.read_bytes()[0] == 0x80:
            break
    assert odd.read_bytes()[:1] == b"\x80"
    _, got = load_checkpoint(odd)
    assert got.model_id == info.model_id
    assert set(read_tensor_file(odd)) == set(model.state_dict())


def test_a_checkpoint_is_a_plain_safetensors_file_other_tools_open(
    data: LoadedDataset, tmp_path: Path
) -> None:
    from safetensors import safe_open

    path = tmp_path / "model.ckpt"
    model, saved = _saved(data, path, "tactile", "multi")
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
        keys = set(f.keys())
        tensors = {k: f.get_tensor(k) for k in keys}
    assert keys == set(model.state_dict())
    assert all(torch.equal(tensors[k], v) for k, v in model.state_dict().items())
    assert meta["format"] == "vt-liquid-model" and meta["format_version"] == "2"
    assert json.loads(meta["info"])["model_id"] == saved.model_id
    assert meta[DIGEST_KEY] == tensors_digest(tensors)
    assert saved.model_id.endswith("-" + meta[DIGEST_KEY][:12])


def _calibration(info: ModelInfo, n: int = 5) -> torch.Tensor:
    g = torch.Generator().manual_seed(3)
    return torch.randint(0, 256, (n, 3, *info.input_hw), generator=g, dtype=torch.uint8)


def test_calibration_images_travel_beside_the_weights_and_leave_the_model_id_alone(
    data: LoadedDataset, tmp_path: Path
) -> None:
    from safetensors import safe_open

    model, info = _info(data, "fused", "multi")
    plain = save_checkpoint(tmp_path / "plain.ckpt", model, info).model_id  # type: ignore[arg-type]
    images = _calibration(info)
    path = tmp_path / "model.ckpt"
    saved = save_checkpoint(path, model, info, calibration=images)  # type: ignore[arg-type]
    assert saved.model_id == plain  # not weights: the digest leaves them out
    with safe_open(str(path), framework="pt") as f:
        assert set(f.keys()) == {*model.state_dict(), CALIBRATION_KEY}
        assert torch.equal(f.get_tensor(CALIBRATION_KEY), images)
    loaded, got, calibration = load_calibrated(path)
    assert got == saved and calibration is not None and torch.equal(calibration, images)
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in model.state_dict().items())
    assert set(read_info(path)[1]) == set(model.state_dict())
    assert load_calibrated(tmp_path / "plain.ckpt")[2] is None
    # one changed pixel is refused, like a changed weight
    raw = bytearray(path.read_bytes())
    (n,) = struct.unpack("<Q", raw[:8])
    start, _ = json.loads(raw[8 : 8 + n])[CALIBRATION_KEY]["data_offsets"]
    raw[8 + n + start] ^= 0x01
    damaged = tmp_path / "damaged.ckpt"
    damaged.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match=r"damaged\.ckpt: the calibration images are damaged"):
        load_calibrated(damaged)


def test_calibration_images_of_the_wrong_kind_are_refused_when_saved(
    data: LoadedDataset, tmp_path: Path
) -> None:
    model, info = _info(data, "fused", "multi")
    h, w = info.input_hw
    with pytest.raises(
        ValueError, match=rf"calibration images are F32 \(5, 3, {h}, {w}\), not uint8"
    ):
        save_checkpoint(tmp_path / "a.ckpt", model, info, calibration=_calibration(info).float())  # type: ignore[arg-type]
    odd = torch.zeros(2, 3, h + 1, w + 1, dtype=torch.uint8)
    with pytest.raises(ValueError, match=f"not uint8 \\(N, 3, {h}, {w}\\)"):
        save_checkpoint(tmp_path / "b.ckpt", model, info, calibration=odd)  # type: ignore[arg-type]
    tactile, t_info = _info(data, "tactile", "reg")
    with pytest.raises(ValueError, match="tactile-reg model reads no images"):
        save_checkpoint(tmp_path / "c.ckpt", tactile, t_info, calibration=_calibration(info))  # type: ignore[arg-type]
    assert not any(tmp_path.iterdir())


def _old_layout(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> bytes:
    """A checkpoint as the hand-written writer before the safetensors package laid it out:
    widest dtypes first, compact JSON, no weights digest in the metadata."""
    order = sorted(tensors, key=lambda k: (-tensors[k].element_size(), k))
    names = {torch.float32: "F32", torch.int64: "I64"}
    header: dict[str, Any] = {"__metadata__": metadata}
    blobs, offset = [], 0
    for name in order:
        t = tensors[name].contiguous()
        blob = t.reshape(-1).view(torch.uint8).numpy().tobytes()
        header[name] = {
            "dtype": names[t.dtype],
            "shape": list(t.shape),
            "data_offsets": [offset, offset + len(blob)],
        }
        blobs.append(blob)
        offset += len(blob)
    head = json.dumps(header, separators=(",", ":")).encode()
    head += b" " * (-len(head) % 8)
    return struct.pack("<Q", len(head)) + head + b"".join(blobs)


def test_a_checkpoint_from_before_the_digest_was_stored_loads_and_is_verified_by_its_id(
    data: LoadedDataset, tmp_path: Path
) -> None:
    model, info = _info(data, "tactile", "reg")
    saved = save_checkpoint(tmp_path / "new.ckpt", model, info)  # type: ignore[arg-type]
    state = dict(model.state_dict())
    meta = {
        "format": "vt-liquid-model",
        "format_version": "1",
        "info": json.dumps(saved.to_dict(), sort_keys=True),
    }
    old = tmp_path / "old.ckpt"
    old.write_bytes(_old_layout(state, meta))
    loaded, got = load_checkpoint(old)
    assert got.model_id == saved.model_id
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in state.items())
    # one flipped bit in the weights: the model id's 12 hex digits no longer match
    name = max(state, key=lambda k: state[k].numel())
    state[name] = state[name].clone()
    state[name].view(-1)[0] += 1.0
    old.write_bytes(_old_layout(state, meta))
    with pytest.raises(CheckpointError, match=r"old\.ckpt: the weights are damaged"):
        load_checkpoint(old)


# -- the tactile input and the camera region in the checkpoint --------------------------------


def _spec_with(spec: FitSpec, **changes: object) -> Any:
    """``spec`` with ``changes``, whether or not FitSpec has those fields yet."""
    return SimpleNamespace(**{**{f.name: getattr(spec, f.name) for f in fields(spec)}, **changes})


def _tared_info(data: LoadedDataset, modality: str = "tactile") -> tuple[Any, ModelInfo, Any]:
    spec = tiny_spec(data, modality, "reg")
    torch.manual_seed(1)
    model = build_model(spec.config).eval()
    rows = np.arange(len(data.pairs))
    return model, make_info(data, rows, _spec_with(spec, tactile_input="tared")), spec


def test_a_tared_model_records_its_input_and_the_statistics_of_that_input(
    data: LoadedDataset, tmp_path: Path
) -> None:
    model, info, _ = _tared_info(data)
    p = data.pairs
    tared = (p.tactile_ut - p.tactile_baseline_ut).astype(np.float64)
    assert info.tactile_input == "tared"
    assert info.tactile_mean == pytest.approx(tared.mean(0).tolist(), abs=1e-4)
    assert info.tactile_std == pytest.approx(tared.std(0).tolist(), abs=1e-4)
    assert not np.allclose(info.tactile_mean, p.tactile_ut.mean(0), atol=1.0)
    save_checkpoint(tmp_path / "m.ckpt", model, info)
    _, got = load_checkpoint(tmp_path / "m.ckpt")
    assert got.tactile_input == "tared" and got.image_roi_px is None
    # a vision-only model reads no tactile input, whatever the run's choice
    _, vision, _ = _tared_info(data, "vision")
    assert vision.tactile_input == "raw"


def test_predict_takes_the_baseline_once_for_all_or_once_per_observation(
    data: LoadedDataset,
) -> None:
    model, info, _ = _tared_info(data)
    p = data.pairs
    per_row, _ = predict_batch(
        model, info, None, p.tactile_ut[:3], baseline_ut=p.tactile_baseline_ut[:3]
    )
    one, _ = predict_batch(
        model, info, None, p.tactile_ut[:3], baseline_ut=p.tactile_baseline_ut[0]
    )
    assert np.array_equal(per_row, one)  # the first three rows are one trial's
    single, _ = predict(model, info, None, p.tactile_ut[1], baseline_ut=p.tactile_baseline_ut[1])
    assert single == pytest.approx(per_row[1], abs=1e-4)  # a batch of one: other kernels
    # the model sees the z-scored tared input, nothing else
    z = (p.tactile_ut[:3] - p.tactile_baseline_ut[:3] - np.array(info.tactile_mean, np.float32)) / (
        np.array(info.tactile_std, np.float32)
    )
    with torch.inference_mode():
        direct = (model(None, torch.from_numpy(z))["volume"].float() * 150.0).clamp(0, 150)
    assert np.allclose(per_row, direct.numpy(), atol=1e-4)
    with pytest.raises(ValueError, match="pre-contact baseline"):
        predict(model, info, None, p.tactile_ut[0])
    with pytest.raises(ValueError, match="baseline of shape"):
        predict_batch(model, info, None, p.tactile_ut[:3], baseline_ut=p.tactile_baseline_ut[:2])


def test_predict_cuts_a_raw_frame_to_the_checkpoints_camera_region(data: LoadedDataset) -> None:
    from dataclasses import replace

    model, info = _info(data, "vision", "multi")
    roi = [100, 60, 120, 200]
    info = replace(info, image_roi_px=roi)
    raw = np.random.default_rng(4).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    raw[60:260, 100:220] //= 4  # a darker region, so that the cut shows in the outputs
    stored = fit_image(raw, size=info.stored_size, fit=info.image_fit, roi_px=roi)
    whole = fit_image(raw, size=info.stored_size, fit=info.image_fit)
    live = predict_batch(model, info, [raw], None)
    cut = predict_batch(model, info, [stored], None)
    uncut = predict_batch(model, info, [whole], None)
    assert live[1] is not None and cut[1] is not None and uncut[1] is not None
    assert np.array_equal(live[0], cut[0]) and np.array_equal(live[1], cut[1])
    assert not np.array_equal(live[1], uncut[1])


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [("tactile_input", "zeroed", "tactile input 'zeroed'"), ("image_roi_px", [1, 2], "region")],
)
def test_a_checkpoint_with_an_unknown_input_is_refused(
    data: LoadedDataset, tmp_path: Path, field: str, value: object, message: str
) -> None:
    good = tmp_path / "model.ckpt"
    _saved(data, good, "tactile", "reg")
    raw = json.loads(json.loads(_header(good))["__metadata__"]["info"])
    raw[field] = value
    bad = _rewrite_metadata(good, tmp_path / "bad.ckpt", info=json.dumps(raw))
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(bad)
