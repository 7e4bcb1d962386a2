"""The names of the inference runtimes (:mod:`training.runtimes`), importable without torch so
that a command line can offer them and ``--help`` stays fast."""

from __future__ import annotations

from typing import Final

RUNTIMES: Final = ("fp32", "bf16", "jit", "jit-bf16", "onnx")
"""The runtimes an estimator can be loaded with (``--runtime``)."""
CALIBRATED: Final = ("int8",)
"""Runtimes that need calibration images as well (:func:`training.runtimes.build_runner`'s
``calibration``): the benchmark builds them; a checkpoint carries no images, so an estimator
cannot."""
AUTO: Final = "auto"
"""The default: :func:`training.runtimes.auto_runtime` picks one of :data:`RUNTIMES` for the
model's device."""
RUNTIME_CHOICES: Final = (AUTO, *RUNTIMES)
