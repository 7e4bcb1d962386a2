"""The names of the inference runtimes (:mod:`training.runtimes`), importable without torch so
that a command line can offer them and ``--help`` stays fast."""

from __future__ import annotations

from typing import Final

RUNTIMES: Final = ("fp32", "bf16", "jit", "jit-bf16", "onnx", "int8")
"""The runtimes an estimator can be loaded with (``--runtime``); ``int8`` needs the calibration
images a checkpoint carries (:mod:`training.calibration`)."""
AUTO: Final = "auto"
"""The default: :func:`training.runtimes.auto_runtime` picks one of :data:`RUNTIMES` for the
model's device."""
RUNTIME_CHOICES: Final = (AUTO, *RUNTIMES)
PRIORITIES: Final = ("normal", "fifo")
"""How an estimate is scheduled: ``normal`` (the process's own policy) or ``fifo`` (the calling
thread under SCHED_FIFO for the estimate's duration, so that no ordinary process on the machine
delays it; needs CAP_SYS_NICE). docs/benchmarks.md ("Estimator runtimes") measured it keeping
the p99 inside the 100 ms period with both cores busy, where nice values and core pinning did
not. With one torch thread the whole forward pass runs on the calling thread."""
