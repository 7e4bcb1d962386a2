"""How a loaded model's forward pass is executed at serving time: the inference runtimes.

Every runtime computes the same network on the same weights and the same preprocessed inputs
(:func:`training.inference.forward_batch` normalises them); they differ in how the arithmetic is
done, and so in latency and in the last digits of the result:

- ``fp32``: eager PyTorch in float32 (the reference every other runtime is compared with);
- ``bf16``: eager PyTorch under bf16 autocast, channels-last (AMX / avx512-bf16 kernels through
  oneDNN; without them bf16 is emulated and slower than fp32);
- ``jit``: ``torch.jit.trace`` + ``torch.jit.freeze`` in float32 (constant-folded batch-norms,
  oneDNN convolutions), channels-last;
- ``jit-bf16``: the same graph traced under bf16 autocast;
- ``int8``: the image backbone statically quantised (FX graph mode, x86 backend), its
  activation ranges measured on the calibration images the checkpoint carries
  (:mod:`training.calibration`), the heads in float32;
- ``onnx``: the model exported to ONNX and run by ONNX Runtime (not a dependency:
  ``pip install onnx onnxruntime``).

``auto`` (:func:`auto_runtime`) is the default: the fastest runtime docs/benchmarks.md
("Estimator runtimes", "int8 from the checkpoint's calibration images") measured for the
checkpoint that keeps its held-out MAE within 0.1 ml of fp32. A model with an image branch
whose checkpoint carries calibration images (every one ``vt-train`` saves) runs ``int8`` on a
CPU: at 224 px about 0.2-0.3x eager fp32 and 0.6x ``jit-bf16`` at a batch of one, 2.4x the
throughput of ``jit-bf16`` at 64 px in batches, and its held-out MAE within 0.02 ml of fp32 on
the fused models measured (``jit-bf16``: +0.05 to +0.08 ml). A checkpoint without them (saved
before they were stored) keeps the earlier choice: evaluated in bf16 (the ``cpu`` preset) with
an image branch, ``jit-bf16`` on a CPU with bf16 instructions (0.6-0.7x the eager bf16 forward
pass alone); in fp32 (the ``paper`` preset), ``fp32``, because ``jit-bf16``'s held-out MAE moved
by -0.19 and +0.11 ml on two 224 px samples (``--runtime jit-bf16`` chooses it). A tactile-only
model stays eager in its own precision. A runtime is built once per loaded model
(:func:`build_runner`); building a traced one costs a trace (seconds), an int8 one the
calibration (about a second at 64 px, 4-5 s at 224 px on 2 cores), an ONNX one an export.
"""

from __future__ import annotations

import importlib.util
import io
import warnings
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from training.checkpoint import ModelInfo
from training.model import VisuoTactileNet
from training.preprocess import normalise_images
from training.runtime_names import AUTO, RUNTIME_CHOICES

Forward = Callable[[Tensor | None, Tensor | None], dict[str, Tensor]]
"""``(image, tactile) -> {"logits": ..., "volume": ...}`` on normalised inputs, as
:meth:`training.model.VisuoTactileNet.forward`."""


@dataclass(frozen=True, slots=True)
class Runner:
    """A built runtime: call :attr:`forward` on normalised inputs (under ``inference_mode``)."""

    name: str
    """One of :data:`RUNTIMES`."""
    forward: Forward
    channels_last: bool
    """Feed images in channels-last layout (speed only; same values)."""
    threads: int
    """torch intra-op threads when it was built (ONNX Runtime uses as many)."""


def bf16_supported(device: torch.device) -> bool:
    """The device runs bf16 natively: CUDA, or a CPU with avx512-bf16 / AMX (oneDNN's check)."""
    if device.type == "cuda":
        return True
    if device.type != "cpu":
        return False
    check = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    return bool(check()) if check is not None else False


def int8_supported(device: torch.device) -> bool:
    """The device runs PyTorch's int8 kernels: a CPU with the x86 quantisation engine."""
    return device.type == "cpu" and "x86" in torch.backends.quantized.supported_engines


def auto_runtime(info: ModelInfo, device: torch.device, *, calibrated: bool = False) -> str:
    """What ``auto`` stands for with this checkpoint on ``device`` (see the module docstring):
    ``int8`` for a model with an image branch whose checkpoint carries calibration images
    (``calibrated``) on a CPU with the x86 engine. Otherwise the precision the checkpoint was
    evaluated in, on the fastest runtime measured for it: a checkpoint evaluated under bf16
    autocast (``info.autocast_bf16``, the ``cpu`` preset) with an image branch runs ``jit-bf16``
    on a CPU with bf16 instructions, ``bf16`` elsewhere (a tactile-only forward pass takes
    microseconds: tracing it buys nothing); an fp32 checkpoint (the ``paper`` preset) runs
    ``fp32``."""
    if calibrated and info.config.uses_image and int8_supported(device):
        return "int8"
    if not info.autocast_bf16:
        return "fp32"
    fast = info.config.uses_image and device.type == "cpu" and bf16_supported(device)
    return "jit-bf16" if fast else "bf16"


def onnx_available() -> bool:
    """``onnx`` and ``onnxruntime`` are installed (neither is a dependency)."""
    return all(importlib.util.find_spec(m) is not None for m in ("onnx", "onnxruntime"))


def check_runtime(name: str) -> str:
    """``name`` if it is one of :data:`RUNTIME_CHOICES`, else ValueError (one line)."""
    if name not in RUNTIME_CHOICES:
        raise ValueError(f"unknown runtime {name!r}; choose one of {', '.join(RUNTIME_CHOICES)}")
    if name == "onnx" and not onnx_available():
        raise ValueError(
            "runtime onnx needs onnx and onnxruntime (not dependencies): pip install onnx onnxruntime"
        )
    return name


class _Positional(nn.Module):
    """The model with positional inputs (only the branches it uses) and a tuple of outputs in
    :attr:`keys` order: what tracing and ONNX export need."""

    def __init__(self, model: VisuoTactileNet) -> None:
        super().__init__()
        self.model = model
        cfg = model.config
        self.uses_image, self.uses_tactile = cfg.uses_image, cfg.uses_tactile
        late = cfg.fusion == "late" and cfg.has_reg
        self.keys = tuple(
            k
            for k, on in (
                ("logits", cfg.has_cls),
                ("volume", cfg.has_reg),
                ("volume_image", late),
                ("volume_touch", late),
            )
            if on
        )

    def inputs(self, image: Tensor | None, tactile: Tensor | None) -> tuple[Tensor, ...]:
        return tuple(
            t
            for t, used in ((image, self.uses_image), (tactile, self.uses_tactile))
            if used and t is not None
        )

    def forward(self, *inputs: Tensor) -> tuple[Tensor, ...]:
        it = iter(inputs)
        image = next(it) if self.uses_image else None
        tactile = next(it) if self.uses_tactile else None
        out = self.model(image, tactile)
        return tuple(out[k] for k in self.keys)


def fresh_model(
    input_size: int, *, tactile_std_ut: float = 1.0, label: str = "bench"
) -> tuple[VisuoTactileNet, ModelInfo]:
    """A freshly initialised fused multi-task model (seed 0) at ``input_size`` px with the
    paper preset's settings (fp32, channels-last) and an info to save it with: what the runtimes
    are measured and compared on (latency does not depend on the weights' values)."""
    from labeling.contract import IMAGE_SIZE, n_classes
    from schemas.metadata import MAX_VOLUME_ML
    from training.model import ModelConfig, build_model
    from training.preprocess import IMAGE_MEAN, IMAGE_STD, resize_size_for

    cfg = ModelConfig("fused", "multi", n_classes(MAX_VOLUME_ML))
    torch.manual_seed(0)
    info = ModelInfo(
        config=cfg,
        variant="fused-multi",
        input_size=input_size,
        resize_size=resize_size_for(input_size),
        stored_size=IMAGE_SIZE,
        image_fit="squash",
        tactile_mean=[0.0] * 27,
        tactile_std=[tactile_std_ut] * 27,
        bin_width_ml=10.0,
        max_volume_ml=MAX_VOLUME_ML,
        label_rule=label,
        image_mean=IMAGE_MEAN,
        image_std=IMAGE_STD,
        channels_last=True,
        preset=label,
    )
    return build_model(cfg).eval(), info


def example_inputs(
    info: ModelInfo, *, batch: int = 1, device: torch.device | None = None
) -> tuple[Tensor | None, Tensor | None]:
    """Normalised-looking inputs of the model's shapes (standard normal; a trace or an export
    only needs the shapes)."""
    g = torch.Generator().manual_seed(0)
    cfg = info.config
    height, width = info.input_hw
    image = torch.randn(batch, 3, height, width, generator=g) if cfg.uses_image else None
    tactile = torch.randn(batch, cfg.tactile_inputs, generator=g) if cfg.uses_tactile else None
    if device is not None:
        image = None if image is None else image.to(device)
        tactile = None if tactile is None else tactile.to(device)
    if image is not None:
        image = image.contiguous(memory_format=torch.channels_last)
    return image, tactile


def _autocast(device: torch.device, on: bool) -> Any:
    if not on or device.type not in ("cpu", "cuda"):
        return nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def _eager(model: VisuoTactileNet, *, bf16: bool) -> Forward:
    device = next(model.parameters()).device

    def forward(image: Tensor | None, tactile: Tensor | None) -> dict[str, Tensor]:
        with _autocast(device, bf16):
            return model(image, tactile)

    return forward


def _as_dict(wrapper: _Positional, call: Callable[..., Sequence[Tensor]]) -> Forward:
    def forward(image: Tensor | None, tactile: Tensor | None) -> dict[str, Tensor]:
        outputs = call(*wrapper.inputs(image, tactile))
        return dict(zip(wrapper.keys, outputs, strict=True))

    return forward


def _traced(model: VisuoTactileNet, info: ModelInfo, *, bf16: bool) -> Forward:
    device = next(model.parameters()).device
    wrapper = _Positional(model).eval()
    example = wrapper.inputs(*example_inputs(info, device=device))
    ctx = (
        torch.autocast(device_type=device.type, dtype=torch.bfloat16, cache_enabled=False)
        if bf16
        else nullcontext()
    )
    with torch.no_grad(), ctx, warnings.catch_warnings():
        # deprecated in favour of torch.compile / torch.export, neither of which builds a
        # faster batch-of-one CPU graph here (docs/benchmarks.md, "Estimator runtimes")
        warnings.filterwarnings("ignore", message=r".*torch\.jit\.(trace|freeze).*deprecated")
        traced = torch.jit.trace(wrapper, example, check_trace=False)
        frozen = torch.jit.freeze(traced.eval())
        for _ in range(2):  # the profiling executor optimises on the first runs
            frozen(*example)
    return _as_dict(wrapper, frozen)


CALIBRATION_BATCH = 8


def _int8(model: VisuoTactileNet, calibration: Tensor | None) -> Forward:
    """The backbone quantised to int8 (FX static, x86), its activation ranges observed on the
    calibration images (uint8, run in batches of :data:`CALIBRATION_BATCH`); everything after
    it in float32."""
    with warnings.catch_warnings():
        # torch.ao.quantization is deprecated for torchao (not a dependency); its observers
        # warn about their own defaults
        warnings.simplefilter("ignore")
        return _int8_fx(model, calibration)


def _int8_fx(model: VisuoTactileNet, calibration: Tensor | None) -> Forward:
    from torch.ao.quantization import get_default_qconfig_mapping
    from torch.ao.quantization.quantize_fx import convert_fx, prepare_fx

    if model.backbone is None:
        return _eager(model, bf16=False)  # nothing to quantise: a tactile-only model
    if calibration is None:
        raise ValueError(
            "this checkpoint has no calibration images (saved before checkpoints carried "
            "them), which int8 is built from: run its vt-train command again to add them "
            "(nothing is retrained), or choose another runtime"
        )
    torch.backends.quantized.engine = "x86"
    batches = [
        normalise_images(calibration[i : i + CALIBRATION_BATCH], channels_last=True)
        for i in range(0, calibration.shape[0], CALIBRATION_BATCH)
    ]
    prepared = prepare_fx(
        model.backbone.eval(), get_default_qconfig_mapping("x86"), (batches[0][:1],)
    )
    with torch.no_grad():
        for batch in batches:
            prepared(batch)
    backbone = convert_fx(prepared)
    quantised = _BackboneSwapped(model, backbone).eval()
    return _eager(quantised, bf16=False)  # type: ignore[arg-type]


class _BackboneSwapped(nn.Module):
    """``model`` with its backbone replaced (the int8 one); the rest is shared, not copied."""

    def __init__(self, model: VisuoTactileNet, backbone: nn.Module) -> None:
        super().__init__()
        self.inner = model
        self.backbone = backbone
        self.config = model.config

    def forward(self, image: Tensor | None, tactile: Tensor | None) -> dict[str, Tensor]:
        m = self.inner
        original = m.backbone
        try:
            m.backbone = self.backbone  # type: ignore[assignment]
            return m(image, tactile)
        finally:
            m.backbone = original


def _onnx(model: VisuoTactileNet, info: ModelInfo, threads: int) -> Forward:
    import numpy as np
    import onnxruntime as ort

    wrapper = _Positional(model).eval()
    example = wrapper.inputs(*example_inputs(info, device=torch.device("cpu")))
    names = [
        n for n, used in (("image", wrapper.uses_image), ("tactile", wrapper.uses_tactile)) if used
    ]
    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # the TorchScript-based exporter, deprecated: the torch.export-based one needs
        # onnxscript as well, and exports the same graph
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            wrapper,
            example,
            buffer,  # type: ignore[arg-type]  # a file object is accepted too
            input_names=names,
            output_names=list(wrapper.keys),
            dynamic_axes={n: {0: "batch"} for n in [*names, *wrapper.keys]},
            dynamo=False,
        )
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    session = ort.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])

    def forward(image: Tensor | None, tactile: Tensor | None) -> dict[str, Tensor]:
        feed = {
            n: np.ascontiguousarray(t.float().cpu().numpy())
            for n, t in zip(names, wrapper.inputs(image, tactile), strict=True)
        }
        outputs = session.run(list(wrapper.keys), feed)
        return {k: torch.from_numpy(v) for k, v in zip(wrapper.keys, outputs, strict=True)}

    return forward


def build_runner(
    model: VisuoTactileNet,
    info: ModelInfo,
    runtime: str = AUTO,
    *,
    calibration: Tensor | None = None,
) -> Runner:
    """The runtime ``runtime`` (one of :data:`RUNTIME_CHOICES`) for an eval-mode ``model``.

    ``calibration``: the checkpoint's calibration images (uint8 ``(N, 3, S, S)``,
    :func:`training.checkpoint.load_calibrated`), which ``int8`` needs and ``auto`` looks for.
    ValueError for an unknown runtime, one this installation lacks, or ``int8`` without
    calibration images; ``onnx`` and ``int8`` run on the CPU only.
    """
    name = check_runtime(runtime)
    model.eval()
    device = next(model.parameters()).device
    if name == AUTO:
        name = auto_runtime(info, device, calibrated=calibration is not None)
    if name in ("onnx", "int8") and device.type != "cpu":
        raise ValueError(f"runtime {name} runs on the CPU; the model is on {device}")
    threads = torch.get_num_threads()
    channels_last = name != "fp32" or info.channels_last
    if channels_last:
        model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    forward: Forward
    if name == "fp32":
        forward = _eager(model, bf16=False)
    elif name == "bf16":
        forward = _eager(model, bf16=True)
    elif name in ("jit", "jit-bf16"):
        forward = _traced(model, info, bf16=name == "jit-bf16")
    elif name == "int8":
        forward = _int8(model, calibration)
    else:
        forward = _onnx(model, info, threads)
    return Runner(name=name, forward=forward, channels_last=channels_last, threads=threads)
