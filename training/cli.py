"""``vt-train DATASET --out RUN``: train and cross-validate the visuo-tactile model's variants.

Bad input (a missing dataset, a foreign manifest, a RUN holding another run, an impossible
option) ends with one line on stderr and exit code 2. Interrupted with Ctrl-C, it says how to
resume (rerun the same command) and exits 130. Under ``torchrun`` it trains data-parallel
(see :mod:`training.ddp`).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, NoReturn

import torch

from labeling.contract import MANIFEST_NAME, read_manifest
from schemas.errors import ConfigError, DatasetError, VtError
from training import ddp
from training.data import baseline_refusal, manifest_trials_without_baseline
from training.experiment import ExperimentPlan, run_experiment
from training.folds import SPLITS
from training.model import MODALITIES, TASKS
from training.preprocess import TACTILE_INPUTS
from training.presets import get_preset

PROG = "vt-train"
TACTILE_CHOICES = (*TACTILE_INPUTS, "all")
"""``--tactile``: ``tared`` (the default), ``raw`` (the paper's input), or ``all`` (both, as
separate variants: ``tactile-multi`` tared, ``tactile-multi-raw`` raw)."""
_PLAN_TAKES_TACTILE = "tactile_inputs" in {f.name for f in fields(ExperimentPlan)}
"""Whether the experiment trains the tactile input it is given (else only the raw input)."""


@dataclass(frozen=True, slots=True)
class TrainConfig:
    """Every ``vt-train`` option, validated by :meth:`resolve`."""

    dataset: Path
    """A ``vt-label`` output folder (manifest.json + trials/)."""
    out: Path
    """The run folder; created, or resumed if it holds this same run."""
    preset: str = "cpu"
    """``paper`` (Zhu et al., needs a GPU) or ``cpu`` (the demo-sized preset)."""
    modality: str = "all"
    """vision, tactile, fused, or all three."""
    task: str = "all"
    """cls, reg, multi, or all three."""
    folds: int = 3
    """K of the K-fold cross-validation (>= 2)."""
    split: str = "grouped"
    """grouped (whole trials per fold) or random (per sample, leaks; for comparison)."""
    epochs: int | None = None
    """Overrides the preset's epoch count (recorded as a difference from the paper)."""
    pretrained: Path | None = None
    """ImageNet ResNet-34 state dict in torchvision naming (.pth or .safetensors)."""
    device: str = "auto"
    """auto (CUDA if available), cpu, or cuda."""
    seed: int = 0
    workers: int | None = None
    """DataLoader worker processes; default: the preset's."""
    final: bool = True
    """Train one model per variant on all data after cross-validation."""
    threads: int | None = None
    """torch intra-op threads; default: the cores the load average leaves idle, chosen once
    and recorded (results depend on it; see ``training.experiment._choose_threads``)."""
    tactile: str | None = None
    """The tactile input of the models that use the skin: ``tared`` (minus each trial's
    pre-contact baseline; the default), ``raw`` (as logged, the paper) or ``all`` (both)."""

    def tactile_inputs(self, modalities: tuple[str, ...]) -> tuple[str, ...]:
        """The tactile inputs to train, checked against the dataset's baselines (tared first)."""
        value = "tared" if self.tactile is None else self.tactile
        if value not in TACTILE_CHOICES:
            raise ConfigError(f"--tactile {value!r}: choose one of {', '.join(TACTILE_CHOICES)}")
        modes = ("tared", "raw") if value == "all" else (value,)
        if not _PLAN_TAKES_TACTILE:
            if self.tactile is not None and modes != ("raw",):
                raise ConfigError(
                    f"--tactile {value}: this vt-train trains the raw tactile input only; "
                    "use --tactile raw"
                )
            return ("raw",)
        if "tared" in modes and any(m != "vision" for m in modalities):
            _check_baselines(self.dataset)
        return modes

    def resolve(self, ctx: ddp.DistContext) -> ExperimentPlan:
        def pick(value: str, choices: tuple[str, ...], flag: str) -> tuple[str, ...]:
            if value == "all":
                return choices
            if value not in choices:
                raise ConfigError(f"{flag} {value!r}: choose one of {', '.join(choices)} or all")
            return (value,)

        if self.split not in SPLITS:
            raise ConfigError(f"--split {self.split!r}: choose one of {', '.join(SPLITS)}")
        if self.folds < 2:
            raise ConfigError(f"--folds {self.folds}: cross-validation needs at least 2 folds")
        if self.workers is not None and self.workers < 0:
            raise ConfigError(f"--workers {self.workers}: must be 0 or more")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"--threads {self.threads}: must be 1 or more")
        preset = get_preset(self.preset, epochs=self.epochs)
        if preset.batch_size % ctx.world_size:
            raise ConfigError(
                f"batch {preset.batch_size} does not split over {ctx.world_size} processes; "
                "use a process count that divides it"
            )
        if self.pretrained is not None and not self.pretrained.is_file():
            raise ConfigError(f"--pretrained {self.pretrained}: no such file")
        modalities = pick(self.modality, MODALITIES, "--modality")
        tactile = self.tactile_inputs(modalities)
        extra: dict[str, Any] = {"tactile_inputs": tactile} if _PLAN_TAKES_TACTILE else {}
        return ExperimentPlan(
            dataset=self.dataset,
            out=self.out,
            preset=preset,
            modalities=modalities,  # type: ignore[arg-type]
            tasks=pick(self.task, TASKS, "--task"),  # type: ignore[arg-type]
            folds=self.folds,
            split=self.split,
            seed=self.seed,
            device=_device(self.device, ctx),
            pretrained=self.pretrained,
            num_workers=preset.num_workers if self.workers is None else self.workers,
            final_models=self.final,
            threads=self.threads,
            **extra,
        )


def _check_baselines(dataset: Path) -> None:
    """Refuse the tared input, before anything is loaded or written, on a dataset whose
    trials lack a pre-contact baseline (one line naming how many). A dataset folder without a
    manifest is left to the loader's own message."""
    if not (Path(dataset) / MANIFEST_NAME).is_file():
        return
    manifest = read_manifest(dataset)
    missing = manifest_trials_without_baseline(manifest)
    if missing:
        n_trials = sum(1 for e in manifest.trials if e.n_pairs > 0)
        raise DatasetError(f"{dataset}: {baseline_refusal(len(missing), n_trials, missing[0])}")


def _device(name: str, ctx: ddp.DistContext) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError("--device cuda: no CUDA device is available (use --device cpu)")
        return torch.device("cuda", ctx.local_rank % torch.cuda.device_count())
    if name == "cpu":
        return torch.device("cpu")
    raise ConfigError(f"--device {name!r}: choose auto, cpu or cuda")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{PROG}: error: {message} (see {PROG} --help)\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Train and cross-validate the visuo-tactile volume model.")
    p.add_argument("dataset", type=Path, metavar="DATASET", help="vt-label output folder")
    p.add_argument(
        "--out", type=Path, required=True, metavar="RUN", help="run folder (created, or resumed)"
    )
    p.add_argument("--preset", default="cpu", help="paper, cpu (default) or a preset .toml file")
    p.add_argument("--modality", default="all", help="vision|tactile|fused|all (default all)")
    p.add_argument("--task", default="all", help="cls|reg|multi|all (default all)")
    p.add_argument("--folds", type=int, default=3, metavar="K", help="K-fold CV (default 3)")
    p.add_argument("--split", default="grouped", help="grouped (default) or random")
    p.add_argument(
        "--epochs", type=int, default=None, metavar="N", help="override the preset's epochs"
    )
    p.add_argument(
        "--pretrained",
        type=Path,
        default=None,
        metavar="PATH",
        help="ImageNet resnet34 state dict (torchvision naming)",
    )
    p.add_argument("--device", default="auto", help="auto|cpu|cuda (default auto)")
    p.add_argument("--seed", type=int, default=0, help="default 0")
    p.add_argument("--workers", type=int, default=None, metavar="N", help="DataLoader workers")
    p.add_argument(
        "--no-final", dest="final", action="store_false", help="skip the all-data models"
    )
    p.add_argument(
        "--tactile",
        default=None,
        metavar="raw|tared|all",
        help="tactile input: tared (minus the grasp's pre-contact baseline; default), raw (as "
        "logged, the paper) or all (both, as separate variants: tactile-multi, tactile-multi-raw)",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        metavar="N",
        help="torch intra-op threads (default: the idle cores, chosen once)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:  # usage errors (exit 2, one line) and --help (exit 0)
        return exc.code if isinstance(exc.code, int) else 2
    cfg = TrainConfig(**vars(args))
    ctx = ddp.from_env()
    try:
        plan = cfg.resolve(ctx)
        ctx = ddp.init(ctx, plan.device)
        try:
            results = run_experiment(plan, ctx)
        finally:
            ddp.shutdown(ctx)
    except VtError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"{PROG}: interrupted; run the same command again to resume from the last epoch",
            file=sys.stderr,
        )
        return 130
    if ctx.is_main:
        print(f"{PROG}: {len(results)} variants, table in {plan.out / 'table.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
