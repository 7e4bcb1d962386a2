"""Console entry point ``vt-fill``: closed-loop fills, recorded as a batch.

The fills go into a batch folder (:mod:`replay.fill`): ``fill_0000.mcap``, ... and ``batch.json``
with the batch's settings. ``--resume`` continues the batch in ``--out``: options left out take
the batch's values, options given must match them (a contradiction is one line and exit 2);
``--runs`` then says how many runs the batch should hold in total (default: the runs it holds).
Ctrl-C closes the current fill as ``interrupted`` and stops the batch (exit 130); a second
Ctrl-C stops at once. Every error is one line on stderr and exit code 2.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from replay import cli_common
from replay.cli_common import STOP_RULE_HELP, fmt
from schemas.cli import EXIT_BAD_INPUT, EXIT_INTERRUPTED, EXIT_OK, ArgumentParser, run
from schemas.errors import ConfigError, OutputExistsError
from schemas.metadata import MAX_VOLUME_ML

_DEFAULTS: dict[str, Any] = {
    "rig": "sim",
    "start_ml": 0.0,
    "hold_s": 2.0,
    "seed": 0,
    "filter": False,
    "grasp": True,
    "manipulation": False,
    "grasp_eval": False,
    "stop_rule": "estimate",
}
"""A new batch's values of the options left out (on ``--resume``: the batch's values)."""


@dataclass(frozen=True, slots=True)
class FillConfig:
    """What ``vt-fill`` was asked to do. Options left None take the batch's recorded value on
    ``--resume`` (:meth:`resolved`), or the default for a new batch."""

    model: Path
    out: Path
    """The batch folder (created; holding a batch, it needs ``--resume``)."""
    rig: str | None = None
    """"sim" (default) or "hardware"."""
    target_ml: float | None = None
    """Required for a new batch."""
    config: Path | None = None
    """Rig config TOML (required for hardware; optional [sim] settings for sim)."""
    runs: int | None = None
    """Runs the batch should hold in total (default 1; on ``--resume`` the runs it holds)."""
    flow_ml_s: float | None = None
    """Pump flow (default: the protocol's 5 ml/s)."""
    start_ml: float | None = None
    """Volume in the cup before the fill (default 0 ml)."""
    hold_s: float | None = None
    """Settling hold after the fill (default 2 s)."""
    seed: int | None = None
    """Batch seed (default 0); fill ``i``'s seed derives from it and ``i``."""
    filter: bool | None = None
    grasp: bool | None = None
    """Send grasp-plan changes to the gripper (eq. 4.2; default on)."""
    manipulation: bool | None = None
    """Carry the cup after the fill (the manipulation move of the grasp evaluation)."""
    grasp_eval: bool | None = None
    """Run every fill twice, with and without the grasp controller, each with the carry move."""
    grip_force_n: float | None = None
    """Nominal grip force of every trial, N (default: the rig's); the plans scale around it."""
    json: Path | None = None
    threads: int | None = None
    realtime: bool = False
    stop_rule: str | None = None
    """The pump law: ``estimate`` (eq. 4.1, default) or ``interval`` (the interval's lower end)."""
    camera: bool | None = None
    """The simulated rig's camera: None: off for a model that reads no image (nothing it uses
    is lost, and fills run several times faster), on otherwise; ``--camera`` / ``--no-camera``
    force it."""
    resume: bool = False

    def validate(self) -> FillConfig:
        """Check the options as given (before anything is loaded), then a new batch's folder."""
        if self.rig not in (None, "sim", "hardware"):
            raise ConfigError(f"--rig must be 'sim' or 'hardware', got {self.rig!r}")
        if self.rig == "hardware" and self.config is None:
            raise ConfigError("--rig hardware needs --config RIG.toml (see docs/hardware.md)")
        if self.rig == "hardware" and self.camera is False:
            raise ConfigError(
                "--no-camera applies to the simulated rig only (a hardware rig records its camera)"
            )
        if self.stop_rule is not None:
            cli_common.check_stop_rule(self.stop_rule)
        cli_common.check_finite(self.target_ml, "--target")
        cli_common.check_finite(self.start_ml, "--start-ml")
        if self.target_ml is None and not self.resume:
            raise ConfigError("--target ML is required (unless --resume continues a batch)")
        if self.target_ml is not None and not (
            (self.start_ml or 0.0) < self.target_ml <= MAX_VOLUME_ML
        ):
            raise ConfigError(
                f"--target {self.target_ml:g} must lie above the start volume "
                f"({self.start_ml or 0.0:g} ml) and at most {MAX_VOLUME_ML:g} ml"
            )
        if self.runs is not None and self.runs < 1:
            raise ConfigError(f"--runs {self.runs}: give 1 or more")
        if self.flow_ml_s is not None and not (
            math.isfinite(self.flow_ml_s) and self.flow_ml_s > 0
        ):
            raise ConfigError(f"--flow-ml-s {self.flow_ml_s}: give a positive flow")
        if self.grip_force_n is not None and not (
            math.isfinite(self.grip_force_n) and self.grip_force_n > 0
        ):
            raise ConfigError(f"--grip-force-n {self.grip_force_n}: give a positive force")
        if self.hold_s is not None and not 0 <= self.hold_s <= 3600:
            raise ConfigError(f"--hold-s {self.hold_s}: give 0 to 3600 s")
        if self.seed is not None and not 0 <= self.seed < 2**63:
            raise ConfigError(f"--seed {self.seed}: give a non-negative integer below 2**63")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"--threads {self.threads}: give 1 or more")
        from replay.fill_batch import refuse_unless_resume

        refuse_unless_resume(self.out, resume=self.resume)
        if self.json is not None and self.json.exists():
            raise OutputExistsError(self.json, "pass another --json path")
        return self

    def resolved(self, stored: Any | None) -> FillConfig:
        """Every option left None: the resumed batch's value (``stored``, its
        :class:`replay.fill.FillSettings`), else the default of a new batch."""
        values: dict[str, Any] = {}
        for key in (*_DEFAULTS, "target_ml", "flow_ml_s", "grip_force_n", "camera"):
            if getattr(self, key) is not None:
                continue
            if stored is not None:
                values[key] = getattr(stored, key)
            elif key in _DEFAULTS:
                values[key] = _DEFAULTS[key]
        resolved = dataclasses.replace(self, **values)
        if stored is not None and resolved.rig == "hardware" and self.config is None:
            raise ConfigError("--resume of a hardware batch needs --config RIG.toml")
        return resolved


def _fill_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="vt-fill",
        description="Closed-loop fills: the estimator stops the pump at the target and adjusts "
        "the grip; every fill is recorded as a trial log of a batch (--out: fill_NNNN.mcap and "
        "batch.json with the batch's settings). --resume continues a batch: options left out "
        "take its values, options given must match them. Ctrl-C closes the current fill as "
        "interrupted and stops the batch (exit 130).",
    )
    p.add_argument("--rig", choices=("sim", "hardware"), help="rig (default sim)")
    p.add_argument("--config", type=Path, metavar="RIG.toml", help="rig config")
    p.add_argument("--model", type=Path, required=True, metavar="CKPT", help="vt-train model.ckpt")
    p.add_argument("--target", type=float, metavar="ML", dest="target_ml", help="volume to stop at")
    p.add_argument(
        "--runs", type=int, metavar="N", help="runs in the batch (default 1; --resume: its runs)"
    )
    p.add_argument("--flow-ml-s", type=float, metavar="F", help="pump flow (default 5 ml/s)")
    p.add_argument("--start-ml", type=float, metavar="V", help="volume before (default 0)")
    p.add_argument("--hold-s", type=float, metavar="S", help="hold after the fill (default 2)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="batch folder")
    p.add_argument("--seed", type=int, help="batch seed (default 0)")
    p.add_argument(
        "--filter", action="store_true", default=None, help="causal Kalman filter on the estimates"
    )
    p.add_argument(
        "--no-grasp", dest="grasp", action="store_false", default=None, help="no grasp changes"
    )
    p.add_argument(
        "--manipulation", action="store_true", default=None, help="carry the cup after the fill"
    )
    p.add_argument(
        "--grasp-eval",
        action="store_true",
        default=None,
        help="every run twice, with and without the grasp controller, with the carry move",
    )
    p.add_argument(
        "--grip-force-n", type=float, metavar="F", help="nominal grip force (default: the rig's)"
    )
    p.add_argument("--stop-rule", choices=("estimate", "interval"), help=STOP_RULE_HELP)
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
    p.add_argument(
        "--resume", action="store_true", help="continue the batch in --out (never overwrites)"
    )
    return p


def _fill(argv: Sequence[str] | None) -> int:
    given = FillConfig(**vars(_fill_parser().parse_args(argv))).validate()
    from replay.estimator import Estimator
    from replay.fill import read_fill_settings, run_fill_batch
    from replay.filters import FilterConfig

    stored = read_fill_settings(given.out) if given.resume else None
    cfg = given.resolved(stored)
    if cfg.target_ml is None:
        raise ConfigError(f"--target ML is required: {cfg.out} holds no fill batch to resume")
    assert cfg.rig is not None and cfg.stop_rule is not None
    grasp_table = None
    if cfg.config is not None:
        from rigs.hardware.config import load_rig_config

        grasp_table = load_rig_config(cfg.config).grasp or None
    estimator = Estimator.load(cfg.model, threads=cfg.threads)
    cli_common.check_interval(cfg.stop_rule, estimator)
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
            seed=int(cfg.seed or 0),
            flow_ml_s=cfg.flow_ml_s,
            start_ml=float(cfg.start_ml or 0.0),
            hold_s=float(cfg.hold_s if cfg.hold_s is not None else 2.0),
            filter_config=FilterConfig() if cfg.filter else None,
            grasp=bool(cfg.grasp),
            manipulation=bool(cfg.manipulation),
            grasp_eval=bool(cfg.grasp_eval),
            grip_force_n=cfg.grip_force_n,
            grasp_table=grasp_table,
            report=lambda line: print(line, flush=True),
            stop_rule=cfg.stop_rule,
            resume=cfg.resume,
        )
    if cfg.json is not None:
        cli_common.write_json_new(cfg.json, summary)
    print(_fill_lines(summary))
    stopped = summary["stopped"]
    if stopped is None:
        if not summary["runs_detail"]:
            print(f"vt-fill: nothing to do: {cfg.out} already holds the batch", file=sys.stderr)
        return EXIT_OK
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


def _variant_line(name: str, v: dict[str, Any]) -> str:
    e, o, a = v["error_ml"], v["overshoot_ml"], v["estimate_error_at_stop_ml"]
    ways = ", ".join(f"{n} {how.replace('_', ' ')}" for how, n in v["stopped_by"].items())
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
    if s["skipped"]:
        lines.append(f"  batch {s['batch_id']}: {s['skipped']} fills already recorded, skipped")
    for name, variant in s["variants"].items():
        if variant["runs"]:
            lines.append("  " + _variant_line(name, variant))
    return "\n".join(lines)


def fill_main(argv: Sequence[str] | None = None) -> int:
    return run("vt-fill", _fill, argv)
