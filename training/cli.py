"""``vt-train DATASET --out RUN``: train and cross-validate the visuo-tactile model's variants.

Bad input (a missing dataset, a foreign manifest, a RUN holding another run, an impossible
option) ends with one line on stderr and exit code 2. Interrupted with Ctrl-C, it says how to
resume (rerun the same command) and exits 130. Under ``torchrun`` it trains data-parallel
(see :mod:`training.ddp`).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from schemas.cli import ArgumentParser, add_options, option_values, run
from schemas.errors import ConfigError, DatasetError
from schemas.settings import setting
from training.variants import MODALITIES, TASKS

if TYPE_CHECKING:  # torch and the trainer load after the options are parsed: --help is instant
    import torch

    from training import ddp
    from training.experiment import ExperimentPlan
    from training.finetune import Parent

PROG = "vt-train"
INTERRUPTED = "interrupted; run the same command again to resume from the last epoch"


def tactile_choices() -> tuple[str, ...]:
    """``--tactile``: ``tared`` (the default), ``raw`` (the paper's input), or ``all`` (both, as
    separate variants: ``tactile-multi`` tared, ``tactile-multi-raw`` raw)."""
    from training.preprocess import TACTILE_INPUTS

    return (*TACTILE_INPUTS, "all")


def _plan_takes_tactile() -> bool:
    """Whether the experiment trains the tactile input it is given (else only the raw input)."""
    from training.experiment import ExperimentPlan

    return "tactile_inputs" in {f.name for f in fields(ExperimentPlan)}


@dataclass(frozen=True, slots=True)
class TrainConfig:
    """Every ``vt-train`` option (one per field, generated), validated by :meth:`resolve`."""

    dataset: Path = setting(option="", metavar="DATASET", help="vt-label output folder")
    """A ``vt-label`` output folder (manifest.json + trials/)."""
    out: Path = setting(metavar="RUN", help="run folder (created, or resumed)")
    """The run folder; created, or resumed if it holds this same run."""
    preset: str = setting("cpu", help="paper, cpu or a preset .toml file")
    """``paper`` (Zhu et al., needs a GPU) or ``cpu`` (the demo-sized preset)."""
    modality: str = setting(
        "all", choices=(*MODALITIES, "all"), help="what the models read (all: each of the three)"
    )
    """vision, tactile, fused, or all three. Under the preset's ``fusion = "separate"`` (the
    ``cpu`` preset) a fused regression or multi-task model is made of the vision-only and
    tactile-only models of its task, which ``fused`` then trains too (rows of the table)."""
    task: str = setting(
        "all",
        choices=(*TASKS, "all"),
        help="classification, regression or multi-task heads (all: each of the three)",
    )
    """cls, reg, multi, or all three."""
    folds: int = setting(3, metavar="K", help="K-fold cross-validation (K >= 2)")
    """K of the K-fold cross-validation (>= 2)."""
    split: str = setting("grouped", help="grouped (whole trials per fold) or random (leaks)")
    """grouped (whole trials per fold) or random (per sample, leaks; for comparison)."""
    epochs: int | None = setting(
        None, metavar="N", help="override the preset's epochs (default: the preset's)"
    )
    """Overrides the preset's epoch count (recorded as a difference from the paper)."""
    pretrained: Path | None = setting(
        None, metavar="PATH", help="ImageNet resnet34 state dict (torchvision naming)"
    )
    """ImageNet ResNet-34 state dict in torchvision naming (.pth or .safetensors)."""
    device: str = setting(
        "auto", choices=("auto", "cpu", "cuda"), help="auto: CUDA when present, else the CPU"
    )
    """auto (CUDA if available), cpu, or cuda."""
    seed: int = setting(
        0, metavar="SEED", help="seed of the folds, the initial weights and the batches"
    )
    fold_seed: int | None = setting(
        None,
        metavar="SEED",
        low=0,
        help="seed of the folds alone (default: --seed): other training seeds on the same folds",
    )
    """The folds' seed, when it differs from the training's (``--seed``)."""
    train_also: tuple[Path, ...] = setting(
        (),
        metavar="DATASET",
        help="a vt-label dataset to train on in every fold, never held out; once per dataset "
        "(default: none)",
    )
    """Datasets whose pairs join the training side of every fold and the all-data models,
    never the held-out side: fills, say, for a table of static grasps. Their labelling must be
    the evaluated dataset's, and no trial may be in two of them."""
    workers: int | None = setting(
        None,
        flags=("-j",),
        metavar="N",
        help="worker processes that load batches, DataLoader workers (default: the preset's)",
    )
    """DataLoader worker processes; default: the preset's. ``-j/--jobs``, as vt-label's count of
    worker processes (``--workers`` still parses)."""
    final: bool = setting(True, option="--no-final", help="skip the all-data models")
    """Train one model per variant on all data after cross-validation."""
    threads: int | None = setting(
        None,
        metavar="N",
        help="torch intra-op threads; not torch's one per core, as two threads on a core that "
        "other work uses wait on each other (default: the idle cores, chosen once and recorded)",
    )
    """torch intra-op threads; default: the cores the load average leaves idle, chosen once
    and recorded (results depend on it; see ``training.experiment._choose_threads``)."""
    finetune: Path | None = setting(
        None,
        metavar="CKPT",
        help="adapt this checkpoint to DATASET's skin or rig: its variant only, started from its "
        "weights (default: train from scratch)",
    )
    """A checkpoint to fine-tune on DATASET (:mod:`training.finetune`): the run trains and
    cross-validates that checkpoint's variant only, each model starting from its weights; its
    modality, task and tactile input are the checkpoint's."""
    tactile: str | None = setting(
        None,
        metavar="raw|tared|all",
        help="tactile input: tared (minus the grasp's pre-contact baseline), raw (as logged, the "
        "paper) or all (both, as separate variants: tactile-multi, tactile-multi-raw) "
        "(default: tared)",
    )
    """The tactile input of the models that use the skin: ``tared`` (minus each trial's
    pre-contact baseline; the default), ``raw`` (as logged, the paper) or ``all`` (both)."""

    def tactile_inputs(self, modalities: tuple[str, ...]) -> tuple[str, ...]:
        """The tactile inputs to train, checked against the dataset's baselines (tared first)."""
        value = "tared" if self.tactile is None else self.tactile
        choices = tactile_choices()
        if value not in choices:
            raise ConfigError(f"--tactile {value!r}: choose one of {', '.join(choices)}")
        modes = ("tared", "raw") if value == "all" else (value,)
        if not _plan_takes_tactile():
            if self.tactile is not None and modes != ("raw",):
                raise ConfigError(
                    f"--tactile {value}: this vt-train trains the raw tactile input only; "
                    "use --tactile raw"
                )
            return ("raw",)
        if "tared" in modes and any(m != "vision" for m in modalities):
            for dataset in (self.dataset, *self.train_also):
                _check_baselines(dataset)
        return modes

    def _parent(self) -> Parent:
        """The ``--finetune`` checkpoint, checked against ``--modality`` and ``--task``."""
        from training.finetune import Parent

        assert self.finetune is not None
        parent = Parent.read(self.finetune)
        c = parent.info.config
        for flag, asked, own in (
            ("--modality", self.modality, c.modality),
            ("--task", self.task, c.task),
        ):
            if asked not in ("all", own):
                raise ConfigError(
                    f"{flag} {asked}: --finetune {self.finetune} is a {parent.info.variant} "
                    f"model; fine-tuning keeps its variant (leave {flag} out)"
                )
        if self.tactile is not None and self.tactile != parent.info.tactile_input:
            raise ConfigError(
                f"--tactile {self.tactile}: --finetune {self.finetune} reads the "
                f"{parent.info.tactile_input} input; fine-tuning keeps it (leave --tactile out)"
            )
        return parent

    def resolve(self, ctx: ddp.DistContext) -> ExperimentPlan:
        from training.experiment import ExperimentPlan
        from training.finetune import finetune_preset
        from training.folds import SPLITS
        from training.model import MODALITIES, TASKS
        from training.presets import get_preset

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
            raise ConfigError(f"--jobs {self.workers}: must be 0 or more")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"--threads {self.threads}: must be 1 or more")
        preset = get_preset(self.preset, epochs=None if self.finetune else self.epochs)
        parent = None if self.finetune is None else self._parent()
        if parent is not None:
            preset = finetune_preset(preset, parent.info.config.modality, epochs=self.epochs)
        if preset.batch_size % ctx.world_size:
            raise ConfigError(
                f"batch {preset.batch_size} does not split over {ctx.world_size} processes; "
                "use a process count that divides it"
            )
        if self.pretrained is not None and not self.pretrained.is_file():
            raise ConfigError(f"--pretrained {self.pretrained}: no such file")
        modalities = pick(self.modality, MODALITIES, "--modality")
        tasks = pick(self.task, TASKS, "--task")
        if parent is None:
            tactile = self.tactile_inputs(modalities)
        else:
            modalities, tasks = (parent.info.config.modality,), (parent.info.config.task,)
            tactile = (parent.info.tactile_input,)
            if parent.info.tactile_input == "tared" and parent.info.config.uses_tactile:
                _check_baselines(self.dataset)
        if any(m != "tactile" for m in modalities):
            for dataset in (self.dataset, *self.train_also):
                _check_images(dataset)
        extra: dict[str, Any] = {"tactile_inputs": tactile} if _plan_takes_tactile() else {}
        if parent is not None:
            extra["finetune"] = parent
        return ExperimentPlan(
            dataset=self.dataset,
            out=self.out,
            preset=preset,
            modalities=modalities,  # type: ignore[arg-type]
            tasks=tasks,  # type: ignore[arg-type]
            folds=self.folds,
            split=self.split,
            seed=self.seed,
            device=_device(self.device, ctx),
            pretrained=self.pretrained,
            num_workers=preset.num_workers if self.workers is None else self.workers,
            final_models=self.final,
            threads=self.threads,
            fold_seed=self.fold_seed,
            train_also=self.train_also,
            **extra,
        )


def _check_baselines(dataset: Path) -> None:
    """Refuse the tared input, before anything is loaded or written, on a dataset whose
    trials lack a pre-contact baseline (one line naming how many). A dataset folder without a
    manifest is left to the loader's own message."""
    from labeling.contract import MANIFEST_NAME, read_manifest
    from training.data import baseline_refusal, manifest_trials_without_baseline

    if not (Path(dataset) / MANIFEST_NAME).is_file():
        return
    manifest = read_manifest(dataset)
    missing = manifest_trials_without_baseline(manifest)
    if missing:
        n_trials = sum(1 for e in manifest.trials if e.n_pairs > 0)
        raise DatasetError(f"{dataset}: {baseline_refusal(len(missing), n_trials, missing[0])}")


def _check_images(dataset: Path) -> None:
    """Refuse the models that read the camera, before anything is loaded or written, on a
    dataset with rows without an image (trials recorded without a camera; one line naming how
    many). A dataset folder without a manifest is left to the loader's own message."""
    from labeling.contract import MANIFEST_NAME, read_manifest

    if not (Path(dataset) / MANIFEST_NAME).is_file():
        return
    manifest = read_manifest(dataset)
    missing = manifest.trials_without_images
    if missing:
        raise DatasetError(
            f"{dataset}: {len(missing)} of {len(manifest.trials)} trials have no images (first: "
            f"{missing[0]}; recorded without a camera): vision and fused models read the camera; "
            "train with --modality tactile"
        )


def _device(name: str, ctx: ddp.DistContext) -> torch.device:
    import torch

    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError("--device cuda: no CUDA device is available (use --device cpu)")
        return torch.device("cuda", ctx.local_rank % torch.cuda.device_count())
    if name == "cpu":
        return torch.device("cpu")
    raise ConfigError(f"--device {name!r}: choose auto, cpu or cuda")


def train_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog=PROG,
        description="Train and cross-validate the visuo-tactile volume model.",
        quiet_help="no progress lines (epoch bars, reference scores): only errors and the result",
        verbose_help="also print the plan first: device, folds, preset, variants",
    )
    add_options(p, TrainConfig)
    return p


def preset_change_of(argv: Sequence[str], *, cwd: Path | None = None) -> list[str]:
    """For a ``vt-train`` command line (its arguments, without the program): the preset fields
    in which the run in its ``--out`` was trained otherwise than its ``--preset`` and
    ``--epochs`` resolve to now (:func:`training.run_folder.preset_change`); relative paths are
    taken against ``cwd`` (None: the working directory). For what reuses a run folder by its
    command line (``make demo``, ``make results``)."""
    from training.run_folder import preset_change

    cfg = TrainConfig(**option_values(TrainConfig, train_parser().parse_args(list(argv))))
    base = Path() if cwd is None else cwd
    preset = str(base / cfg.preset) if cfg.preset.endswith(".toml") else cfg.preset
    return preset_change(base / cfg.out, preset, epochs=cfg.epochs)


def _main(argv: Sequence[str] | None) -> int:
    args = train_parser().parse_args(argv)
    cfg = TrainConfig(**option_values(TrainConfig, args))
    import dataclasses

    from training import ddp
    from training.experiment import run_experiment

    ctx = ddp.from_env()
    plan = cfg.resolve(ctx)
    if args.quiet:
        plan = dataclasses.replace(plan, show_progress=False)
    if args.verbose and ctx.is_main:
        names = ", ".join(v.name for v in plan.variants())
        print(
            f"{PROG}: {plan.folds} {plan.split} folds on {plan.device}, preset "
            f"{plan.preset.name}, seed {plan.seed}; variants: {names}",
            file=sys.stderr,
        )
    ctx = ddp.init(ctx, plan.device)
    try:
        results = run_experiment(plan, ctx)
    finally:
        ddp.shutdown(ctx)
    if ctx.is_main:
        _print_result(plan, len(results))
    return 0


def _print_result(plan: ExperimentPlan, n_variants: int) -> None:
    """The run's table as the console shows it (:func:`training.table.console_lines`), then
    one line naming what the run folder holds."""
    import json

    from training.table import console_lines

    try:
        table = json.loads((plan.out / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        table = {}
    lines = console_lines(table) if isinstance(table, dict) else []
    if lines:
        print(
            f"mean absolute volume error (ml; mean ± standard error over {plan.folds} "
            f"{plan.split} folds):"
        )
        print("\n".join(lines))
    if plan.finetune is not None:
        p = plan.finetune.info
        print(
            f"{PROG}: {p.variant} fine-tuned from {p.model_id} (skins "
            f"{', '.join(p.skins) or 'not recorded'}) on {plan.dataset}; check it on trials it "
            "did not see with vt-eval"
        )
    models = "a model.ckpt, folds and curves each" if plan.final_models else "folds and curves each"
    print(
        f"{PROG}: {n_variants} variant{'' if n_variants == 1 else 's'} ({models}) in {plan.out}; "
        f"table in {plan.out / 'table.md'}"
    )


def main(argv: list[str] | None = None) -> int:
    """Exit code of ``vt-train``; usage errors (2, one line) and ``--help`` (0) are returned
    too, so that tests and ``torchrun -m training.cli`` get a code instead of SystemExit."""
    try:
        return run(PROG, _main, argv, interrupted=INTERRUPTED)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2


if __name__ == "__main__":
    sys.exit(main())
