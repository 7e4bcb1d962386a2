"""Console entry point ``vt-fill``: closed-loop fills, recorded as a batch.

The fills go into a batch folder (:mod:`replay.fill`): ``fill_0000.mcap``, ... and ``batch.json``
with the batch's settings. ``--resume`` continues the batch in ``--out``: options left out take
the batch's values, options given must match them (a contradiction is one line and exit 2);
``--trials`` then says how many fills the batch should hold in total (default: the fills it
holds).
Ctrl-C closes the current fill as ``interrupted`` and stops the batch (exit 130); a second
Ctrl-C stops at once. Every error is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from recorder.config import RIG_CONFIG_HELP
from recorder.pour import check_fill_target
from replay import cli_common
from replay.cli_common import EARLY_STOPS, fill_stop_words, fmt
from rigs.factory import check_rig_options
from schemas.cli import (
    EXIT_BAD_INPUT,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_PROBLEMS,
    ArgumentParser,
    option_values,
    run,
    show_required,
)
from schemas.errors import ConfigError, OutputExistsError
from schemas.settings import setting, settings_of

T = TypeVar("T")


@dataclass(frozen=True, slots=True, kw_only=True)
class FillConfig:
    """What ``vt-fill`` was asked to do: one field per option (the options are generated from
    the fields, in this order). An option left out is None: on ``--resume`` it takes the batch's
    recorded value, for a new batch the field's default (:meth:`resolved`)."""

    rig: str | None = setting(
        "sim", choices=("sim", "hardware"), help="the simulated rig or real devices"
    )
    """"sim" (the simulated rig) or "hardware" (real devices, from ``--config``)."""
    config: Path | None = setting(None, metavar="RIG.toml", help=RIG_CONFIG_HELP)
    """Rig config TOML (required for hardware; optional [sim] settings for sim)."""
    model: Path = setting(**cli_common.MODEL_OPTION)
    target_ml: float | None = setting(
        None,
        **cli_common.TARGET_OPTION,
        help="volume to stop at (required for a new batch; --resume: the batch's)",
    )
    """The volume the pump stops at; required for a new batch (above ``start_ml``, within the
    labelled range: :func:`recorder.pour.check_fill_target`)."""
    runs: int | None = setting(
        None,
        option="--runs",
        metavar="N",
        low=1,
        help="trials (fills) in the batch, each recorded twice with --grasp-eval (default: 1; "
        "--resume: the trials it holds)",
    )
    """Runs the batch should hold in total (default 1; on ``--resume`` the runs it holds);
    ``--trials``, as vt-record's count (``--runs`` still parses)."""
    flow_ml_s: float | None = setting(
        None,
        metavar="ML_S",
        unit="ml/s",
        above=0.0,
        expect="a positive flow in ml/s",
        help="pump flow (default: the protocol's 5)",
    )
    """Pump flow (None: the protocol's 5 ml/s)."""
    start_ml: float | None = setting(
        0.0, metavar="ML", unit="ml", low=0.0, help="volume in the cup before the fill"
    )
    """Volume in the cup before the fill."""
    hold_s: float | None = setting(
        2.0,
        metavar="S",
        unit="s",
        low=0.0,
        high=3600.0,
        help="settling hold after the fill, before the final volume is read; shorter than "
        "vt-record's 5 s, which a static trial's labelled stable part needs (default 2)",
    )
    """Settling hold after the fill."""
    out: Path = setting(metavar="DIR", help="batch folder")
    """The batch folder (created; holding a batch, it needs ``--resume``)."""
    seed: int | None = setting(
        0,
        low=0,
        below=2**63,
        expect="a non-negative integer below 2**63",
        metavar="SEED",
        help="batch seed; per-fill seeds derive from it",
    )
    """Batch seed; fill ``i``'s seed derives from it and ``i``."""
    filter: bool | None = setting(
        False, help="causal Kalman filter on the estimates (default off: the paper's single step)"
    )
    grasp: bool | None = setting(True, option="--no-grasp", help="no grasp changes")
    """Send grasp-plan changes to the gripper (eq. 4.2)."""
    manipulation: bool | None = setting(False, help="carry the cup after the fill")
    """Carry the cup after the fill (the manipulation move of the grasp evaluation)."""
    grasp_eval: bool | None = setting(
        False, help="every run twice, with and without the grasp controller, with the carry move"
    )
    """Run every fill twice, with and without the grasp controller, each with the carry move."""
    grip_force_n: float | None = setting(
        None,
        metavar="FORCE_N",
        unit="N",
        above=0.0,
        help="nominal grip force (default: the rig's nominal force)",
    )
    """Nominal grip force of every trial (None: the rig's); the plans scale around it."""
    stop_rule: str | None = setting("estimate", **cli_common.STOP_RULE_OPTION)
    """The pump law: ``estimate`` (eq. 4.1) or ``interval`` (the interval's lower end)."""
    stop_lead_s: float | None = setting(0.0, **cli_common.STOP_LEAD_OPTION)
    """The pump law's lead, s (0: eq. 4.1)."""
    stop_confirm: int | None = setting(1, **cli_common.STOP_CONFIRM_OPTION)
    """Consecutive "off" steps before the pump stops (1: eq. 4.1)."""
    camera: bool | None = setting(None)
    """The simulated rig's camera: None: off for a model that reads no image (nothing it uses
    is lost, and fills run several times faster), on otherwise; ``--camera`` / ``--no-camera``
    force it (two flags for one field: :func:`_camera_options`)."""
    json: Path | None = setting(None, **cli_common.JSON_OPTION)
    threads: int | None = setting(
        1,
        **{
            **cli_common.THREADS_OPTION,
            "help": "torch threads; not torch's one per core, as one thread keeps each estimate "
            "inside the tactile period on a busy CPU (default 1)",
        },
    )
    """torch intra-op threads: 1 by default, which docs/benchmarks.md ("Estimator runtimes")
    measured keeping the latency tail an order of magnitude shorter than 2 threads whenever
    another process competes for the cores."""
    runtime: str = setting("auto", **cli_common.RUNTIME_OPTION)
    """The estimator's inference runtime (:mod:`training.runtimes`)."""
    priority: str = setting("normal", **cli_common.PRIORITY_OPTION)
    """How each estimate is scheduled (:data:`training.runtime_names.PRIORITIES`)."""
    min_latency_s: float = setting(0.0, **cli_common.MIN_LATENCY_OPTION)
    """Every estimate takes at least this long, s (0: as fast as it runs): a slower computer,
    to see what missed tactile periods do to a fill."""
    realtime: bool = setting(False, help="pace the simulated rig to the clock")
    resume: bool = setting(False, help="continue the batch in --out (never overwrites)")

    def validate(self) -> FillConfig:
        """Check the options as given (before anything is loaded), then a new batch's folder.
        The ranges and choices are the fields' metadata; the checks here join fields."""
        cli_common.check_config(self)
        check_rig_options(self.rig, self.config, camera=self.camera)
        if self.target_ml is None and not self.resume:
            raise ConfigError("--target-ml ML is required (unless --resume continues a batch)")
        if self.target_ml is not None:
            check_fill_target(self.target_ml, start_ml=_known(self.resolved(None).start_ml))
        from replay.fill_batch import refuse_unless_resume

        refuse_unless_resume(self.out, resume=self.resume)
        if self.json is not None and self.json.exists():
            raise OutputExistsError(self.json, "pass another --json path")
        return self

    def resolved(self, stored: Any | None) -> FillConfig:
        """Every option left None: the resumed batch's value (``stored``, its
        :class:`replay.fill.FillSettings`, which records every field the two share), else the
        field's default (a new batch's; None for the target and the camera, which are decided
        later)."""
        recorded = {f.name for f in dataclasses.fields(stored)} if stored is not None else set()
        values = {
            s.name: getattr(stored, s.name) if s.name in recorded else s.default
            for s in settings_of(FillConfig)
            if getattr(self, s.name) is None
        }
        resolved = dataclasses.replace(self, **values)
        if stored is not None and resolved.rig == "hardware" and self.config is None:
            raise ConfigError("--resume of a hardware batch needs --config RIG.toml")
        return resolved


def _known(value: T | None) -> T:
    """A value :meth:`FillConfig.resolved` has filled in."""
    assert value is not None
    return value


def _camera_options(parser: argparse.ArgumentParser) -> None:
    """``--camera`` / ``--no-camera``: the two values :attr:`FillConfig.camera` can be forced
    to, one excluding the other (left out: None, decided by the model)."""
    camera = parser.add_mutually_exclusive_group()
    camera.add_argument(
        "--camera",
        dest="camera",
        action="store_true",
        help="simulated rig: record camera frames even for a model that reads none (default: "
        "frames only for a model that reads images)",
    )
    camera.add_argument(
        "--no-camera",
        dest="camera",
        action="store_false",
        help="simulated rig: no camera frames (the default for a model that reads no image)",
    )


def fill_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="vt-fill",
        description="Closed-loop fills: the estimator stops the pump at the target and adjusts "
        "the grip; every fill is recorded as a trial log of a batch (--out: fill_NNNN.mcap and "
        "batch.json with the batch's settings). --resume continues a batch: options left out "
        "take its values, options given must match them. Ctrl-C closes the current fill as "
        "interrupted and stops the batch (exit 130).",
        quiet_help="no line per fill: only errors and the batch's summary",
        verbose_help="also each fill's log, how it ended and its grasp-plan changes",
    )
    cli_common.add_config_options(p, FillConfig, by_hand={"camera": _camera_options})
    show_required(p, "target_ml")  # a new batch needs it; --resume takes the batch's
    return p


def _fill(argv: Sequence[str] | None) -> int:
    args = fill_parser().parse_args(argv)
    given = FillConfig(**option_values(FillConfig, args)).validate()
    from replay.estimator import Estimator
    from replay.fill import read_fill_settings, run_fill_batch
    from replay.filters import FilterConfig

    stored = read_fill_settings(given.out) if given.resume else None
    cfg = given.resolved(stored)
    if cfg.target_ml is None:
        raise ConfigError(f"--target-ml ML is required: {cfg.out} holds no fill batch to resume")
    grasp_table = None
    if cfg.config is not None:
        from rigs.hardware.config import load_rig_config

        rig_kind = _known(cfg.rig)
        grasp_table = load_rig_config(cfg.config, rig=rig_kind).grasp or None  # type: ignore[arg-type]
    estimator = Estimator.load(
        cfg.model,
        threads=cfg.threads,
        runtime=cfg.runtime,
        min_latency_s=cfg.min_latency_s,
        priority=cfg.priority,
    )
    stop_rule = _known(cfg.stop_rule)
    cli_common.check_interval(stop_rule, estimator)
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
        _known(cfg.rig),  # type: ignore[arg-type]
        cfg.config,
        realtime=cfg.realtime,
        camera=camera if cfg.rig == "sim" else None,
    )
    with rig:
        unfamiliar = cli_common.skin_line(estimator, [rig.tactile.sensor_id])
        if unfamiliar:
            print(f"vt-fill: {unfamiliar}", file=sys.stderr)
        summary = run_fill_batch(
            rig=rig,
            estimator=estimator,
            out=cfg.out,
            target_ml=cfg.target_ml,
            runs=cfg.runs,
            seed=_known(cfg.seed),
            flow_ml_s=cfg.flow_ml_s,
            start_ml=_known(cfg.start_ml),
            hold_s=_known(cfg.hold_s),
            filter_config=FilterConfig() if cfg.filter else None,
            grasp=_known(cfg.grasp),
            manipulation=_known(cfg.manipulation),
            grasp_eval=_known(cfg.grasp_eval),
            grip_force_n=cfg.grip_force_n,
            grasp_table=grasp_table,
            report=None if args.quiet else (lambda line: print(line, flush=True)),
            stop_rule=stop_rule,
            stop_lead_s=_known(cfg.stop_lead_s),
            stop_confirm=_known(cfg.stop_confirm),
            resume=cfg.resume,
        )
    if cfg.json is not None:
        cli_common.write_json_new(cfg.json, summary)
    print(_fill_lines(summary))
    if args.verbose:
        print("\n".join(_run_lines(summary["runs_detail"])))
    stopped = summary["stopped"]
    if stopped is None:
        if not summary["runs_detail"]:
            print(f"vt-fill: nothing to do: {cfg.out} already holds the batch", file=sys.stderr)
        early = [r for r in summary["runs_detail"] if r["fill_stop"] in EARLY_STOPS]
        for r in early:
            print(
                f"vt-fill: {r['log']}: pump stopped early ({fill_stop_words(r['fill_stop'])}): "
                f"{r['reason']}"
            )
        if summary["runs_detail"]:
            print(_written_line(summary["runs_detail"], cfg.out))
        return EXIT_PROBLEMS if early else EXIT_OK
    if stopped["status"] == "interrupted":
        where = (
            " before the next fill"
            if stopped["log"] is None
            else f": {stopped['log']} closed as interrupted"
        )
        print(f"vt-fill: interrupted{where}; --resume continues the batch", file=sys.stderr)
        return EXIT_INTERRUPTED
    print(
        f"vt-fill: error: {stopped['log']} ended {stopped['status']} ({stopped['reason']}); "
        "the batch stopped there",
        file=sys.stderr,
    )
    return EXIT_BAD_INPUT


def _after_stop_line(v: dict[str, Any]) -> str:
    """Vg - target split in two: the estimate against the truth at the stopping frame (signed),
    and what reached the cup after the stop (docs/results.md); empty without a ground truth."""
    signed, after = v.get("estimate_minus_truth_at_stop_ml"), v.get("after_stop_ml")
    if not signed or not after or not signed["n"] or not after["n"]:
        return ""
    secs = v.get("after_stop_s") or {}
    lead = f" ({secs['mean']:.2f} s of the commanded flow)" if secs.get("n") else ""
    side = "above" if signed["mean"] >= 0 else "below"
    return (
        f"\n    at the stop the estimate was {abs(signed['mean']):.1f} ml {side} the truth "
        f"(mean); after the stop {after['mean']:.1f} ml more reached the cup{lead}"
    )


def _variant_line(name: str, v: dict[str, Any]) -> str:
    e, o, a = v["error_ml"], v["overshoot_ml"], v["estimate_error_at_stop_ml"]
    ways = ", ".join(f"{n} {fill_stop_words(how)}" for how, n in v["stopped_by"].items())
    inside = v["truth_in_interval_at_stop"]
    return (
        f"{name}: {v['complete']}/{v['runs']} complete (stopped by: {ways or 'n/a'})\n"
        f"    E = |Ve - Vg| (target against the volume after the stop) {fmt(e['mean'], ' ml')}"
        f" (sd {fmt(e['sd'], ' ml')}, n {e['n']}); Vg - target {fmt(o['mean'], ' ml')} "
        f"(sd {fmt(o['sd'], ' ml')})\n"
        f"    estimate error at the stop {fmt(a['mean'], ' ml')} (sd {fmt(a['sd'], ' ml')}, "
        f"n {a['n']})"
        + (
            ""
            if inside is None
            else f"; ground truth in the interval at {100 * inside:.0f} % of the stops"
        )
        + _after_stop_line(v)
        + f"\n    slips in {v['runs_with_slip']}, excessive deformation "
        f"in {v['runs_with_deformation']}; grasp success {100 * v['grasp_success_rate']:.0f}%; "
        f"missed periods {v['missed_periods']} of {v['steps']} steps"
    )


def _run_lines(runs: list[dict[str, Any]]) -> list[str]:
    """``-v``: one line per fill of this invocation."""
    return [
        f"  {r['log']}: {r['status']}, stopped by {fill_stop_words(r['fill_stop'])}, "
        f"grasp plans: {', '.join(r['plan_changes']) or 'none'}"
        for r in runs
    ]


def _written_line(runs: list[dict[str, Any]], out: Path) -> str:
    """What vt-fill wrote: ``vt-fill: wrote 4 fill logs in fills/ (stopped: 4 by controller)``."""
    endings = Counter(fill_stop_words(r["fill_stop"]) for r in runs)
    words = ", ".join(
        f"{n} by {e}" if e == "controller" else f"{n} {e}" for e, n in endings.items()
    )
    n = len(runs)
    return f"vt-fill: wrote {n} fill log{'' if n == 1 else 's'} in {out} (stopped: {words})"


def _fill_lines(s: dict[str, Any]) -> str:
    rule = "estimate" if s["stop_rule"] == "estimate" else "interval's lower end"
    lines = [
        f"closed-loop fills to {s['target_ml']:g} ml ({s['model_id']}), the pump stops when the "
        f"{rule}"
        + (f" plus {s['stop_lead_s']:g} s of flow" if s.get("stop_lead_s") else "")
        + " reaches the target"
        + (f" on {s['stop_confirm']} consecutive steps" if s.get("stop_confirm", 1) > 1 else "")
        + (", filter on" if s["filter"] else "")
        + ":"
    ]
    if s["interval_ml"] is not None:
        lines.append(f"  interval: +/- {s['interval_ml']:.1f} ml at level {s['interval_level']:g}")
    lines.append(
        f"  estimator: runtime {s['runtime']}, {s['threads']} thread(s)"
        + (", SCHED_FIFO" if s["priority"] == "fifo" else "")
        + (f", at least {s['min_latency_s']:g} s per estimate" if s["min_latency_s"] else "")
        + f"; missed tactile periods (a step slower than the period): {s['missed_periods']}"
    )
    if not s["camera"]:
        lines.append(
            "  camera off: the model reads no image, and the rig's tactile, gripper, pump and "
            "ground-truth streams are those it records with a camera"
        )
    if s["skipped"]:
        lines.append(f"  batch {s['batch_id']}: {s['skipped']} fills already recorded, skipped")
    for name, variant in s["variants"].items():
        if variant["runs"]:
            lines.append("  " + _variant_line(name, variant))
    return "\n".join(lines)


def fill_main(argv: Sequence[str] | None = None) -> int:
    return run("vt-fill", _fill, argv)
