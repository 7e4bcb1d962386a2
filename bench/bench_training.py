"""Training throughput: the model's images/s against the input pipeline's images/s alone.

For each preset (``cpu`` and ``paper`` by default), on the same dataset and in the same run:

- loader alone: the training ``DataLoader`` (JPEG decode, resize, random crop, uint8 batches,
  the preset's worker count, and 0 workers) iterated without a model;
- model alone: the training step (normalise on the device, forward, 1 * CE + 100 * MSE,
  backward, optimizer step) of the fused multi-task model on batches already in memory, in
  the preset's precision and memory layout, plus fp32 for comparison;
- together: the same step fed by the loader, as ``vt-train`` runs it (and with 0 workers);
- evaluation: the serving path (:func:`training.inference.forward_batch`) on loaded batches.

Target: loader alone >= 3x the model's consumption, and "together" within a few percent of
"model alone" (the loader never the bottleneck). Run:
``.venv/bin/python bench/bench_training.py`` (about a minute on 2 cores); ``--dataset DIR`` uses
a real ``vt-label`` output instead of the synthetic 256 x 256 one; ``--json FILE`` writes the
figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from schemas.metadata import MAX_VOLUME_ML

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the contract-following dataset factory: tests.support

from tests.support.training import write_dataset  # noqa: E402
from training.data import LoadedDataset, load_dataset  # noqa: E402
from training.inference import autocast_context, forward_batch, volumes_from_outputs  # noqa: E402
from training.loader import PairSet, epoch_rows, make_loader  # noqa: E402
from training.losses import task_loss  # noqa: E402
from training.model import ModelConfig, build_model  # noqa: E402
from training.preprocess import normalise_images, normalise_tactile  # noqa: E402
from training.presets import Preset, get_preset  # noqa: E402
from training.train import FitSpec, make_info  # noqa: E402


def _loader(
    data: LoadedDataset, preset: Preset, *, workers: int, n_images: int, seed: int = 0
) -> Any:
    rng = np.random.default_rng(seed)
    rows = epoch_rows(data.rows_by_trial(), frames_per_trial=None, rng=rng)
    rows = np.resize(rows, n_images)
    margin = round(preset.input_size * 256 / 224) - preset.input_size
    offsets = rng.integers(0, margin + 1, size=(len(rows), 2))
    ds = PairSet(
        data.pairs,
        rows,
        input_size=preset.input_size,
        stored_size=tuple(data.manifest.image_size),  # type: ignore[arg-type]
        with_images=True,
        offsets=offsets,
        image_fit=data.manifest.image_fit,
    )
    return make_loader(ds, batch_size=preset.batch_size, num_workers=workers)


def loader_rate(data: LoadedDataset, preset: Preset, *, workers: int, n_images: int) -> float:
    t0 = time.perf_counter()
    n = 0
    for images, *_ in _loader(data, preset, workers=workers, n_images=n_images):
        n += len(images)
    return n / (time.perf_counter() - t0)


class _Step:
    """The training step of vt-train (training/train.py) on one model."""

    def __init__(self, data: LoadedDataset, preset: Preset, *, autocast: bool) -> None:
        cfg = ModelConfig("fused", "multi", data.manifest.n_classes)
        spec = FitSpec("fused-multi", cfg, preset, 0, torch.device("cpu"), autocast)
        self.info = make_info(data, np.arange(len(data.pairs)), spec)
        self.preset, self.cfg, self.autocast = preset, cfg, autocast
        torch.manual_seed(0)
        self.model = build_model(cfg)
        if self.info.channels_last:
            self.model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=preset.lr)
        self.mean = torch.tensor(self.info.tactile_mean)
        self.std = torch.tensor(self.info.tactile_std)

    def __call__(
        self, images: torch.Tensor, tactile: torch.Tensor, volume: torch.Tensor, label: torch.Tensor
    ) -> None:
        self.model.train()
        image = normalise_images(images, channels_last=self.info.channels_last)
        tac = normalise_tactile(tactile, self.mean, self.std)
        with autocast_context(torch.device("cpu"), enabled=self.autocast):
            out = self.model(image, tac)
        loss, _ = task_loss(
            out,
            volume_norm=volume / MAX_VOLUME_ML,
            label=label,
            config=self.cfg,
            lambda_cls=1.0,
            lambda_reg=100.0,
        )
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        with torch.no_grad():
            volumes_from_outputs(
                out, config=self.cfg, max_volume_ml=MAX_VOLUME_ML, bin_width_ml=10.0
            )

    def evaluate(self, images: torch.Tensor, tactile: torch.Tensor) -> None:
        self.model.eval()
        forward_batch(self.model, self.info, images, tactile)


def _fed_rate(
    step: _Step, data: LoadedDataset, preset: Preset, *, workers: int, n_images: int, seed: int = 1
) -> float:
    """Images/s of training steps fed by the loader with ``workers`` processes."""
    t0 = time.perf_counter()
    n = 0
    for b in _loader(data, preset, workers=workers, n_images=n_images, seed=seed):
        step(*b)
        n += len(b[0])
    return n / (time.perf_counter() - t0)


def model_rates(
    data: LoadedDataset, preset: Preset, *, autocast: bool, steps: int, workers: int
) -> dict[str, float]:
    step = _Step(data, preset, autocast=autocast)
    batches = list(_loader(data, preset, workers=0, n_images=preset.batch_size * 2))
    for b in batches:  # warm-up: allocator, oneDNN kernels
        step(*b)
    t0 = time.perf_counter()
    for i in range(steps):
        step(*batches[i % len(batches)])
    alone = steps * preset.batch_size / (time.perf_counter() - t0)
    together = _fed_rate(step, data, preset, workers=workers, n_images=steps * preset.batch_size)
    together_0 = _fed_rate(
        step, data, preset, workers=0, n_images=steps * preset.batch_size, seed=2
    )
    t0 = time.perf_counter()
    with torch.inference_mode():
        for i in range(steps):
            step.evaluate(batches[i % len(batches)][0], batches[i % len(batches)][1])
    evaluation = steps * preset.batch_size / (time.perf_counter() - t0)
    return {
        "model_alone": alone,
        "together": together,
        "together_0_workers": together_0,
        "evaluate": evaluation,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", type=Path, default=None)
    p.add_argument("--presets", default="cpu,paper")
    p.add_argument("--steps", type=int, default=6, help="timed training steps per measurement")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    cv2.setNumThreads(1)  # as vt-train does (training/experiment.py)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.dataset or write_dataset(
            Path(tmp) / "ds", n_trials=20, pairs_per_trial=16, image_size=256
        )
        data = load_dataset(root)
        print(
            f"dataset: {len(data.pairs)} pairs, stored {tuple(data.manifest.image_size)} px; torch threads {torch.get_num_threads()}"
        )
        results: dict[str, Any] = {
            "threads": torch.get_num_threads(),
            "pairs": len(data.pairs),
            "presets": {},
        }
        for name in args.presets.split(","):
            preset = get_preset(name)
            n_img = max(8 * preset.batch_size, 256)
            row: dict[str, Any] = {
                "input_size": preset.input_size,
                "workers": preset.num_workers,
                "loader_0_workers": loader_rate(data, preset, workers=0, n_images=n_img),
                "loader_preset_workers": loader_rate(
                    data, preset, workers=preset.num_workers, n_images=n_img
                ),
            }
            steps = args.steps if preset.input_size <= 128 else max(2, args.steps // 3)
            autocast = preset.bf16_cpu
            row["autocast_bf16"] = autocast
            row.update(
                model_rates(
                    data, preset, autocast=autocast, steps=steps, workers=preset.num_workers
                )
            )
            if autocast:
                fp32 = model_rates(
                    data, replace(preset, bf16_cpu=False), autocast=False, steps=steps, workers=0
                )
                row["model_alone_fp32"] = fp32["model_alone"]
            row["loader_over_model"] = row["loader_preset_workers"] / row["model_alone"]
            row["together_over_alone"] = row["together"] / row["model_alone"]
            results["presets"][name] = row
            print(
                f"\npreset {name}: {preset.input_size} px, batch {preset.batch_size}, bf16 {autocast}, {preset.num_workers} workers"
            )
            print(f"  loader alone, 0 workers        {row['loader_0_workers']:8.1f} img/s")
            if preset.num_workers:
                print(
                    f"  loader alone, {preset.num_workers} workers        {row['loader_preset_workers']:8.1f} img/s"
                )
            print(f"  training step alone            {row['model_alone']:8.1f} img/s")
            if "model_alone_fp32" in row:
                print(f"  training step alone, fp32      {row['model_alone_fp32']:8.1f} img/s")
            print(f"  step fed by the loader         {row['together']:8.1f} img/s")
            if preset.num_workers:
                print(f"  step fed, 0 workers            {row['together_0_workers']:8.1f} img/s")
            print(f"  evaluation (serving path)      {row['evaluate']:8.1f} img/s")
            verdict = "ok" if row["loader_over_model"] >= 3 else "BELOW TARGET"
            print(
                f"  loader / model = {row['loader_over_model']:.1f}x (target >= 3x: {verdict}); together / alone = {row['together_over_alone']:.2f}"
            )
        if args.json:
            args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
