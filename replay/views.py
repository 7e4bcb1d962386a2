"""What a replay looks like in Rerun: the trial view of :mod:`recorder.view` plus the replay's own.

:class:`ReplayView` is a :class:`recorder.view.TrialView` (the application id, the raw topics'
entities, the ``trial_time`` timeline in seconds from the trial's start, the default blueprint,
the failure policy) with what only a replay (or a closed-loop fill) has:

=================================  ============================================================
``/volume/estimate``               the single-step estimate (ml), while the cup is held
``/volume/interval_low``           the lower end of the checkpoint's interval around it (ml)
``/volume/interval_high``          its upper end (neither when the checkpoint has no interval)
``/volume/filtered``               the causal filter's output, when it runs (ml)
``/volume/target``                 the pump controller's target (ml)
``/commands/pump``                 the pump controller's command (1 on, 0 off) during the fill
``/commands/grip_force``           the grasp controller's grip-force command (N)
``/estimator/class_probs``         the estimator's class probabilities (a bar chart over the
                                   :data:`labeling.contract.BIN_WIDTH_ML` bins), when it has them
``/estimator/latency_ms``          preprocessing + inference time per step
=================================  ============================================================

and where the recording goes (:class:`ViewTarget`): an .rrd is written under a temporary name
and published whole when the replay ends (never over a file), or removed when it fails; a
server or a spawned viewer listens on the target's ``bind`` address, the loopback unless told
otherwise (:mod:`recorder.view_server`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import rerun as rr

from labeling.contract import BIN_WIDTH_ML
from recorder.view import (
    GRIP_FORCE,
    PUMP,
    RAW_STYLES,
    Style,
    TrialView,
    ViewWarning,
    default_blueprint,
    open_stream,
)
from recorder.view_server import LOOPBACK, Server, serve, spawn
from schemas.cli_exit import sigint_held
from schemas.errors import OutputExistsError

__all__ = ["REPLAY_STYLES", "ReplayView", "ViewTarget", "ViewWarning"]

_ESTIMATE_COLOR = (70, 170, 255)
_INTERVAL_COLOR = (150, 210, 255)
"""A lighter tint of the estimate's blue: the interval reads as belonging to it."""

REPLAY_STYLES: dict[str, Style] = {
    "/volume/estimate": ("estimate", _ESTIMATE_COLOR, 2.0),
    "/volume/interval_low": ("interval, low", _INTERVAL_COLOR, 1.0),
    "/volume/interval_high": ("interval, high", _INTERVAL_COLOR, 1.0),
    "/volume/filtered": ("filtered", (90, 235, 140), 2.5),
    "/volume/target": ("target", (255, 80, 80), 1.5),
    PUMP: ("pump command", (255, 80, 80), 4.0),  # wider: the logged state shows on it
    GRIP_FORCE: ("grasp controller", (200, 140, 255), 2.0),
    "/estimator/latency_ms": ("latency", (200, 200, 200), 1.0),
}


@dataclass(frozen=True, slots=True)
class ViewTarget:
    """Where the view goes: an .rrd file, a URL, a spawned viewer, or a gRPC + web server."""

    rrd: Path | None = None
    url: str | None = None
    """A rerun+http:// URL to stream to (a viewer or server listening there)."""
    spawn: bool = False
    serve: bool = False
    memory: bool = False
    """Keep the recording in memory (tests, benchmarks)."""
    bind: str = LOOPBACK
    """The address the server or the spawned viewer listens on (:mod:`recorder.view_server`)."""

    @property
    def enabled(self) -> bool:
        return (
            self.rrd is not None or self.url is not None or self.spawn or self.serve or self.memory
        )


class ReplayView(TrialView):
    """One Rerun recording of one trial (replayed or live). Use as a context manager."""

    def __init__(
        self,
        target: ViewTarget,
        *,
        recording_name: str,
        strict: bool = False,
        flush_every_ns: int = 2_000_000_000,
        recording_id: str | None = None,
        estimates: bool = True,
    ) -> None:
        """``estimates``: the blueprint has the estimator's panels (class probabilities,
        latency); False for a log shown without a model that holds no estimates."""
        super().__init__(strict=strict, flush_every_ns=flush_every_ns)
        self.class_bin_ml = BIN_WIDTH_ML
        self.target = target
        self.server: Server | None = None
        """The gRPC and web servers of ``serve`` (:func:`recorder.view_server.serve`)."""
        self._partial: Path | None = None
        self.memory: rr.MemoryRecording | None = None
        if target.rrd is not None and target.rrd.exists():
            raise OutputExistsError(target.rrd, "pass another --rerun path")
        if not target.enabled:
            self._ok = False
            return
        with self._guard("open the recording"):
            rec = open_stream(recording_name, recording_id=recording_id)
            blueprint = default_blueprint(estimates=estimates)
            if target.rrd is not None:
                self._partial = target.rrd.with_name(f".{target.rrd.name}.partial")
                self._partial.unlink(missing_ok=True)
                rec.save(self._partial, default_blueprint=blueprint)
            elif target.url is not None:
                rec.connect_grpc(target.url, default_blueprint=blueprint)
            elif target.spawn:
                spawn(rec, blueprint=blueprint, bind=target.bind)
            elif target.serve:
                self.server = serve(rec, blueprint=blueprint, bind=target.bind)
            else:
                self.memory = rec.memory_recording()
                rec.send_blueprint(blueprint)
            self.attach(rec)

    def _styles(self) -> dict[str, Style]:
        return {**RAW_STYLES, **REPLAY_STYLES}

    # -- lifecycle ---------------------------------------------------------------------------

    def close(self) -> Path | None:
        """Flush, finish the sink; an .rrd is moved to its final name (never over a file)."""
        self.flush_columns()
        if self.rec is None:
            return None
        rec = self.rec
        with self._guard("finish the recording"):
            rec.flush()
            if self._partial is not None:
                rec.disconnect()
        final = self.target.rrd
        if self._partial is None or final is None or not self._partial.exists():
            return None
        with sigint_held():  # a Ctrl-C waits until the recording has its one name
            try:
                os.link(self._partial, final)
            except FileExistsError:
                raise OutputExistsError(
                    final, f"the recording is kept at {self._partial}"
                ) from None
            except OSError:  # a file system without hard links
                if final.exists():
                    raise OutputExistsError(
                        final, f"the recording is kept at {self._partial}"
                    ) from None
                os.replace(self._partial, final)
                return final
            self._partial.unlink()
        return final

    @property
    def server_url(self) -> str | None:
        """The gRPC URL of ``serve``."""
        return None if self.server is None else self.server.grpc_url

    def discard(self) -> None:
        """Stop without publishing: a partial .rrd is removed, a server stopped."""
        if self.server is not None:
            self.server.stop()
        if self.rec is not None:
            with self._guard("close the recording"):
                self.rec.disconnect()
        self._ok = False
        if self._partial is not None:
            self._partial.unlink(missing_ok=True)

    def __enter__(self) -> ReplayView:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.discard()
