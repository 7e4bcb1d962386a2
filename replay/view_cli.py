"""Console entry point ``vt-view``: any trial log in Rerun, with the default blueprint, no model.

A raw log from ``vt-record``, a closed-loop fill from ``vt-fill`` or an estimate log from
``vt-replay --out`` is shown as it was logged (:meth:`recorder.view.TrialView.raw`): camera,
tactile traces and skin picture, gripper, pump, ground truth, events, and the logged estimates
(``/estimate/volume``: volume, filtered volume, class probabilities) when the log has them.

Several logs: one recording per log, named by its trial id. With ``--rerun`` they all go into
the one .rrd (each log is written to its own file in a temporary folder beside it, then the
SDK's ``rerun rrd merge`` joins them, keeping every recording and its blueprint apart); ``--spawn``
sends them to one viewer; ``--serve`` serves a single log. The output is published whole when
every log was shown and never over a file. Every error is one line on stderr and exit code 2
(:func:`schemas.cli.run`).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from recorder.view_server import BIND_OPTION, LOOPBACK, RERUN_HELP, add_rerun_option, check_bind
from replay import cli_common
from schemas.cli import EXIT_OK, ArgumentParser, option_values, run
from schemas.errors import ConfigError, OutputExistsError, VtError
from schemas.log import TrialLog, open_log
from schemas.settings import setting

if TYPE_CHECKING:
    from replay.views import ReplayView, ViewTarget

PROG = "vt-view"


@dataclass(frozen=True, slots=True)
class ViewConfig:
    """What ``vt-view`` was asked to do: one field per option (generated, in this order)."""

    logs: tuple[Path, ...] = setting(option="", metavar="LOG", help="trial logs (.mcap)")
    """The trial logs to show, one recording each."""
    rerun: str | None = setting(None, metavar="DEST", help=RERUN_HELP)
    """``--rerun [DEST]`` (:func:`recorder.view_server.add_rerun_option`): a viewer, an .rrd
    (must not exist; several logs: one recording each, joined) or a URL."""
    spawn: bool = setting(False, help="stream to a new Rerun viewer")
    """Stream to a spawned Rerun viewer."""
    serve: bool = setting(False, help="serve to a web viewer (gRPC), until Ctrl-C")
    """Serve over gRPC with a web viewer (one log); keeps serving until Ctrl-C."""
    bind: str = setting(LOOPBACK, **BIND_OPTION)
    """The address ``--serve`` and ``--spawn`` listen on (:mod:`recorder.view_server`)."""
    strict_view: bool = setting(False, help="raise on Rerun errors (testing)")
    """Raise on a Rerun error instead of warning (tests)."""

    def validate(self) -> ViewConfig:
        cli_common.check_view_target(self.rerun, spawn=self.spawn, serve=self.serve)
        check_bind(self.bind)
        if not (self.rerun is not None or self.spawn or self.serve):
            raise ConfigError("give one of --rerun [DEST], --spawn, --serve")
        if self.serve and len(self.logs) > 1:
            raise ConfigError(
                f"--serve shows one log, got {len(self.logs)}: use --rerun or --spawn for several"
            )
        for path in self.logs:
            if not path.is_file():
                raise ConfigError(f"{path}: no such log file")
        return self


def view_parser() -> ArgumentParser:
    from replay.cli_common import add_config_options

    p = ArgumentParser(
        prog=PROG,
        description="Show trial logs (raw, vt-fill or vt-replay estimates) in Rerun with the "
        "project's blueprint; no model needed.",
        quiet_help="print only errors",
        verbose_help="also print each log's messages per topic",
    )

    def logs(parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "logs",
            nargs="+",
            type=Path,
            metavar="LOG",
            help="trial logs (.mcap), one recording each",
        )

    add_config_options(
        p,
        ViewConfig,
        exclusive=("spawn", "serve"),
        by_hand={"logs": logs, "rerun": add_rerun_option},
    )
    return p


def _main(argv: Sequence[str] | None) -> int:
    args = view_parser().parse_args(argv)
    values = option_values(ViewConfig, args)
    cfg = ViewConfig(**{**values, "logs": tuple(values["logs"])}).validate()
    # Imported here so that --help and usage errors stay fast.
    from replay.cli_common import serve_until_interrupted
    from replay.views import ViewTarget

    logs = [open_log(path) for path in cfg.logs]  # every log is read before anything is written
    rrd = cli_common.rerun_file(cfg.rerun)
    if rrd is not None and len(logs) > 1:
        _write_joined(logs, rrd, strict=cfg.strict_view)
        views: list[ReplayView] = []
        shown = f"{rrd} (open with: rerun {rrd})"
    else:
        fields = cli_common.view_target_fields(cfg.rerun, spawn=cfg.spawn, serve=cfg.serve)
        target = ViewTarget(**fields, bind=cfg.bind)
        views = [show_log(log, target, strict=cfg.strict_view) for log in logs]
        shown = (
            f"{rrd} (open with: rerun {rrd})"
            if rrd is not None
            else (fields["url"] or "the viewer")
        )
    for log in [] if args.quiet else logs:
        print(
            f"{log.metadata.trial_id}: {len(log.raw)} messages, {_span_s(log):.1f} s of log "
            f"time -> {shown}"
        )
        if args.verbose:
            print("\n".join(f"  {t}: {n}" for t, n in sorted(log.counts().items())))
    if cfg.serve and views and views[0].server is not None:
        serve_until_interrupted(views[0].server)  # the view holds the recording, and its server
    return EXIT_OK


def show_log(log: TrialLog, target: ViewTarget, *, strict: bool = False) -> ReplayView:
    """One log as one recording named by its trial id; returns the closed view, whose
    recording a server serves for as long as the view lives."""
    from replay.views import ReplayView
    from schemas.topics import ESTIMATE

    estimates = ESTIMATE in log.counts()
    with ReplayView(
        target, recording_name=log.metadata.trial_id, strict=strict, estimates=estimates
    ) as view:
        view.set_origin(log.start_time_ns)
        for m in log.messages():
            view.raw(m.topic, m.log_time_ns, m.message)
        view.hold_states(log.end_time_ns)
    return view


def _write_joined(logs: list[TrialLog], out: Path, *, strict: bool) -> None:
    """Every log to its own .rrd in a temporary folder beside ``out``, joined into ``out``."""
    from replay.views import ViewTarget

    with tempfile.TemporaryDirectory(prefix=f".{out.name}.", dir=out.parent) as tmp:
        parts = []
        for i, log in enumerate(logs):
            part = Path(tmp) / f"{i:04d}.rrd"
            show_log(log, ViewTarget(rrd=part), strict=strict)
            if not part.exists():
                raise VtError(f"{out}: the recording of {log.path} could not be written")
            parts.append(part)
        joined = Path(tmp) / "joined.rrd"
        cmd = [sys.executable, "-m", "rerun", "rrd", "merge", "-o", str(joined), *map(str, parts)]
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if res.returncode != 0 or not joined.exists():
            last = (res.stderr.strip().splitlines() or ["no output"])[-1]
            raise VtError(f"{out}: could not join the recordings (rerun rrd merge: {last})")
        try:
            os.link(joined, out)
        except FileExistsError:
            raise OutputExistsError(out, "pass another --rerun path") from None


def _span_s(log: TrialLog) -> float:
    return (log.end_time_ns - log.start_time_ns) / 1e9


def main(argv: Sequence[str] | None = None) -> int:
    return run(PROG, _main, argv)


if __name__ == "__main__":
    sys.exit(main())
