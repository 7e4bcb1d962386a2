"""Training presets: ``paper`` (Zhu et al.'s protocol) and ``cpu`` (a demo-sized deviation).

Each preset is built by a function whose docstring says where every value comes from; the
run record (``run.json``) lists the fields in which the chosen preset differs from ``paper``
(:func:`differences_from_paper`). A TOML file may stand in for a preset name (see
:func:`preset_from_toml`); the preset table of docs/training.md is rendered from the fields.
``--epochs`` overrides a preset's epoch count and is recorded as a difference too.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Final, Literal

from schemas.errors import ConfigError
from schemas.settings import load_settings, read_toml, setting, suggest

Optimizer = Literal["sgd", "adamw"]


@dataclass(frozen=True, slots=True)
class Preset:
    """A training protocol. Every field but ``name`` may be set by a preset file; the ranges
    in the metadata are what :func:`preset_from_toml` accepts."""

    name: str = setting(load=False)
    """``paper``, ``cpu``, or a preset file's stem."""
    epochs: int = setting(low=1)
    """Training epochs per model."""
    batch_size: int = setting(low=2)
    """Global batch; split evenly over DDP processes."""
    optimizer: Optimizer = setting()
    """``sgd`` or ``adamw``."""
    lr: float = setting(above=0)
    """Learning rate at the start (after the warm-up)."""
    momentum: float = setting()
    """SGD momentum (AdamW ignores it)."""
    weight_decay: float = setting()
    milestones: tuple[int, ...] = setting()
    """Epochs (0-based, counted from the start) at which the learning rate is multiplied by gamma."""
    gamma: float = setting()
    """Learning-rate factor at each milestone."""
    input_size: int = setting(unit="px", low=16)
    """Square crop side; the resize side keeps the paper's 256/224 ratio."""
    frames_per_trial: int | None = setting(low=1, none_word="all")
    """Frames drawn per training trial per epoch by models with an image branch; "all": every
    frame every epoch. Tactile-only models always see every frame (they cost microseconds)."""
    eval_frames_per_trial: int | None = setting(low=1, none_word="all")
    """Evenly spaced frames per held-out trial for evaluation; "all": every frame."""
    bf16_cpu: bool = setting()
    """bf16 autocast when training on CPU (CUDA always uses bf16 autocast)."""
    channels_last: bool = setting()
    """Channels-last memory format for the image branch."""
    num_workers: int = setting(low=0)
    """DataLoader worker processes decoding JPEGs (0: decode in the training process)."""
    lambda_cls: float = 1.0
    """Weight of the classification loss (cross-entropy)."""
    lambda_reg: float = 100.0
    """Weight of the regression loss (MSE of the normalised volume)."""
    warmup_epochs: float = 0.0
    """Linear learning-rate warm-up from 0 over this many epochs (per step); 0: none."""
    tactile_branch: str = setting("fc", choices=("fc", "poly2"))
    """``fc``: the paper's FC 27 + ReLU; ``poly2``: the second-order expansion with its
    regression weights started at the training rows' ridge law (training/model.py)."""
    grip_force_input: bool = False
    """The tactile branch also reads the gripper's measured force (28 inputs)."""
    fusion: str = setting("concat", choices=("concat", "late", "separate"))
    """How fused regression and multi-task models combine the branches: ``concat`` (the
    paper's concatenation), ``late`` (a volume and a class head per branch, weighed by their
    held-out errors; training/model.py) or ``separate`` (the same late-fused network made of
    the run's vision-only and tactile-only models of the task, trained as those are, and the
    weight chosen on their held-out errors; training/compose.py). Classification-only models
    always concatenate."""
    photometric_jitter: float = setting(0.0, low=0.0, below=1.0)
    """Training crops of image models get an exposure gain drawn from ``1 +- jitter`` and a
    white-balance gain per channel from ``1 +- jitter / 2`` (uniform; 0: none): the simulated
    (and a real) camera's lighting and white balance vary per trial."""
    train_crop: str = setting("random", choices=("random", "centre"))
    """Where image models' training crops sit in the resized image: ``random`` (the paper's
    augmentation) or ``centre`` (the evaluation crop: no translation of the scene)."""
    crop_pad_px: int = setting(0, unit="px", low=0)
    """Training crops are drawn from the resized image padded by this many pixels on each side
    (its edge pixels repeated): shifts of up to ``(resize - input) / 2 + pad`` px instead of
    ``(resize - input) / 2``; evaluation is unchanged."""
    backbone: str = setting("resnet34", choices=("resnet34", "resnet10-w32"))
    """The image branch's ResNet (training/model.py ``BACKBONES``): ``resnet34``, the paper's,
    or ``resnet10-w32``, one block per stage at half the width."""
    image_window: tuple[float, float, float, float] | None = setting(None, none_word="none")
    """``[x, y, width, height]`` as fractions of the stored image's width and height: the
    window of the stored image (the dataset's ``image_size``, 256 x 256) that image models see
    at the stored resolution, instead of the whole image resized to ``input_size``; "none":
    the whole image (the paper). The checkpoint records it in pixels (``image_window_px``)."""
    window_shift: float = setting(0.0, low=0.0, below=0.5)
    """Training crops of a window model are the window shifted by up to this fraction of the
    stored image's side each way (uniform; the edge pixels repeated beyond the image);
    evaluation is the window itself."""
    warm_lr_scale: float = setting(0.1, above=0.0, high=1.0)
    """Learning-rate factor of a ``poly2`` branch's regression weights, which start at the ridge
    solution: at the full rate Adam's steps walk them away from it (docs/training.md)."""

    def __post_init__(self) -> None:
        w = self.image_window
        if w is not None and not (
            len(w) == 4
            and min(w) >= 0
            and min(w[2], w[3]) > 0
            and w[0] + w[2] <= 1
            and w[1] + w[3] <= 1
        ):
            raise ConfigError(
                f"image_window {list(w)}: give [x, y, width, height] as fractions of the "
                "stored image, inside it (x + width <= 1, y + height <= 1)"
            )

    def lr_at(self, epoch: int, progress: float = 0.0) -> float:
        """The MultiStepLR schedule as a function, lr * gamma ** (milestones passed), times the
        warm-up factor; ``progress`` is the fraction of the epoch done once the step is taken
        (``step / steps_per_epoch``, in (0, 1])."""
        lr = self.lr * self.gamma ** sum(1 for m in self.milestones if epoch >= m)
        if self.warmup_epochs > 0:
            lr *= min(1.0, (epoch + progress) / self.warmup_epochs)
        return lr

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def paper() -> Preset:
    """Zhu et al.'s protocol: SGD, lr 0.001, MultiStepLR at epochs 40 and 70 (gamma 0.1), batch
    32, 100 epochs, 256 resize and 224 crops, every frame, loss 1 * CE + 100 * MSE.

    The paper does not state momentum or weight decay; we use 0.9 and 1e-4, the values of the
    torchvision ResNet recipe the backbone comes from. Needs a GPU to finish in hours.
    """
    return Preset(
        name="paper",
        epochs=100,
        batch_size=32,
        optimizer="sgd",
        lr=1e-3,
        momentum=0.9,
        weight_decay=1e-4,
        milestones=(40, 70),
        gamma=0.1,
        input_size=224,
        frames_per_trial=None,
        eval_frames_per_trial=None,
        bf16_cpu=False,
        channels_last=True,
        num_workers=4,
    )


def cpu() -> Preset:
    """A model that is useful within minutes on 2 CPU cores (the demo), sized from the training
    speed measured in docs/benchmarks.md (``bench/bench_training.py``).

    Differences from ``paper``, each with its reason:

    - ``backbone`` ``resnet10-w32`` instead of ResNet-34, and ``image_window`` (x 0.3125,
      y 0.125, width 0.375, height 0.625: 96 x 160 px of the 256 x 256 stored image, the cup
      from above its rim to below its base) seen at the stored resolution, instead of the whole
      image resized to 256 (here 73) and centre-cropped: squashed to 64 px the liquid column was
      ~20 px tall and a millimetre of level ~0.3 px, and the ResNet-34 branch read the level
      against the gripper rather than the cup (5.81 ml vision-only, docs/training.md, "The image
      branch"). The window keeps the meniscus, the rim and the base at ~1 px a millimetre, and
      one block per stage at half width costs 1/15 of ResNet-34's multiply-adds a pixel: on the
      3.75x larger input 77 M an image against ResNet-34's 299 M at 64 px. Vision-only
      multi-task: 4.22 ml on Table 1's folds and 4.25 ml on 60 trials of an unseen seed
      (ResNet-34 at 64 px: 5.81 and 7.1); the fused model 1.93 and 2.21 against touch's 1.96
      and 2.34 (docs/training.md, "The image branch"). ``input_size`` (64) then only names the
      square crop of a preset file without a window.
    - ``window_shift`` 1/32 (8 px): training crops are the window moved by up to 8 px each way
      (a millimetre of level is ~1 px, so ~8 mm of the cup's framing; the ResNet-34 preset's
      4.5 px of a 73 px resize were ~16 px of the stored image; not tuned): without a random
      shift a branch on 110 trials learns each trial's framing (ResNet-34 with the centre crop
      alone: 7.82 against 5.81 ml, docs/training.md).
    - ``epochs`` 8 instead of 100, with ``milestones`` (6,) instead of (40, 70): the same
      two-stage schedule compressed to the budget. Fewer steps cost accuracy quickly (6 epochs
      or 6 frames per trial gave clearly worse held-out errors in our trials).
    - ``optimizer`` AdamW with ``lr`` 3e-3 instead of SGD at 1e-3: from-scratch training (no
      ImageNet weights can be downloaded here) in ~150 steps per model needs an adaptive
      optimizer; SGD at 1e-3 barely moves a randomly initialised ResNet in that many steps.
      ``momentum`` is unused by AdamW. At 1e-3 the image branch was still fitting its
      training trials when the schedule ended (training MAE 8-13 ml, predictions pulled
      towards the mean volume), and in two of three folds it sat at the constant prediction
      for the first 3-4 epochs. 3e-3, reached by a linear warm-up over the first epoch
      (``warmup_epochs`` 1, so the first steps of a fresh network stay small), trains it
      further in the same steps and time: vision-only 9.83 -> 5.81 ml (docs/training.md, "The
      image branch").
    - ``warm_lr_scale`` 1/30 instead of 0.1: the ``poly2`` branch's ridge-started regression
      weights keep the rate they were tuned at (1e-4) under the larger ``lr``.
    - ``frames_per_trial`` 8 instead of every frame: consecutive 10 Hz frames of a static
      trial are near-duplicates, so 8 random frames per trial per epoch carry most of the
      information at a sixth of the cost. Tactile-only models still see every frame.
    - ``eval_frames_per_trial`` 8 instead of every frame: evenly spaced frames of each held-out
      trial; the mean error over near-duplicate frames barely changes.
    - ``tactile_branch`` ``poly2`` instead of the paper's FC 27, and ``grip_force_input``: the
      skin's volume signal is second-order in its channels and depends on the grip; an FC 27
      branch trained from scratch on a few dozen grasps fits the training grasps and misses new
      ones (docs/training.md, "The tactile branch", measured side by side).
    - ``photometric_jitter`` 0.2: exposure and white-balance gains on training crops; the
      camera's lighting varies per trial, and a from-scratch image branch on a few dozen trials
      otherwise keys on it (held-out vision-only fold 1: 9.7 -> 8.1 ml, docs/training.md).
    - ``fusion`` ``separate`` instead of the paper's concatenation: a fused regression or
      multi-task model is the run's vision-only and tactile-only models of its task, each
      trained as its own row, served late-fused at a weight chosen on their held-out errors.
      Concatenated, the fused multi-task model trailed touch alone in every training seed
      (2.11 / 2.20 / 2.11 ml against 2.03 / 2.11 / 2.05); made of the parts it scores 1.99 /
      2.07 / 1.99 (docs/training.md, "Fusion").
    - ``bf16_cpu`` stays off, as in ``paper``: on a CPU without bf16 units (AVX2 only, no
      AVX512-BF16 or AMX) autocast emulates bf16 and the ``resnet10-w32`` step on the window ran
      at 7 img/s against 22 in fp32 (ResNet-34 at 64 px: 0.7 against 6.6, on a shared 2-core
      machine); with AMX bf16 was 1.5x faster for ResNet-34 (docs/training.md, "bf16 on CPU").
    - ``num_workers`` 0 instead of 4: on two cores a decoding worker process preempts the
      training threads, which then wait on each other; decoding in the training process
      (~1 ms an image) is cheaper (bench_training.py: 101 img/s with 0 workers, 51 with 1).
    """
    return replace(
        paper(),
        name="cpu",
        epochs=8,
        optimizer="adamw",
        lr=3e-3,
        warmup_epochs=1.0,
        warm_lr_scale=1 / 30,
        milestones=(6,),
        input_size=64,
        backbone="resnet10-w32",
        image_window=(0.3125, 0.125, 0.375, 0.625),
        window_shift=0.03125,
        frames_per_trial=8,
        eval_frames_per_trial=8,
        bf16_cpu=False,
        num_workers=0,
        tactile_branch="poly2",
        grip_force_input=True,
        photometric_jitter=0.2,
        fusion="separate",
    )


PRESETS: Final[dict[str, Callable[[], Preset]]] = {"paper": paper, "cpu": cpu}


def preset_from_toml(path: Path) -> Preset:
    """A preset file: ``base = "cpu"`` (or "paper") and any :class:`Preset` fields to change.

    ``frames_per_trial = "all"`` stands for None (every frame). Types and ranges are those of
    the fields' metadata (:func:`schemas.settings.load_settings`).

    Its name is the file's stem; every changed field shows in the run record's differences.
    """
    source = f"--preset {path}"
    raw = read_toml(path, what="preset", source=source)
    base = raw.pop("base", "paper")
    if base not in PRESETS:
        raise ConfigError(f"{source}: base {base!r} is not one of {', '.join(PRESETS)}")
    known = sorted(f.name for f in fields(Preset) if f.name != "name")
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise ConfigError(
            f"{source}: unknown fields {unknown}{suggest(unknown[0], known)} "
            f"(known: {', '.join(known)})"
        )
    return load_settings(Preset, raw, source=source, base=replace(PRESETS[base](), name=path.stem))


def get_preset(name: str, *, epochs: int | None = None) -> Preset:
    """The named preset (or a ``.toml`` preset file), ``epochs`` overriding its epoch count."""
    if name.endswith(".toml"):
        preset = preset_from_toml(Path(name))
    elif name in PRESETS:
        preset = PRESETS[name]()
    else:
        raise ConfigError(f"--preset {name!r}: choose one of {', '.join(PRESETS)} or a .toml file")
    if epochs is not None:
        if epochs < 1:
            raise ConfigError(f"--epochs {epochs}: need at least 1")
        preset = replace(preset, epochs=epochs)
    return preset


def differences_from_paper(preset: Preset) -> dict[str, dict[str, Any]]:
    """``{field: {"paper": value, "used": value}}`` for every field that differs (name aside)."""
    ref = paper()
    out: dict[str, dict[str, Any]] = {}
    for f in fields(Preset):
        if f.name == "name":
            continue
        a, b = getattr(ref, f.name), getattr(preset, f.name)
        if a != b:
            out[f.name] = {"paper": a, "used": b}
    return out
