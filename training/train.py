"""The training loop: one model (a cross-validation fold or the final all-data model).

Everything random is drawn from generators seeded by (seed, model label, epoch): the weight
initialisation, each epoch's frame selection, order and crop offsets. Nothing depends on loader
workers or on how many epochs ran before an interruption, so on CPU a run is reproducible and a
resumed run ends with the same weights as an uninterrupted one. After every epoch the model,
optimizer and history are saved to ``state_path`` (``last.pt``, at most every
``FitSpec.state_every_s``); a rerun resumes from the last one saved.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader

from schemas.errors import CheckpointError
from schemas.tactile import N_CHANNELS
from training.checkpoint import ModelInfo, load_train_state, save_train_state
from training.data import LoadedDataset, tactile_inputs
from training.ddp import DistContext, check_in_sync, wrap
from training.finetune import Parent, fit_skin_map, freeze_touch, start_from
from training.inference import autocast_context, forward_batch, volumes_from_outputs
from training.loader import PairSet, epoch_rows, make_loader, spaced_rows
from training.losses import task_loss
from training.metrics import ErrorSums
from training.model import ModelConfig, VisuoTactileNet, build_model, load_pretrained
from training.preprocess import (
    IMAGE_MEAN,
    IMAGE_STD,
    normalise_images,
    normalise_tactile,
    resize_size_for,
    tactile_stats,
    window_px_for,
)
from training.presets import Preset
from training.progress import EpochProgress, JobProgress, model_kind


@dataclass(frozen=True, slots=True)
class FitSpec:
    """How to train one model."""

    variant: str
    config: ModelConfig
    preset: Preset
    seed: int
    device: torch.device
    autocast: bool
    """bf16 autocast in the step (and at inference, recorded in the checkpoint)."""
    pretrained: Path | None = None
    tactile_input: str = "raw"
    """``raw`` or ``tared`` (:func:`training.preprocess.tactile_input`); vision-only: ignored."""
    parent: Parent | None = None
    """Fine-tune this checkpoint (:mod:`training.finetune`) instead of training from scratch."""
    num_workers: int = 0
    show_progress: bool = True
    state_every_s: float = 30.0
    """Save the resumable state after an epoch once this long has passed since the last save
    (0: after every epoch). A ResNet-34 state with AdamW moments is ~260 MB and ~0.7 s to
    write, too much for every short epoch; a resume repeats at most this much work."""


def stable_seed(*parts: object) -> int:
    """A 32-bit seed from the parts' text (same on every platform and process)."""
    return zlib.crc32(":".join(str(p) for p in parts).encode())


def make_info(data: LoadedDataset, train_rows: np.ndarray, spec: FitSpec) -> ModelInfo:
    """The checkpoint description of a model trained on ``train_rows``."""
    # a vision-only model takes no tactile input
    tactile = spec.tactile_input if spec.config.uses_tactile else "raw"
    grip = spec.config.tactile_inputs > N_CHANNELS
    mean, std = tactile_stats(tactile_inputs(data.pairs, train_rows, tactile, grip=grip))
    m = data.manifest
    stored = (int(m.image_size[0]), int(m.image_size[1]))
    window = spec.preset.image_window if spec.config.uses_image else None
    return ModelInfo(
        config=spec.config,
        variant=spec.variant,
        input_size=spec.preset.input_size,
        resize_size=resize_size_for(spec.preset.input_size),
        stored_size=stored,
        image_fit=m.image_fit,
        tactile_mean=[float(v) for v in mean],
        tactile_std=[float(v) for v in std],
        tactile_input=tactile,
        image_roi_px=None if m.image_roi_px is None else [int(v) for v in m.image_roi_px],
        image_window_px=None if window is None else window_px_for(window, stored)[0],
        grip_window_s=float(m.grip_window_s),
        bin_width_ml=float(m.bin_width_ml),
        max_volume_ml=float(m.max_volume_ml),
        label_rule=m.label_rule,
        image_mean=IMAGE_MEAN,
        image_std=IMAGE_STD,
        autocast_bf16=spec.autocast,
        channels_last=spec.preset.channels_last and spec.config.uses_image,
        preset=spec.preset.name,
        seed=spec.seed,
        dataset_sha256=data.manifest_sha256,
        n_train_pairs=len(train_rows),
        n_train_trials=len(set(data.pairs.trial_id[train_rows].tolist())),
        epochs=spec.preset.epochs,
    )


def _warm_start(
    model: VisuoTactileNet,
    data: LoadedDataset,
    train_rows: np.ndarray,
    *,
    info: ModelInfo,
    spec: FitSpec,
) -> None:
    """Start a ``poly2`` tactile branch at the ridge law of the training rows: the penalty is
    chosen by the reference estimators' inner grouped split of ``train_rows`` only."""
    from training.reference import (  # numpy only; kept out of the import path
        PenaltySearch,
        choose_alpha,
    )

    grip = info.config.tactile_inputs > N_CHANNELS
    values = tactile_inputs(data.pairs, train_rows, info.tactile_input, grip=grip)
    volume = data.pairs.volume_ml[train_rows]
    alpha, _ = choose_alpha(
        "poly2-ridge",
        values,
        volume,
        data.pairs.trial_id[train_rows],
        PenaltySearch(
            seed=stable_seed(spec.seed, spec.variant, "alpha"), max_volume_ml=info.max_volume_ml
        ),
    )
    z = normalise_tactile(values, info.tactile_mean, info.tactile_std)
    target = torch.as_tensor(volume / info.max_volume_ml, dtype=torch.float64)
    model.warm_start(z, target, alpha=alpha)


def _optimizer(
    model: VisuoTactileNet, preset: Preset, device: torch.device
) -> torch.optim.Optimizer:
    # the fused kernels update all 21M parameters in one pass: on 2 CPU cores AdamW's step
    # takes ~36 ms fused against ~180 ms per-tensor
    fused = device.type in ("cpu", "cuda")
    law = [] if model.tactile_reg is None else list(model.tactile_reg.parameters())
    law_ids = {id(p) for p in law}
    params: list[dict[str, Any]] = [
        {"params": [p for p in model.parameters() if id(p) not in law_ids], "lr_scale": 1.0}
    ]
    if law:
        params.append({"params": law, "lr_scale": preset.warm_lr_scale})
    if preset.optimizer == "sgd":
        return torch.optim.SGD(
            params,
            lr=preset.lr,
            momentum=preset.momentum,
            weight_decay=preset.weight_decay,
            fused=fused,
        )
    return torch.optim.AdamW(params, lr=preset.lr, weight_decay=preset.weight_decay, fused=fused)


def _shard(rows: np.ndarray, *, local_batch: int, ctx: DistContext) -> np.ndarray:
    """This process's rows; every process gets the same count, and no batch of one sample
    (BatchNorm cannot normalise it)."""
    per_rank = len(rows) // ctx.world_size
    if per_rank % local_batch == 1:
        per_rank -= 1
    return rows[: per_rank * ctx.world_size][ctx.rank :: ctx.world_size]


def predict_rows(
    model: VisuoTactileNet,
    info: ModelInfo,
    data: LoadedDataset,
    rows: np.ndarray,
    *,
    ctx: DistContext,
    batch_size: int,
    num_workers: int,
    heads: dict[str, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Predicted volumes (ml) of ``rows`` and whether each frame's 10 ml class is right (False
    for models without a class head), through the serving path
    (:func:`training.inference.forward_batch`: raw values, each trial's baseline and the grip
    force, as a replay feeds them). Under DDP each process predicts every ``world_size``-th row
    and all processes return every row's value.

    ``heads``, for a late-fused model: filled with each branch head's own volume (ml, not
    clipped) as ``"touch"`` and ``"image"``, from which :func:`training.held_out.fuse_late`
    makes the fused volume for a weight."""
    cfg = info.config
    rows = np.asarray(rows, dtype=np.int64)
    mine = np.arange(len(rows))[ctx.rank :: ctx.world_size]
    dataset = PairSet(
        data.pairs,
        rows[mine],
        input_size=info.input_size,
        stored_size=info.stored_size,
        with_images=cfg.uses_image,
        image_fit=info.image_fit,
        window_px=info.image_window_px,
    )
    grip = data.pairs.grip_force_n
    loader = make_loader(dataset, batch_size=batch_size, num_workers=num_workers)
    pred = np.zeros(len(rows))
    correct = np.zeros(len(rows))
    late = cfg.fusion == "late"
    head_ml = {k: np.zeros(len(rows)) for k in ("touch", "image")} if late else {}
    was_training = model.training
    model.eval()
    done = 0
    for images, tactile, _, label in loader:
        n = len(label)
        at = mine[done : done + n]
        out = forward_batch(
            model,
            info,
            images if cfg.uses_image else None,
            tactile,
            baseline_ut=dataset.baseline_ut[done : done + n],
            grip_force_n=None if grip is None else grip[rows[at]],
        )
        volumes = volumes_from_outputs(
            out, config=cfg, max_volume_ml=info.max_volume_ml, bin_width_ml=info.bin_width_ml
        )
        pred[at] = volumes.float().cpu().numpy()
        for key, values in head_ml.items():
            values[at] = out[f"volume_{key}"].float().cpu().numpy() * info.max_volume_ml
        if cfg.has_cls:
            correct[at] = (out["logits"].argmax(1).cpu() == label).numpy()
        done += n
    model.train(was_training)
    if ctx.world_size > 1:
        pred = np.asarray(ctx.all_sum(pred.tolist()))
        correct = np.asarray(ctx.all_sum(correct.tolist()))
        head_ml = {k: np.asarray(ctx.all_sum(v.tolist())) for k, v in head_ml.items()}
    if heads is not None:
        heads.update(head_ml)
    return pred, correct.astype(bool)


def error_sums(
    data: LoadedDataset, rows: np.ndarray, pred: np.ndarray, correct: np.ndarray
) -> ErrorSums:
    """Errors of :func:`predict_rows`' volumes ``pred`` (ml) and class hits ``correct`` on
    ``rows``."""
    sums = ErrorSums()
    sums.add(pred, data.pairs.volume_ml[rows], int(correct.sum()))
    return sums


def _resume(
    path: Path | None, signature: str, model: nn.Module, optimizer: torch.optim.Optimizer
) -> tuple[int, list[dict[str, Any]]]:
    if path is None or not path.exists():
        return 0, []
    state = load_train_state(path)
    if state.get("signature") != signature:
        raise CheckpointError(
            f"{path}: saved by a run with another configuration; remove it or use another --out"
        )
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    return int(state["epoch"]) + 1, list(state["history"])


def _train_step(
    net: nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: tuple[Tensor, Tensor, Tensor, Tensor],
    *,
    info: ModelInfo,
    spec: FitSpec,
    lr: float,
    tactile_stats: tuple[Tensor, Tensor],
) -> tuple[float, np.ndarray, np.ndarray]:
    """One optimizer step on a loader batch; returns (loss, predicted ml, true ml)."""
    cfg, preset, device = spec.config, spec.preset, spec.device
    images, tactile, volume, target = batch
    for group in optimizer.param_groups:
        group["lr"] = lr * group.get("lr_scale", 1.0)
    image = None
    if cfg.uses_image:
        image = normalise_images(
            images.to(device, non_blocking=True), channels_last=info.channels_last
        )
    tac = normalise_tactile(tactile.to(device), *tactile_stats) if cfg.uses_tactile else None
    with autocast_context(device, enabled=spec.autocast):
        out = net(image, tac)
    loss, _ = task_loss(
        out,
        volume_norm=volume.to(device) / info.max_volume_ml,
        label=target.to(device),
        config=cfg,
        lambda_cls=preset.lambda_cls,
        lambda_reg=preset.lambda_reg,
    )
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    with torch.no_grad():
        pred = volumes_from_outputs(
            out, config=cfg, max_volume_ml=info.max_volume_ml, bin_width_ml=info.bin_width_ml
        )
    return float(loss.detach()), pred.float().cpu().numpy(), volume.numpy()


def crop_offsets(rng: np.random.Generator, n: int, margin: int, mode: str) -> np.ndarray:
    """``(n, 2)`` training crop offsets (top, left) in ``[0, margin]`` (``2 shift`` for a
    window model): drawn from ``rng``, or
    for ``centre`` the evaluation crop's ``margin // 2`` (drawn all the same, so that the rest
    of the epoch's plan does not change with the mode)."""
    offsets = rng.integers(0, margin + 1, size=(n, 2))
    if mode == "centre":
        offsets[:] = margin // 2
    return offsets


def _epoch_loader(
    data: LoadedDataset,
    groups: list[np.ndarray],
    *,
    info: ModelInfo,
    spec: FitSpec,
    ctx: DistContext,
    rng: np.random.Generator,
) -> DataLoader[tuple[Tensor, Tensor, Tensor, Tensor]]:
    """This process's batches of one epoch: frames drawn per trial, shuffled, crop offsets
    drawn, all from ``rng``, then dealt out over the DDP processes."""
    # subsampling saves image decoding and ResNet steps; a tactile-only model costs nothing
    # per frame, so it sees every frame
    frames = spec.preset.frames_per_trial if spec.config.uses_image else None
    rows = epoch_rows(groups, frames_per_trial=frames, rng=rng)
    pad = spec.preset.crop_pad_px
    shift, p = 0, spec.preset
    if info.image_window_px is None or p.image_window is None:
        margin = info.resize_size - info.input_size + 2 * pad
    else:
        shift = window_px_for(p.image_window, info.stored_size, p.window_shift)[1]
        margin = 2 * shift
    offsets = crop_offsets(rng, len(rows), margin, spec.preset.train_crop)
    jitter = spec.preset.photometric_jitter
    gains = None
    if jitter > 0 and spec.config.uses_image:
        exposure = rng.uniform(1 - jitter, 1 + jitter, size=(len(rows), 1))
        gains = exposure * rng.uniform(1 - jitter / 2, 1 + jitter / 2, size=(len(rows), 3))
    local_batch = spec.preset.batch_size // ctx.world_size
    mine = _shard(np.arange(len(rows)), local_batch=local_batch, ctx=ctx)
    return make_loader(
        PairSet(
            data.pairs,
            rows[mine],
            input_size=info.input_size,
            stored_size=info.stored_size,
            with_images=spec.config.uses_image,
            offsets=offsets[mine],
            pad=pad,
            image_fit=info.image_fit,
            tactile_input=info.tactile_input,
            grip=spec.config.tactile_inputs > N_CHANNELS,
            gains=None if gains is None else gains[mine],
            window_px=info.image_window_px,
            shift=shift,
        ),
        batch_size=local_batch,
        num_workers=spec.num_workers,
    )


def fit(
    data: LoadedDataset,
    train_rows: np.ndarray,
    val_rows: np.ndarray | None,
    *,
    spec: FitSpec,
    label: str,
    ctx: DistContext,
    state_path: Path | None = None,
    signature: str = "",
    on_epoch_end: Callable[[int], None] | None = None,
    job: JobProgress | None = None,
) -> tuple[VisuoTactileNet, ModelInfo, list[dict[str, Any]]]:
    """Train one model on ``train_rows``; evaluate on ``val_rows`` after every epoch if given.

    Returns the trained model (eval mode), its :class:`ModelInfo` (tactile statistics from
    ``train_rows`` only) and the per-epoch history. ``label`` names the model in progress lines
    and salts its seeds (e.g. ``fused-multi fold 1``). ``job`` counts the epochs in the ETA of
    the whole run (epochs a resumed state already holds count as done).
    """
    preset, cfg, device = spec.preset, spec.config, spec.device
    info = make_info(data, train_rows, spec)
    torch.manual_seed(stable_seed(spec.seed, label, "init"))
    model = build_model(cfg)
    if spec.parent is not None:
        start_from(model, spec.parent, info)
        fit_skin_map(model, data, train_rows, info=info, preset=preset)
        freeze_touch(model)
    else:
        if spec.pretrained is not None and cfg.uses_image:
            load_pretrained(model, spec.pretrained)
        if cfg.uses_tactile and cfg.tactile_branch == "poly2":
            _warm_start(model, data, train_rows, info=info, spec=spec)
    model.to(device)
    if info.channels_last:
        model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    optimizer = _optimizer(model, preset, device)
    start, history = _resume(state_path, signature, model, optimizer)
    kind = model_kind(cfg.modality)
    if job is not None:
        job.skip(kind, start)
    net = wrap(model, ctx, device)
    groups = data.rows_by_trial(train_rows)
    val = (
        None
        if val_rows is None
        else spaced_rows(
            data.rows_by_trial(val_rows), frames_per_trial=preset.eval_frames_per_trial
        )
    )
    t_mean = torch.tensor(info.tactile_mean, device=device)
    t_std = torch.tensor(info.tactile_std, device=device)
    local_batch = preset.batch_size // ctx.world_size
    last_save = time.perf_counter()
    for epoch in range(start, preset.epochs):
        t0 = time.perf_counter()
        rng = np.random.default_rng([spec.seed, stable_seed(label), epoch])
        loader = _epoch_loader(data, groups, info=info, spec=spec, ctx=ctx, rng=rng)
        bar = EpochProgress(
            f"{label} epoch {epoch + 1}/{preset.epochs}",
            len(loader),
            unit="img" if cfg.uses_image else "pairs",
            job=job,
            kind=kind,
            enabled=spec.show_progress and ctx.is_main,
        )
        model.train()
        loss_sum, sums = 0.0, ErrorSums()
        for step, batch in enumerate(loader, 1):
            lr = preset.lr_at(epoch, step / len(loader))
            loss, pred, volume = _train_step(
                net, optimizer, batch, info=info, spec=spec, lr=lr, tactile_stats=(t_mean, t_std)
            )
            loss_sum += loss * len(volume)
            sums.add(pred, volume)
            bar.update(
                step, loss=loss_sum / sums.n, mae_ml=sums.mae, samples=int(sums.n) * ctx.world_size
            )
        loss_sum, *rest = ctx.all_sum([loss_sum, *sums.as_list()])
        sums = ErrorSums.from_list(rest)
        record: dict[str, Any] = {
            "epoch": epoch,
            "lr": preset.lr_at(epoch, 1.0),
            "train_loss": loss_sum / max(sums.n, 1),
            "train_mae_ml": sums.mae,
            "train_images": int(sums.n),
            "train_seconds": time.perf_counter() - t0,
            "val_mae_ml": None,
        }
        if val is not None:
            pred, correct = predict_rows(
                model,
                info,
                data,
                val,
                ctx=ctx,
                batch_size=local_batch,
                num_workers=spec.num_workers,
            )
            record["val_mae_ml"] = error_sums(data, val, pred, correct).mae
        record["seconds"] = time.perf_counter() - t0
        history.append(record)
        check_in_sync(model, ctx)
        # after the last epoch the caller records the finished model at once
        due = time.perf_counter() - last_save >= spec.state_every_s and epoch + 1 < preset.epochs
        if state_path is not None and ctx.is_main and due:
            last_save = time.perf_counter()
            save_train_state(
                state_path,
                {
                    "signature": signature,
                    "epoch": epoch,
                    "model": model.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "history": history,
                },
            )
        ctx.barrier()
        extra = (
            "" if record["val_mae_ml"] is None else f"held-out mae {record['val_mae_ml']:.2f} ml"
        )
        if job is not None:
            job.epoch_done(kind, record["seconds"])
        bar.close(loss=record["train_loss"], mae_ml=sums.mae, samples=int(sums.n), extra=extra)
        if on_epoch_end is not None:
            on_epoch_end(epoch)
    return model.eval(), info, history
