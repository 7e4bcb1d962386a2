"""Console entry points ``vt-replay`` and ``vt-fill``.

Each command has one config dataclass; its fields are the command-line options, validated in
``validate()`` with errors that say how to fix the call. Every error becomes one line on stderr
and exit code 2 (:func:`schemas.cli.run`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from schemas.cli import EXIT_BAD_INPUT, EXIT_INTERRUPTED, EXIT_OK, ArgumentParser, run
from schemas.errors import ConfigError, OutputExistsError
from schemas.metadata import MAX_VOLUME_ML

# -- shared ------------------------------------------------------------------------------------


def write_json_new(path: Path, obj: Any) -> None:
    """Write JSON to a file that must not exist (temporary name, then a no-clobber link)."""
    if path.exists():
        raise OutputExistsError(path, "pass another --json path")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise OutputExistsError(path, "pass another --json path") from None
    finally:
        tmp.unlink(missing_ok=True)


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _finite(value: float | None, name: str, *, low: float = 0.0) -> None:
    if value is not None and (not math.isfinite(value) or value < low):
        raise ConfigError(f"{name} {value}: give a finite number >= {low:g}")


def _fmt(value: float | None, unit: str = "", digits: int = 1) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}{unit}"


STOP_RULE_HELP = (
    "pump law: 'estimate' stops when the estimate reaches the target (the paper), 'interval' "
    "when the lower end of the checkpoint's interval does"
)


def _stop_rule(rule: str) -> None:
    from replay.controllers import STOP_RULES

    if rule not in STOP_RULES:
        raise ConfigError(f"--stop-rule {rule!r}: choose one of {', '.join(STOP_RULES)}")


def _check_stop_rule(rule: str, estimator: Any) -> None:
    """Refuse the interval rule for a checkpoint without an interval (one line)."""
    if rule == "interval" and estimator.interval_ml is None:
        raise ConfigError(
            f"--stop-rule interval needs a checkpoint with an interval; {estimator.model_id} "
            "has none (interval_ml; vt-train records one from its cross-validation folds)"
        )


# -- vt-replay -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ReplayConfig:
    log: Path
    """The trial log to replay (.mcap)."""
    model: Path
    """A vt-train checkpoint (model.ckpt)."""
    target_ml: float | None = None
    """Pump target; None: the log's metadata ``target_volume_ml`` (fill logs)."""
    rerun: Path | None = None
    """Write the Rerun recording to this .rrd (must not exist)."""
    spawn: bool = False
    """Stream to a spawned Rerun viewer."""
    serve: bool = False
    """Serve over gRPC with a web viewer; keeps serving until Ctrl-C."""
    out: Path | None = None
    """Write the estimates as an MCAP log (/estimate/volume) to this path (must not exist)."""
    json: Path | None = None
    """Write the summary as JSON to this path (must not exist)."""
    plots: Path | None = None
    """Write a PNG of the replay into this folder."""
    filter: bool = False
    """Run the causal volume filter; the controllers act on its output."""
    stop_rule: str = "estimate"
    """The pump law: ``estimate`` (eq. 4.1) or ``interval`` (the interval's lower end)."""
    realtime: bool = False
    """Pace the replay to the log's clock instead of running as fast as possible."""
    threads: int | None = None
    """torch intra-op threads (default: torch's choice)."""
    strict_view: bool = False
    """Raise on a Rerun error instead of warning (tests)."""

    def validate(self) -> ReplayConfig:
        _finite(self.target_ml, "--target")
        _stop_rule(self.stop_rule)
        if sum((self.rerun is not None, self.spawn, self.serve)) > 1:
            raise ConfigError("give at most one of --rerun, --spawn, --serve")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"--threads {self.threads}: give 1 or more")
        if self.rerun is not None and self.rerun.suffix != ".rrd":
            raise ConfigError(f"--rerun {self.rerun}: the recording file must end in .rrd")
        if self.out is not None and self.out.suffix != ".mcap":
            raise ConfigError(f"--out {self.out}: the estimate log must end in .mcap")
        for option, path in (("--rerun", self.rerun), ("--out", self.out), ("--json", self.json)):
            if path is not None and path.exists():
                raise OutputExistsError(path, f"pass another {option} path")
        return self


def _replay_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="vt-replay",
        description="Run the volume estimator and the pump and grasp controllers against a "
        "trial log, show it in Rerun and print a summary.",
    )
    p.add_argument("log", type=Path, metavar="LOG", help="trial log (.mcap)")
    p.add_argument("--model", type=Path, required=True, metavar="CKPT", help="vt-train model.ckpt")
    p.add_argument(
        "--target",
        type=float,
        metavar="ML",
        dest="target_ml",
        help="pump target volume (default: the log's target)",
    )
    view = p.add_mutually_exclusive_group()
    view.add_argument("--rerun", type=Path, metavar="OUT.rrd", help="write a Rerun recording")
    view.add_argument("--spawn", action="store_true", help="stream to a new Rerun viewer")
    view.add_argument(
        "--serve", action="store_true", help="serve to a web viewer (gRPC), until Ctrl-C"
    )
    p.add_argument("--out", type=Path, metavar="EST.mcap", help="write the estimates as a log")
    p.add_argument("--json", type=Path, metavar="SUMMARY.json", help="write the summary as JSON")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write a PNG of the replay here")
    p.add_argument(
        "--filter",
        action="store_true",
        help="causal Kalman filter on the estimates (off: the paper's single step)",
    )
    p.add_argument(
        "--stop-rule", choices=("estimate", "interval"), default="estimate", help=STOP_RULE_HELP
    )
    p.add_argument("--realtime", action="store_true", help="pace the replay to the log's clock")
    p.add_argument("--threads", type=int, metavar="N", help="torch threads")
    p.add_argument("--strict-view", action="store_true", help="raise on Rerun errors (testing)")
    return p


def _replay(argv: Sequence[str] | None) -> int:
    args = vars(_replay_parser().parse_args(argv))
    cfg = ReplayConfig(**args).validate()
    # Imported here so that --help and usage errors stay fast (torch, rerun).
    from recorder.writer import TrialWriter
    from replay.baseline import require_baseline
    from replay.controllers import grasp_plans_from_config
    from replay.estimator import Estimator
    from replay.filters import FilterConfig
    from replay.pipeline import Pipeline
    from replay.player import grasp_force_n, require_topics
    from replay.replayer import replay_log
    from replay.views import ReplayView, ViewTarget
    from schemas import topics as T
    from schemas.log import open_log
    from schemas.metadata import TrialOutcome

    log = open_log(cfg.log)
    estimator = Estimator.load(cfg.model, threads=cfg.threads)
    _check_stop_rule(cfg.stop_rule, estimator)
    require_topics(
        log,
        image=estimator.uses_image,
        tactile=estimator.uses_tactile,
        gripper=estimator.reads_grip_force,
    )
    if estimator.needs_baseline:
        require_baseline(log, model_id=estimator.model_id)
    target = cfg.target_ml if cfg.target_ml is not None else log.metadata.target_volume_ml
    pipeline = Pipeline(
        estimator,
        target_ml=target,
        plans=grasp_plans_from_config(log.metadata.rig_config, nominal_force_n=grasp_force_n(log)),
        filter_config=FilterConfig() if cfg.filter else None,
        stop_rule=cfg.stop_rule,
    )
    target_view = ViewTarget(rrd=cfg.rerun, spawn=cfg.spawn, serve=cfg.serve)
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
        result = replay_log(log, pipeline, view=view, writer=writer, realtime=cfg.realtime)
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
    if cfg.plots is not None:
        from replay.plots import plot_replay

        summary["plot"] = str(plot_replay(result, cfg.plots))
    if cfg.json is not None:
        write_json_new(cfg.json, summary)
    print(_replay_lines(summary))
    if cfg.serve and view.server_url is not None:
        print(f"serving {view.server_url}; Ctrl-C to stop", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
    return EXIT_OK


def _replay_lines(s: dict[str, Any]) -> str:
    lat = s["latency_ms"]
    lines = [
        f"{s['trial_id']}: {s['steps']} tactile steps, model {s['model_id']}"
        + (", filter on" if s["filter"] else "")
        + (", stop rule interval" if s["stop_rule"] == "interval" else ""),
        f"  MAE over the stable part ({s['stable_steps']} steps): {_fmt(s['mae_ml'], ' ml')}"
        + (f", filtered {_fmt(s['filtered_mae_ml'], ' ml')}" if s["filter"] else ""),
    ]
    if s["interval_ml"] is not None:
        cover = s["interval_coverage"]
        lines.append(
            f"  interval: +/- {s['interval_ml']:.1f} ml at level {s['interval_level']:g}; "
            "ground truth inside it on "
            + ("n/a" if cover is None else f"{100 * cover:.0f} %")
            + " of the stable steps"
        )
    if s["tactile_input"] == "tared":
        lines.append(
            f"  tactile input tared: pre-contact baseline from {s['baseline_frames']} approach "
            "frames"
            + (f" (fewer than the protocol's {_min_baseline()})" if s["baseline_short"] else "")
        )
    if s["target_ml"] is None:
        lines.append("  pump: no target (pass --target ML)")
    elif s["stop_time_s"] is None:
        what = "the interval's lower end" if s["stop_rule"] == "interval" else "the estimate"
        lines.append(f"  pump: {what} never reached the target {s['target_ml']:g} ml")
    else:
        interval = ""
        if s["stop_low_ml"] is not None and s["stop_high_ml"] is not None:
            interval = f" [{s['stop_low_ml']:.1f}, {s['stop_high_ml']:.1f}]"
        lines.append(
            f"  pump: would stop at {s['stop_time_s']:.1f} s, estimate "
            f"{_fmt(s['stop_estimate_ml'], ' ml')}{interval}, ground truth "
            f"{_fmt(s['stop_ground_truth_ml'], ' ml')} against the target {s['target_ml']:g} ml"
            f" (estimate error {_fmt(s['estimate_error_at_stop_ml'], ' ml')}, ground truth - "
            f"target {_fmt(s['stop_ground_truth_minus_target_ml'], ' ml')})"
        )
    changes = ", ".join(f"{c['plan']} at {c['time_s']:.1f} s" for c in s["plan_changes"])
    lines.append(f"  grasp plans: {changes or 'none (the cup was never held)'}")
    rtf = s["realtime_factor"]
    lines.append(
        f"  estimator latency p50 {_fmt(lat['p50'], ' ms')}, p99 {_fmt(lat['p99'], ' ms')}; "
        f"real-time factor {_fmt(rtf, 'x')}"
    )
    if s.get("rrd"):
        lines.append(f"  recording: {s['rrd']} (open with: rerun {s['rrd']})")
    return "\n".join(lines)


def _min_baseline() -> int:
    from schemas.tactile import MIN_BASELINE_FRAMES

    return MIN_BASELINE_FRAMES


def replay_main(argv: Sequence[str] | None = None) -> int:
    return run("vt-replay", _replay, argv)


# -- vt-fill -------------------------------------------------------------------------------------

"""The labelled range; targets must lie in it (recorder.batch uses the same)."""


@dataclass(frozen=True, slots=True)
class FillConfig:
    rig: str
    """"sim" or "hardware"."""
    model: Path
    target_ml: float
    out: Path
    """Folder for the fill logs (created; must not hold fill logs already)."""
    config: Path | None = None
    """Rig config TOML (required for hardware; optional [sim] settings for sim)."""
    runs: int = 1
    flow_ml_s: float | None = None
    """Pump flow (default: the protocol's 5 ml/s)."""
    start_ml: float = 0.0
    """Volume in the cup before the fill."""
    hold_s: float = 2.0
    """Settling hold after the fill."""
    seed: int = 0
    filter: bool = False
    grasp: bool = True
    """Send grasp-plan changes to the gripper (eq. 4.2)."""
    manipulation: bool = False
    """Carry the cup after the fill (the manipulation move of the grasp evaluation)."""
    grasp_eval: bool = False
    """Run every fill twice, with and without the grasp controller, each with the carry move."""
    grip_force_n: float | None = None
    """Nominal grip force of every trial, N (default: the rig's); the plans scale around it."""
    json: Path | None = None
    threads: int | None = None
    realtime: bool = False
    stop_rule: str = "estimate"
    """The pump law: ``estimate`` (eq. 4.1) or ``interval`` (the interval's lower end)."""
    camera: bool | None = None
    """The simulated rig's camera: None: off for a model that reads no image (nothing it uses
    is lost, and fills run several times faster), on otherwise; ``--camera`` / ``--no-camera``
    force it."""

    def validate(self) -> FillConfig:
        if self.rig not in ("sim", "hardware"):
            raise ConfigError(f"--rig must be 'sim' or 'hardware', got {self.rig!r}")
        if self.rig == "hardware" and self.config is None:
            raise ConfigError("--rig hardware needs --config RIG.toml (see docs/hardware.md)")
        if self.rig == "hardware" and self.camera is False:
            raise ConfigError(
                "--no-camera applies to the simulated rig only (a hardware rig records its camera)"
            )
        _stop_rule(self.stop_rule)
        _finite(self.target_ml, "--target")
        _finite(self.start_ml, "--start-ml")
        if not self.start_ml < self.target_ml <= MAX_VOLUME_ML:
            raise ConfigError(
                f"--target {self.target_ml:g} must lie above the start volume "
                f"({self.start_ml:g} ml) and at most {MAX_VOLUME_ML:g} ml"
            )
        if self.runs < 1:
            raise ConfigError(f"--runs {self.runs}: give 1 or more")
        if self.flow_ml_s is not None and not (
            math.isfinite(self.flow_ml_s) and self.flow_ml_s > 0
        ):
            raise ConfigError(f"--flow-ml-s {self.flow_ml_s}: give a positive flow")
        if self.grip_force_n is not None and not (
            math.isfinite(self.grip_force_n) and self.grip_force_n > 0
        ):
            raise ConfigError(f"--grip-force-n {self.grip_force_n}: give a positive force")
        if not 0 <= self.hold_s <= 3600:
            raise ConfigError(f"--hold-s {self.hold_s}: give 0 to 3600 s")
        if not 0 <= self.seed < 2**63:
            raise ConfigError(f"--seed {self.seed}: give a non-negative integer below 2**63")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"--threads {self.threads}: give 1 or more")
        if self.out.exists() and not self.out.is_dir():
            raise ConfigError(f"--out {self.out} is a file, not a folder")
        if self.out.is_dir() and any(self.out.glob("fill_*.mcap")):
            raise OutputExistsError(self.out, "it holds fill logs already; pass another --out")
        if self.json is not None and self.json.exists():
            raise OutputExistsError(self.json, "pass another --json path")
        return self


def _fill_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="vt-fill",
        description="Closed-loop fills: the estimator stops the pump at the target and adjusts "
        "the grip; every fill is recorded as a trial log.",
    )
    p.add_argument("--rig", choices=("sim", "hardware"), default="sim")
    p.add_argument("--config", type=Path, metavar="RIG.toml", help="rig config")
    p.add_argument("--model", type=Path, required=True, metavar="CKPT", help="vt-train model.ckpt")
    p.add_argument("--target", type=float, required=True, metavar="ML", dest="target_ml")
    p.add_argument("--runs", type=int, default=1, metavar="N")
    p.add_argument("--flow-ml-s", type=float, metavar="F", help="pump flow (default 5 ml/s)")
    p.add_argument("--start-ml", type=float, default=0.0, metavar="V", help="volume before")
    p.add_argument("--hold-s", type=float, default=2.0, metavar="S", help="hold after the fill")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder for the logs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--filter", action="store_true", help="causal Kalman filter on the estimates")
    p.add_argument("--no-grasp", dest="grasp", action="store_false", help="no grasp-plan changes")
    p.add_argument("--manipulation", action="store_true", help="carry the cup after the fill")
    p.add_argument(
        "--grasp-eval",
        action="store_true",
        help="every run twice, with and without the grasp controller, with the carry move",
    )
    p.add_argument(
        "--grip-force-n", type=float, metavar="F", help="nominal grip force (default: the rig's)"
    )
    p.add_argument(
        "--stop-rule", choices=("estimate", "interval"), default="estimate", help=STOP_RULE_HELP
    )
    camera = p.add_mutually_exclusive_group()
    camera.add_argument(
        "--camera",
        dest="camera",
        action="store_true",
        default=None,
        help="simulated rig: record camera frames even for a model that reads none",
    )
    camera.add_argument(
        "--no-camera",
        dest="camera",
        action="store_false",
        help="simulated rig: no camera frames (the default for a model that reads no image)",
    )
    p.add_argument("--json", type=Path, metavar="SUMMARY.json")
    p.add_argument("--threads", type=int, metavar="N", help="torch threads")
    p.add_argument("--realtime", action="store_true", help="pace the simulated rig to the clock")
    return p


def _fill(argv: Sequence[str] | None) -> int:
    cfg = FillConfig(**vars(_fill_parser().parse_args(argv))).validate()
    from replay.estimator import Estimator
    from replay.fill import run_fill_batch
    from replay.filters import FilterConfig

    grasp_table = None
    if cfg.config is not None:
        from rigs.hardware.config import load_rig_config

        grasp_table = load_rig_config(cfg.config).grasp or None
    estimator = Estimator.load(cfg.model, threads=cfg.threads)
    _check_stop_rule(cfg.stop_rule, estimator)
    camera = cfg.camera
    if cfg.rig == "sim" and camera is None:
        camera = estimator.uses_image
    if camera is False and estimator.uses_image:
        raise ConfigError(
            f"--no-camera: {estimator.model_id} reads camera frames; drop --no-camera or use a "
            "tactile-only model"
        )
    from rigs.factory import make_rig

    rig = make_rig(
        cfg.rig,  # type: ignore[arg-type]
        cfg.config,
        realtime=cfg.realtime,
        camera=camera if cfg.rig == "sim" else None,
    )
    with rig:
        summary = run_fill_batch(
            rig=rig,
            estimator=estimator,
            out=cfg.out,
            target_ml=cfg.target_ml,
            runs=cfg.runs,
            seed=cfg.seed,
            flow_ml_s=cfg.flow_ml_s,
            start_ml=cfg.start_ml,
            hold_s=cfg.hold_s,
            filter_config=FilterConfig() if cfg.filter else None,
            grasp=cfg.grasp,
            manipulation=cfg.manipulation,
            grasp_eval=cfg.grasp_eval,
            grip_force_n=cfg.grip_force_n,
            grasp_table=grasp_table,
            report=lambda line: print(line, flush=True),
            stop_rule=cfg.stop_rule,
        )
    if cfg.json is not None:
        write_json_new(cfg.json, summary)
    print(_fill_lines(summary))
    stopped = summary["stopped"]
    if stopped is None:
        return EXIT_OK
    print(
        f"vt-fill: error: {stopped['log']} ended {stopped['status']} ({stopped['reason']}); "
        "the batch stopped there",
        file=sys.stderr,
    )
    return EXIT_INTERRUPTED if stopped["status"] == "interrupted" else EXIT_BAD_INPUT


def _variant_line(name: str, v: dict[str, Any]) -> str:
    e, o, a = v["error_ml"], v["overshoot_ml"], v["estimate_error_at_stop_ml"]
    ways = ", ".join(f"{n} {how.replace('_', ' ')}" for how, n in v["stopped_by"].items())
    inside = v["truth_in_interval_at_stop"]
    return (
        f"{name}: {v['complete']}/{v['runs']} complete (stopped by: {ways or 'n/a'})\n"
        f"    E = |Ve - Vg| (target against the volume after the stop) {_fmt(e['mean'], ' ml')}"
        f" (sd {_fmt(e['sd'], ' ml')}, n {e['n']}); Vg - target {_fmt(o['mean'], ' ml')} "
        f"(sd {_fmt(o['sd'], ' ml')})\n"
        f"    estimate error at the stop {_fmt(a['mean'], ' ml')} (sd {_fmt(a['sd'], ' ml')}, "
        f"n {a['n']})"
        + (
            ""
            if inside is None
            else f"; ground truth in the interval at {100 * inside:.0f} % of the stops"
        )
        + f"\n    slips in {v['runs_with_slip']}, excessive deformation "
        f"in {v['runs_with_deformation']}; grasp success {100 * v['grasp_success_rate']:.0f}%"
    )


def _fill_lines(s: dict[str, Any]) -> str:
    rule = "estimate" if s["stop_rule"] == "estimate" else "interval's lower end"
    lines = [
        f"closed-loop fills to {s['target_ml']:g} ml ({s['model_id']}), the pump stops when the "
        f"{rule} reaches the target" + (", filter on" if s["filter"] else "") + ":"
    ]
    if s["interval_ml"] is not None:
        lines.append(f"  interval: +/- {s['interval_ml']:.1f} ml at level {s['interval_level']:g}")
    if not s["camera"]:
        lines.append(
            "  camera off: the model reads no image, and the rig's tactile, gripper, pump and "
            "ground-truth streams are those it records with a camera"
        )
    for name, variant in s["variants"].items():
        lines.append("  " + _variant_line(name, variant))
    return "\n".join(lines)


def fill_main(argv: Sequence[str] | None = None) -> int:
    return run("vt-fill", _fill, argv)


if __name__ == "__main__":
    sys.exit(replay_main())
