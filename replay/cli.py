"""Console entry point ``vt-replay`` (and ``vt-fill``'s, :mod:`replay.fill_cli`).

Each command has one config dataclass of :func:`schemas.settings.setting` fields; the
command-line options are generated from them (:func:`replay.cli_common.add_config_options`), and
``validate()`` checks each value against its field's range and choices
(:func:`replay.cli_common.check_config`), then what joins fields, with errors that say how to fix
the call. Every error becomes one line on stderr and exit code 2 (:func:`schemas.cli.run`).
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from recorder.pour import check_fill_target
from recorder.view_server import BIND_OPTION, LOOPBACK, RERUN_HELP, add_rerun_option, check_bind
from replay.cli_common import (
    JSON_OPTION,
    MODEL_OPTION,
    PRIORITY_OPTION,
    RUNTIME_OPTION,
    STOP_CONFIRM_OPTION,
    STOP_LEAD_OPTION,
    STOP_RULE_OPTION,
    TARGET_OPTION,
    THREADS_OPTION,
    add_config_options,
    check_config,
    check_interval,
    check_view_target,
    fmt,
    serve_until_interrupted,
    skin_line,
    view_target_fields,
    write_json_new,
)
from replay.fill_cli import fill_main as fill_main  # the vt-fill entry point (pyproject.toml)
from schemas.cli import EXIT_OK, ArgumentParser, option_values, run
from schemas.errors import ConfigError, OutputExistsError
from schemas.settings import setting

# -- vt-replay -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ReplayConfig:
    """What ``vt-replay`` was asked to do: one field per option (generated, in this order)."""

    log: Path = setting(option="", metavar="LOG", help="trial log (.mcap)")
    """The trial log to replay (.mcap)."""
    model: Path = setting(**MODEL_OPTION)
    """A vt-train checkpoint (model.ckpt)."""
    target_ml: float | None = setting(
        None, **TARGET_OPTION, help="pump target volume (default: the log's target)"
    )
    """Pump target; None: the log's metadata ``target_volume_ml`` (fill logs). The rule of
    vt-fill's targets (:func:`recorder.pour.check_fill_target`), from the log's start volume."""
    rerun: str | None = setting(None, metavar="DEST", help=RERUN_HELP)
    """``--rerun [DEST]`` (:func:`recorder.view_server.add_rerun_option`): a viewer, an .rrd
    (must not exist) or a URL."""
    spawn: bool = setting(False, help="stream to a new Rerun viewer")
    """Stream to a spawned Rerun viewer."""
    serve: bool = setting(False, help="serve to a web viewer (gRPC), until Ctrl-C")
    """Serve over gRPC with a web viewer; keeps serving until Ctrl-C."""
    bind: str = setting(LOOPBACK, **BIND_OPTION)
    """The address ``--serve`` and ``--spawn`` listen on (:mod:`recorder.view_server`)."""
    out: Path | None = setting(None, metavar="EST.mcap", help="write the estimates as a log")
    """Write the estimates as an MCAP log (/estimate/volume) to this path (must not exist)."""
    json: Path | None = setting(None, **JSON_OPTION)
    """Write the summary as JSON to this path (must not exist)."""
    plots: Path | None = setting(None, metavar="DIR", help="write a PNG of the replay here")
    """Write a PNG of the replay into this folder."""
    filter: bool = setting(
        False, help="causal Kalman filter on the estimates (default off: the paper's single step)"
    )
    """Run the causal volume filter; the controllers act on its output."""
    stop_rule: str = setting("estimate", **STOP_RULE_OPTION)
    """The pump law: ``estimate`` (eq. 4.1) or ``interval`` (the interval's lower end)."""
    stop_lead_s: float = setting(0.0, **STOP_LEAD_OPTION)
    """The pump law's lead, s (0: eq. 4.1)."""
    stop_confirm: int = setting(1, **STOP_CONFIRM_OPTION)
    """Consecutive "off" steps before the pump stops (1: eq. 4.1)."""
    realtime: bool = setting(False, help="pace the replay to the log's clock")
    """Pace the replay to the log's clock instead of running as fast as possible."""
    batch: int = setting(
        128,
        metavar="N",
        low=1,
        help="estimate up to N steps per network call (1: one at a time, as vt-fill; "
        "--realtime always does)",
    )
    """Estimator steps per network call (:func:`replay.replayer.replay_log`, its
    ``BATCH_STEPS``); the estimates and decisions are the same as one at a time, to float
    precision."""
    threads: int | None = setting(None, **THREADS_OPTION)
    """torch intra-op threads (None: torch's choice)."""
    runtime: str = setting("auto", **RUNTIME_OPTION)
    """The estimator's inference runtime (:mod:`training.runtimes`)."""
    priority: str = setting("normal", **PRIORITY_OPTION)
    """How each estimate made one step at a time (``--realtime``, ``--batch 1``) is scheduled
    (:data:`training.runtime_names.PRIORITIES`), as in vt-fill."""
    strict_view: bool = setting(False, help="raise on Rerun errors (testing)")
    """Raise on a Rerun error instead of warning (tests)."""

    def validate(self) -> ReplayConfig:
        """The ranges and choices are the fields' metadata; the checks here join fields or
        look at the paths."""
        check_config(self)
        check_view_target(self.rerun, spawn=self.spawn, serve=self.serve)
        check_bind(self.bind)
        if self.out is not None and self.out.suffix != ".mcap":
            raise ConfigError(f"--out {self.out}: the estimate log must end in .mcap")
        for option, path in (("--out", self.out), ("--json", self.json)):
            if path is not None and path.exists():
                raise OutputExistsError(path, f"pass another {option} path")
        return self


def replay_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="vt-replay",
        description="Run the volume estimator and the pump and grasp controllers against a "
        "trial log, show it in Rerun and print a summary.",
        quiet_help="print only errors and the summary's first two lines (model, MAE)",
        verbose_help="also print every field of the summary (as --json writes it)",
    )
    add_config_options(
        p, ReplayConfig, exclusive=("spawn", "serve"), by_hand={"rerun": add_rerun_option}
    )
    return p


def _replay(argv: Sequence[str] | None) -> int:
    args = replay_parser().parse_args(argv)
    quiet, verbose = args.quiet, args.verbose
    cfg = ReplayConfig(**option_values(ReplayConfig, args)).validate()
    # Imported here so that --help and usage errors stay fast (torch, rerun).
    from recorder.writer import TrialWriter
    from replay.baseline import require_baseline
    from replay.controllers import grasp_plans_from_config
    from replay.estimator import Estimator
    from replay.filters import FilterConfig
    from replay.pipeline import Pipeline
    from replay.player import grasp_force_n, require_topics
    from replay.replayer import replay_log
    from replay.safety import guard_for
    from replay.views import ReplayView, ViewTarget
    from rigs.factory import pump_tolerance_frac
    from schemas import topics as T
    from schemas.log import open_log
    from schemas.metadata import TrialOutcome

    log = open_log(cfg.log)
    if cfg.target_ml is not None:
        fill = log.metadata.scenario == "fill"
        check_fill_target(
            cfg.target_ml,
            start_ml=(log.metadata.premeasured_volume_ml or 0.0) if fill else 0.0,
            max_volume_ml=log.metadata.max_volume_ml,
        )
    estimator = Estimator.load(
        cfg.model, threads=cfg.threads, runtime=cfg.runtime, priority=cfg.priority
    )
    check_interval(cfg.stop_rule, estimator)
    require_topics(
        log,
        image=estimator.uses_image,
        tactile=estimator.uses_tactile,
        gripper=estimator.reads_grip_force,
    )
    if estimator.needs_baseline:
        require_baseline(log, model_id=estimator.model_id)
    target = cfg.target_ml if cfg.target_ml is not None else log.metadata.target_volume_ml
    guard = None
    tolerance = pump_tolerance_frac(log.metadata.rig, log.metadata.rig_config)
    if log.metadata.scenario == "fill" and tolerance is not None:
        guard = guard_for(
            estimator, start_ml=log.metadata.premeasured_volume_ml or 0.0, tolerance_frac=tolerance
        )
    pipeline = Pipeline(
        estimator,
        guard=guard,
        target_ml=target,
        plans=grasp_plans_from_config(log.metadata.rig_config, nominal_force_n=grasp_force_n(log)),
        filter_config=FilterConfig() if cfg.filter else None,
        stop_rule=cfg.stop_rule,
        stop_lead_s=cfg.stop_lead_s,
        stop_confirm=cfg.stop_confirm,
    )
    target_view = ViewTarget(
        **view_target_fields(cfg.rerun, spawn=cfg.spawn, serve=cfg.serve), bind=cfg.bind
    )
    view = ReplayView(
        target_view,
        recording_name=f"{log.metadata.trial_id} ({estimator.model_id})",
        strict=cfg.strict_view,
        flush_every_ns=100_000_000 if cfg.realtime else 2_000_000_000,
    )
    writer = None
    if cfg.out is not None:
        meta = dataclasses.replace(
            log.metadata,
            notes=f"estimates of {estimator.model_id} replayed over {log.path.name}"
            + (" (filtered)" if cfg.filter else ""),
        )
        writer = TrialWriter(cfg.out, meta, topics=(T.ESTIMATE,))
    try:
        result = replay_log(
            log, pipeline, view=view, writer=writer, realtime=cfg.realtime, batch=cfg.batch
        )
    except BaseException:
        # Derived outputs of a failed replay are not kept half-written.
        if writer is not None:
            writer.abandon().unlink(missing_ok=True)
        view.discard()
        raise
    if writer is not None:
        writer.close(TrialOutcome(status="complete", reason="replay"))
    rrd = view.close()
    summary = result.summary()
    summary.update(log=str(cfg.log), model=str(cfg.model), rrd=None if rrd is None else str(rrd))
    summary.update(estimator.describe())
    summary["unfamiliar_skins"] = estimator.unfamiliar_skins(result.skins)
    summary["skin_line"] = skin_line(estimator, result.skins)
    if cfg.plots is not None:
        from replay.plots import plot_replay

        summary["plot"] = str(plot_replay(result, cfg.plots))
    if cfg.json is not None:
        write_json_new(cfg.json, summary)
    lines = _replay_lines(summary).splitlines()
    print("\n".join(lines[:2] if quiet else lines))
    if verbose:
        print("\n".join(f"  {k}: {v}" for k, v in sorted(summary.items())))
    if not quiet:
        print(_written_line(summary, cfg))
    if cfg.serve and view.server is not None:
        serve_until_interrupted(view.server)
    return EXIT_OK


def _written_line(s: dict[str, Any], cfg: ReplayConfig) -> str:
    """What vt-replay wrote: ``vt-replay: wrote 2 files: replay.rrd (recording), est.mcap
    (estimate log)``, or that it wrote none."""
    files = [
        (s.get("rrd"), "recording"),
        (None if cfg.out is None else str(cfg.out), "estimate log"),
        (None if cfg.json is None else str(cfg.json), "summary"),
        (s.get("plot"), "picture"),
    ]
    written = [f"{path} ({what})" for path, what in files if path]
    if written:
        n = len(written)
        return f"vt-replay: wrote {n} file{'' if n == 1 else 's'}: " + ", ".join(written)
    shown = " (shown in the viewer)" if cfg.spawn or cfg.serve or cfg.rerun else ""
    return f"vt-replay: wrote no file{shown}"


def _replay_lines(s: dict[str, Any]) -> str:
    lat = s["latency_ms"]
    lines = [
        f"{s['trial_id']}: {s['steps']} tactile steps, model {s['model_id']}"
        + (", filter on" if s["filter"] else "")
        + (", stop rule interval" if s["stop_rule"] == "interval" else "")
        + (f", stop lead {s['stop_lead_s']:g} s" if s.get("stop_lead_s") else "")
        + (
            f", stop confirmed on {s['stop_confirm']} steps" if s.get("stop_confirm", 1) > 1 else ""
        ),
        f"  MAE over the stable part ({s['stable_steps']} steps): {fmt(s['mae_ml'], ' ml')}"
        + (f", filtered {fmt(s['filtered_mae_ml'], ' ml')}" if s["filter"] else ""),
    ]
    if s["interval_ml"] is not None:
        cover = s["interval_coverage"]
        lines.append(
            f"  interval: +/- {s['interval_ml']:.1f} ml at level {s['interval_level']:g}; "
            "ground truth inside it on "
            + ("n/a" if cover is None else f"{100 * cover:.0f} %")
            + " of the stable steps"
        )
    novel = s.get("novel_fraction")
    if novel is not None:
        lines.append(
            f"  novelty: {100 * novel:.0f} % of the stable steps flagged as unlike the model's "
            "training input"
        )
    if s.get("skin_line"):
        lines.append(f"  {s['skin_line']}")
    if s.get("guard_stop"):
        lines.append(
            f"  pump guard: would stop the pump at {s['guard_stop_time_s']:.1f} s of log time: "
            f"{s['guard_stop']}"
        )
    if s["tactile_input"] == "tared":
        lines.append(
            f"  tactile input tared: pre-contact baseline from {s['baseline_frames']} approach "
            "frames"
            + (f" (fewer than the protocol's {_min_baseline()})" if s["baseline_short"] else "")
        )
    if s["target_ml"] is None:
        lines.append("  pump: no target (pass --target-ml ML)")
    elif s["stop_time_s"] is None:
        what = "the interval's lower end" if s["stop_rule"] == "interval" else "the estimate"
        lines.append(f"  pump: {what} never reached the target {s['target_ml']:g} ml")
    else:
        interval = ""
        if s["stop_low_ml"] is not None and s["stop_high_ml"] is not None:
            interval = f" [{s['stop_low_ml']:.1f}, {s['stop_high_ml']:.1f}]"
        lines.append(
            f"  pump: would stop at {s['stop_time_s']:.1f} s of log time, estimate "
            f"{fmt(s['stop_estimate_ml'], ' ml')}{interval}, ground truth "
            f"{fmt(s['stop_ground_truth_ml'], ' ml')} against the target {s['target_ml']:g} ml"
            f" (estimate error {fmt(s['estimate_error_at_stop_ml'], ' ml')}, ground truth - "
            f"target {fmt(s['stop_ground_truth_minus_target_ml'], ' ml')})"
        )
    changes = ", ".join(f"{c['plan']} at {c['time_s']:.1f} s" for c in s["plan_changes"])
    lines.append(f"  grasp plans: {changes or 'none (the cup was never held)'}")
    rtf = s["realtime_factor"]
    batched = s.get("batch", 1) > 1
    lines.append(
        f"  estimator ({s.get('runtime', 'eager')}) "
        f"{'time per estimate' if batched else 'latency'} p50 "
        f"{fmt(lat['p50'], ' ms')}, p99 {fmt(lat['p99'], ' ms')}"
        + (f" (batches of {s['batch']} steps)" if batched else "")
        + f"; real-time factor {fmt(rtf, 'x')}"
    )
    if s.get("rrd"):
        lines.append(f"  recording: {s['rrd']} (open with: rerun {s['rrd']})")
    return "\n".join(lines)


def _min_baseline() -> int:
    from schemas.tactile import MIN_BASELINE_FRAMES

    return MIN_BASELINE_FRAMES


def replay_main(argv: Sequence[str] | None = None) -> int:
    return run("vt-replay", _replay, argv)


if __name__ == "__main__":
    sys.exit(replay_main())
