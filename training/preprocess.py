"""Preprocessing of one (image, tactile) observation, defined once for training and serving.

The evaluation path is :func:`prepare_image` followed, on a batch, by :func:`normalise_images`,
and :func:`prepare_tactile` (:func:`tactile_input`, then :func:`normalise_tactile`). The training
loop and the estimator in ``replay/`` call exactly these functions, so what a replay sees is what
the model was evaluated on.

A dataset's stored JPEGs were cut to the log's camera region (``roi_px``) and fitted to the stored
size by the labeler; a raw camera frame (any other size) goes through the same
:func:`labeling.contract.fit_image` with the same region first.

The paper's pipeline: resize to 256x256, random 224x224 crops when training, the centre crop when
evaluating. With a smaller ``input_size`` the resize keeps the paper's ratio
(``resize = round(input_size * 256 / 224)``). A model with an image window (``window_px``, the
``cpu`` preset's) skips the resize: it sees that ``[x, y, width, height]`` window of the stored
image at the stored resolution (training crops: the window shifted by up to ``shift`` px each
way). Images are handled as uint8 until they are on the
compute device: shipping float32 batches between loader processes costs more than decoding
(docs/benchmarks.md, the loader measurements).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

import cv2
import numpy as np
import torch
from torch import Tensor

from labeling.contract import IMAGE_SIZE, decode_jpeg, fit_image
from schemas.tactile import N_CHANNELS

#: ImageNet channel statistics (RGB), the normalisation ResNet weights are trained with.
IMAGE_MEAN: Final = (0.485, 0.456, 0.406)
IMAGE_STD: Final = (0.229, 0.224, 0.225)

PAPER_RESIZE: Final = 256
PAPER_CROP: Final = 224

#: The smallest tactile standard deviation used for z-scoring, microtesla; a channel that is
#: constant in the training data gets this rather than a division by zero.
MIN_TACTILE_STD_UT: Final = 1e-3


def resize_size_for(input_size: int) -> int:
    """Side the image is resized to before cropping ``input_size`` (256 for 224)."""
    if input_size < 8:
        raise ValueError(f"input size {input_size} px is too small")
    return round(input_size * PAPER_RESIZE / PAPER_CROP)


def decode_image(image: bytes | np.ndarray) -> np.ndarray:
    """JPEG bytes, or a BGR uint8 ``(H, W, 3)`` array as OpenCV returns it, to RGB uint8 HWC.

    Raises ValueError if the bytes are not a decodable image or the array has another shape.
    """
    if isinstance(image, bytes | bytearray | memoryview):
        rgb = decode_jpeg(image, channels="RGB")
        if rgb is None:
            raise ValueError(f"{len(image)} bytes are not a decodable image")
        return rgb
    bgr = np.asarray(image)
    if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise ValueError(f"expected a BGR uint8 (H, W, 3) array, got {bgr.dtype} {bgr.shape}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _resize(rgb: np.ndarray, height: int, width: int) -> np.ndarray:
    if rgb.shape[0] == height and rgb.shape[1] == width:
        return rgb
    shrinking = height <= rgb.shape[0] and width <= rgb.shape[1]
    return cv2.resize(
        rgb, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    )


def _stored(
    image: bytes | np.ndarray,
    *,
    stored_size: tuple[int, int],
    image_fit: str,
    roi_px: Sequence[int] | None = None,
) -> np.ndarray:
    """Decode and bring to the dataset's stored size exactly as ``vt-label`` does
    (:func:`labeling.contract.fit_image`: cut to ``roi_px``, then fitted). A frame already of
    the stored size is a stored pair's image: not cut again."""
    rgb = decode_image(image)
    if rgb.shape[:2] != tuple(stored_size):
        rgb = fit_image(
            rgb, size=(int(stored_size[0]), int(stored_size[1])), fit=image_fit, roi_px=roi_px
        )
    return rgb


def _resized(
    image: bytes | np.ndarray,
    *,
    input_size: int,
    stored_size: tuple[int, int],
    image_fit: str,
    roi_px: Sequence[int] | None = None,
) -> np.ndarray:
    """:func:`_stored`, then resized to the resize side."""
    rgb = _stored(image, stored_size=stored_size, image_fit=image_fit, roi_px=roi_px)
    side = resize_size_for(input_size)
    return _resize(rgb, side, side)


def check_image_window(window_px: Sequence[int], stored_size: Sequence[int]) -> tuple[int, ...]:
    """``window_px`` as ``(x, y, width, height)`` ints; ValueError unless it lies inside an
    image of ``stored_size`` (height, width) and is at least 8 x 8 px."""
    if len(window_px) != 4:
        raise ValueError(f"an image window is [x, y, width, height], got {list(window_px)}")
    x, y, w, h = (int(v) for v in window_px)
    height, width = (int(v) for v in stored_size)
    if min(w, h) < 8 or x < 0 or y < 0 or x + w > width or y + h > height:
        raise ValueError(
            f"image window [{x}, {y}, {w}, {h}] is not inside the {width} x {height} px "
            "stored image (or is under 8 x 8 px)"
        )
    return x, y, w, h


def window_px_for(
    window: Sequence[float], stored_size: Sequence[int], shift: float = 0.0
) -> tuple[list[int], int]:
    """A preset's window (fractions of the stored image, :attr:`Preset.image_window`) in pixels
    of an image of ``stored_size`` (height, width), ``[x, y, width, height]``, and its training
    shift (a fraction of the shorter side) in pixels."""
    height, width = (int(v) for v in stored_size)
    x, y, w, h = (float(v) for v in window)
    px = [round(x * width), round(y * height), round(w * width), round(h * height)]
    px[2], px[3] = min(px[2], width - px[0]), min(px[3], height - px[1])
    return px, round(shift * min(height, width))


def input_shape(input_size: int, window_px: Sequence[int] | None = None) -> tuple[int, int]:
    """(height, width) of the network's input: the window's, or the square ``input_size``."""
    if window_px is None:
        return input_size, input_size
    return int(window_px[3]), int(window_px[2])


def _crop(rgb: np.ndarray, top: int, left: int, height: int, width: int | None = None) -> Tensor:
    patch = rgb[top : top + height, left : left + (height if width is None else width)]
    return torch.from_numpy(np.ascontiguousarray(patch.transpose(2, 0, 1)))


def prepare_image(
    image: bytes | np.ndarray,
    *,
    input_size: int,
    stored_size: tuple[int, int] = IMAGE_SIZE,
    image_fit: str = "squash",
    roi_px: Sequence[int] | None = None,
    window_px: Sequence[int] | None = None,
) -> Tensor:
    """The evaluation preprocessing: uint8 ``(3, input_size, input_size)`` RGB tensor, or
    ``(3, height, width)`` of the window ``window_px``.

    ``image`` is JPEG bytes (a dataset row, a logged ``CompressedImage``'s data) or a BGR uint8
    array. A frame of another size than ``stored_size`` (height, width; the dataset's JPEG
    size) is first cut to ``roi_px`` (``[x, y, width, height]``, the manifest's
    ``image_roi_px``; None: the whole frame) and fitted to the stored size as the labeler does
    (``image_fit``: the manifest's ``squash`` or ``crop``), so a raw camera frame goes through
    the same geometry as a labeled one. Then it is resized to ``resize_size_for(input_size)``
    square and the centre ``input_size`` square is cropped; or, with ``window_px`` (``[x, y,
    width, height]`` in stored-image pixels), that window is cut from the stored-size image,
    not resized. Raises ValueError for bytes that do not decode, a region that leaves less
    than 8 x 8 px of the frame, or a window outside the stored image.
    """
    if window_px is not None:
        x, y, w, h = check_image_window(window_px, stored_size)
        rgb = _stored(image, stored_size=stored_size, image_fit=image_fit, roi_px=roi_px)
        return _crop(rgb, y, x, h, w)
    rgb = _resized(
        image, input_size=input_size, stored_size=stored_size, image_fit=image_fit, roi_px=roi_px
    )
    offset = (rgb.shape[0] - input_size) // 2
    return _crop(rgb, offset, offset, input_size)


def random_crop_image(
    image: bytes | np.ndarray,
    *,
    input_size: int,
    stored_size: tuple[int, int],
    image_fit: str = "squash",
    top: int,
    left: int,
    roi_px: Sequence[int] | None = None,
    pad: int = 0,
    window_px: Sequence[int] | None = None,
    shift: int = 0,
) -> Tensor:
    """The training augmentation: as :func:`prepare_image` but crops at ``(top, left)`` of the
    resized image, first padded by ``pad`` px on each side with its edge pixels.

    Offsets lie in ``[0, resize_size_for(input_size) + 2 pad - input_size]``; the caller draws
    them (from a seeded generator, so an epoch's crops do not depend on loader workers). With
    ``window_px`` the crop is the window moved by ``(top - shift, left - shift)`` px in the
    stored-size image (its edge pixels repeated where that leaves it): offsets lie in
    ``[0, 2 shift]``, and ``(shift, shift)`` is the evaluation crop.
    """
    if window_px is not None:
        x, y, w, h = check_image_window(window_px, stored_size)
        if not (0 <= top <= 2 * shift and 0 <= left <= 2 * shift):
            raise ValueError(f"crop offset ({top}, {left}) outside [0, {2 * shift}]")
        rgb = _stored(image, stored_size=stored_size, image_fit=image_fit, roi_px=roi_px)
        if shift:
            rgb = np.pad(rgb, ((shift, shift), (shift, shift), (0, 0)), mode="edge")
        return _crop(rgb, y + top, x + left, h, w)
    rgb = _resized(
        image, input_size=input_size, stored_size=stored_size, image_fit=image_fit, roi_px=roi_px
    )
    if pad:
        rgb = np.pad(rgb, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
    limit = rgb.shape[0] - input_size
    if not (0 <= top <= limit and 0 <= left <= limit):
        raise ValueError(f"crop offset ({top}, {left}) outside [0, {limit}]")
    return _crop(rgb, top, left, input_size)


def jitter_image(image: Tensor, gains: np.ndarray) -> Tensor:
    """Photometric training augmentation of a uint8 ``(3, S, S)`` RGB crop: each channel times its
    gain (``(3,)``: exposure times white balance), rounded and clipped to uint8. Gains are drawn
    by the caller from the seeded epoch plan, like the crop offsets."""
    g = torch.as_tensor(np.asarray(gains, dtype=np.float32)).view(3, 1, 1)
    return (image.float() * g).round_().clamp_(0, 255).to(torch.uint8)


def normalise_images(
    images: Tensor, *, channels_last: bool = False, dtype: torch.dtype = torch.float32
) -> Tensor:
    """uint8 ``(B, 3, H, W)`` RGB on any device to ImageNet-normalised floats on that device."""
    if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"expected uint8 (B, 3, H, W), got {images.dtype} {tuple(images.shape)}")
    mean = torch.tensor(IMAGE_MEAN, device=images.device).view(1, 3, 1, 1) * 255.0
    std = torch.tensor(IMAGE_STD, device=images.device).view(1, 3, 1, 1) * 255.0
    out = ((images.float() - mean) / std).to(dtype)
    return out.contiguous(memory_format=torch.channels_last) if channels_last else out


def tactile_stats(values_ut: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and standard deviation (microtesla; N for a grip force column) of
    ``(N, 27)`` or ``(N, 28)`` training values.

    Computed on the training fold only; a channel's std is floored at
    :data:`MIN_TACTILE_STD_UT`.
    """
    values = np.asarray(values_ut, dtype=np.float64)
    if values.ndim != 2 or values.shape[1] not in (N_CHANNELS, N_CHANNELS + 1) or not len(values):
        raise ValueError(f"expected (N>0, {N_CHANNELS}) tactile values, got {values.shape}")
    mean = values.mean(axis=0)
    std = np.maximum(values.std(axis=0), MIN_TACTILE_STD_UT)
    return mean.astype(np.float32), std.astype(np.float32)


TACTILE_INPUTS: Final = ("raw", "tared")


def tactile_input(
    values_ut: np.ndarray,
    baseline_ut: np.ndarray | None,
    mode: str,
    *,
    grip_force_n: np.ndarray | float | None = None,
) -> np.ndarray:
    """The model's tactile input before z-scoring, float32 ``(..., 27)`` microtesla, or
    ``(..., 28)`` with the gripper's measured force (N) appended when ``grip_force_n`` is given.

    ``raw``: the values as logged (the paper). ``tared``: minus the trial's pre-contact baseline
    (``(..., 27)``, broadcast), which removes the per-grasp offset of the skin. Raises
    ValueError for ``tared`` without a baseline or with a non-finite one, or a non-finite grip
    force.
    """
    values = np.asarray(values_ut, dtype=np.float32)
    if grip_force_n is not None:
        grip = np.asarray(grip_force_n, dtype=np.float32)
        if not np.isfinite(grip).all():
            raise ValueError("the gripper's measured force is not finite (no gripper state yet?)")
        base = tactile_input(values, baseline_ut, mode)
        grip = np.broadcast_to(grip.reshape(*grip.shape, 1), (*base.shape[:-1], 1))
        return np.concatenate([base, grip], axis=-1)
    if mode == "raw":
        return values
    if mode != "tared":
        raise ValueError(f"tactile input {mode!r}, expected one of {', '.join(TACTILE_INPUTS)}")
    if baseline_ut is None:
        raise ValueError("a tared model needs the trial's pre-contact baseline")
    baseline = np.asarray(baseline_ut, dtype=np.float32)
    if not np.isfinite(baseline).all():
        raise ValueError("the pre-contact baseline is not finite (no approach frames?)")
    return values - baseline


def normalise_tactile(
    values_ut: Tensor | np.ndarray,
    mean: Tensor | np.ndarray | Sequence[float],
    std: Tensor | np.ndarray | Sequence[float],
) -> Tensor:
    """z-score ``(..., 27)`` flux values (microtesla), or ``(..., 28)`` with the grip force, with
    the training data's statistics.

    Returns float32 on the device of ``values_ut`` (a CPU tensor for arrays).
    """
    values = torch.as_tensor(values_ut, dtype=torch.float32)
    if values.shape[-1] not in (N_CHANNELS, N_CHANNELS + 1):
        raise ValueError(f"expected {N_CHANNELS} tactile values, got {values.shape[-1]}")
    m = torch.as_tensor(mean, dtype=torch.float32, device=values.device)
    s = torch.as_tensor(std, dtype=torch.float32, device=values.device)
    return (values - m) / s


def _array(values: Tensor | np.ndarray | Sequence[float] | Sequence[Sequence[float]]) -> np.ndarray:
    if isinstance(values, Tensor):
        return values.detach().to("cpu", torch.float32).numpy()
    return np.asarray(values, dtype=np.float32)


def prepare_tactile(
    values_ut: Tensor | np.ndarray | Sequence[Sequence[float]],
    baseline_ut: Tensor | np.ndarray | Sequence[float] | Sequence[Sequence[float]] | None,
    *,
    mode: str,
    mean: Tensor | np.ndarray | Sequence[float],
    std: Tensor | np.ndarray | Sequence[float],
    device: torch.device | str | None = None,
    grip_force_n: Tensor | np.ndarray | Sequence[float] | float | None = None,
) -> Tensor:
    """The tactile branch's input: :func:`tactile_input` (``mode``: the checkpoint's
    ``tactile_input``; ``grip_force_n`` appended for models that read it), then
    :func:`normalise_tactile` with the training data's statistics.

    ``values_ut`` is ``(B, 27)`` microtesla as logged; ``baseline_ut`` the pre-contact baseline,
    ``(27,)`` for every row or ``(B, 27)`` one per row (ignored for ``raw``). float32 on
    ``device`` (default: the device of a tensor ``values_ut``, else the CPU). Raises ValueError
    for a ``tared`` mode without a finite baseline or a baseline of another shape.
    """
    if device is None:
        device = values_ut.device if isinstance(values_ut, Tensor) else "cpu"
    values = _array(values_ut)
    baseline = None
    if mode != "raw" and baseline_ut is not None:
        baseline = _array(baseline_ut)
        rows = values.shape[0] if values.ndim == 2 else 1
        if baseline.shape not in ((N_CHANNELS,), (1, N_CHANNELS), (rows, N_CHANNELS)):
            raise ValueError(
                f"baseline of shape {baseline.shape}: give ({N_CHANNELS},) for every "
                f"observation or ({rows}, {N_CHANNELS}), one per observation"
            )
    grip = None
    if grip_force_n is not None:
        grip = np.asarray(
            grip_force_n.detach().cpu() if isinstance(grip_force_n, Tensor) else grip_force_n,
            dtype=np.float32,
        ).reshape(-1)
    x = tactile_input(values, baseline, mode, grip_force_n=grip)
    return normalise_tactile(torch.from_numpy(np.ascontiguousarray(x)).to(device), mean, std)
