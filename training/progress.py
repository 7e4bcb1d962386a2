"""Progress on stderr: a one-line bar per epoch, and an ETA over the whole ``vt-train`` job.

On a terminal the epoch line redraws in place (at most ~8 times a second); otherwise (a log
file, a pipe) only the finished epoch's line is printed, so logs stay short. The rate is in the
samples the model reads: ``img/s`` for a model with an image branch, ``pairs/s`` for a
tactile-only one (it reads no image).

:class:`JobProgress` counts the epochs of the whole job (every variant x fold, plus the final
models) and estimates the time left from the epochs timed so far in this invocation, per kind
of model: an image model's epoch costs a hundred times a tactile-only one's, so one mean over
both would be useless. Remaining work of a kind not yet timed is estimated with the mean of
the kinds that were, and the ETA is then marked ``~`` (rough).
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

from schemas.cli import format_duration as format_duration


def model_kind(modality: str) -> str:
    """``image`` (vision or fused) or ``tactile``: the two kinds of model whose epochs cost very
    differently, so the job's ETA is estimated per kind."""
    return "image" if modality in ("vision", "fused") else "tactile"


class JobProgress:
    """Epochs done out of all the job's epochs, and an ETA from the epochs timed so far.

    ``plan`` lists ``(kind, epochs)`` for every model the job trains (a fold or a final model;
    ``kind`` is e.g. ``"image"`` or ``"tactile"``). Epochs skipped because they were done by an
    earlier invocation (a finished fold read back, a resumed one) count as done but give no
    timing.
    """

    def __init__(self, plan: list[tuple[str, int]]) -> None:
        self.total = sum(n for _, n in plan)
        self._left: dict[str, int] = {}
        for kind, n in plan:
            self._left[kind] = self._left.get(kind, 0) + n
        self._seconds: dict[str, float] = {}
        self._timed: dict[str, int] = {}
        self.done = 0
        self.models_total = len(plan)
        self.models_done = 0
        self._timed_at_last_model = 0
        self.start = time.perf_counter()

    def skip(self, kind: str, epochs: int) -> None:
        """``epochs`` of a ``kind`` model were done before this invocation."""
        epochs = min(epochs, self._left.get(kind, 0))
        self._left[kind] = self._left.get(kind, 0) - epochs
        self.done += epochs

    def epoch_done(self, kind: str, seconds: float) -> None:
        self.skip(kind, 1)
        self._seconds[kind] = self._seconds.get(kind, 0.0) + seconds
        self._timed[kind] = self._timed.get(kind, 0) + 1

    def model_done(self) -> bool:
        """Count a finished model; True when it trained epochs in this invocation (a model
        read back from an earlier one gets no progress line)."""
        self.models_done += 1
        timed = sum(self._timed.values())
        trained, self._timed_at_last_model = timed > self._timed_at_last_model, timed
        return trained

    def _mean(self, kind: str) -> tuple[float | None, bool]:
        """Seconds per epoch of ``kind``, and whether it was measured for that kind itself."""
        if self._timed.get(kind):
            return self._seconds[kind] / self._timed[kind], True
        n = sum(self._timed.values())
        return (sum(self._seconds.values()) / n, False) if n else (None, False)

    def eta_s(
        self, *, current: str | None = None, fraction: float = 0.0, elapsed: float = 0.0
    ) -> tuple[float | None, bool]:
        """Seconds left (None before any epoch is timed) and whether the estimate is rough.

        ``current`` / ``fraction`` / ``elapsed``: the epoch under way, its kind, the part of its
        steps done and its seconds so far; its remainder is extrapolated from its own pace.
        """
        left, rough = 0.0, False
        for kind, epochs in self._left.items():
            if current == kind and fraction > 0:
                epochs -= 1  # the epoch under way: extrapolated below
                left += elapsed / fraction * (1.0 - fraction)
            if epochs <= 0:
                continue
            mean, own = self._mean(kind)
            if mean is None:
                if current == kind and fraction > 0:
                    mean, own = elapsed / fraction, True
                else:
                    return None, True
            left += epochs * mean
            rough = rough or not own
        return left, rough

    def summary(
        self, *, current: str | None = None, fraction: float = 0.0, elapsed: float = 0.0
    ) -> str:
        """``job 12/40 epochs ETA 5m10s`` (``ETA ~5m10s`` when rough, ``ETA ?`` before any
        timing)."""
        eta, rough = self.eta_s(current=current, fraction=fraction, elapsed=elapsed)
        text = "?" if eta is None else ("~" if rough else "") + format_duration(eta)
        return f"job {self.done}/{self.total} epochs ETA {text}"

    def line(self) -> str:
        """The line printed after each finished model."""
        spent = format_duration(time.perf_counter() - self.start)
        return f"models {self.models_done}/{self.models_total}, {self.summary()}, {spent} spent"


class EpochProgress:
    """The bar of one epoch; ``unit`` is what ``samples`` counts (``img`` or ``pairs``)."""

    def __init__(
        self,
        label: str,
        total_steps: int,
        *,
        unit: str = "img",
        job: JobProgress | None = None,
        kind: str = "",
        stream: TextIO | None = None,
        enabled: bool = True,
    ) -> None:
        self.label = label
        self.total = max(total_steps, 1)
        self.unit = unit
        self.job = job
        self.kind = kind
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.live = enabled and self.stream.isatty()
        self.start = time.perf_counter()
        self._last_draw = 0.0
        self.step = 0

    def _line(self, loss: float, mae_ml: float, samples: int, extra: str) -> str:
        elapsed = max(time.perf_counter() - self.start, 1e-9)
        width = 20
        done = round(width * self.step / self.total)
        bar = "#" * done + "-" * (width - done)
        text = (
            f"{self.label} [{bar}] {self.step}/{self.total} loss {loss:.4f} "
            f"mae {mae_ml:.2f} ml {samples / elapsed:.0f} {self.unit}/s {elapsed:.0f}s"
        )
        if extra:
            text += f" {extra}"
        if self.job is not None:
            fraction = self.step / self.total if self.step < self.total else 0.0
            text += " | " + self.job.summary(current=self.kind, fraction=fraction, elapsed=elapsed)
        return text

    def update(self, step: int, *, loss: float, mae_ml: float, samples: int) -> None:
        self.step = step
        if not self.live:
            return
        now = time.perf_counter()
        if now - self._last_draw >= 0.125 or step >= self.total:
            self._last_draw = now
            self.stream.write("\r" + self._line(loss, mae_ml, samples, "") + "\x1b[K")
            self.stream.flush()

    def close(self, *, loss: float, mae_ml: float, samples: int, extra: str = "") -> None:
        """Print the finished epoch's line; the caller counts the epoch in the job first."""
        if not self.enabled:
            return
        prefix = "\r" if self.live else ""
        self.stream.write(
            prefix
            + self._line(loss, mae_ml, samples, extra)
            + ("\x1b[K" if self.live else "")
            + "\n"
        )
        self.stream.flush()
