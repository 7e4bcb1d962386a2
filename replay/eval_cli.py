"""Console entry point ``vt-eval``: score a checkpoint on labelled datasets.

Every pair of a vt-label dataset lies in the stable part of its grasp (docs/dataset.md), so the
frames scored are the stable frames. For each dataset pair the estimator gets what a replay
gives it (the stored image, the 27 tactile values, the grasp's pre-contact baseline, the grip
force), through the same :class:`replay.estimator.Estimator`, a late-fused model weighing its
heads as the estimator does (the image alone where the touch is flagged as novel); the report
gives the MAE overall and per trial, the checkpoint's interval coverage, the share of frames
the novelty calibration flags, and the skins seen, with one line naming any the checkpoint was
not trained on.

Exit 0 when it scored; 2 on bad input (one line, nothing written).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from replay import cli_common
from schemas.cli import EXIT_OK, ArgumentParser, option_values, run
from schemas.errors import ConfigError, OutputExistsError
from schemas.settings import setting

PROG = "vt-eval"
BATCH = 256
"""Pairs per network call."""


@dataclass(frozen=True, slots=True)
class EvalConfig:
    """What ``vt-eval`` was asked to do: one field per option."""

    datasets: tuple[Path, ...] = setting(option="", metavar="DATASET", help="vt-label outputs")
    model: Path = setting(metavar="CKPT", help="the model.ckpt to score")
    json: Path | None = setting(None, metavar="FILE", help="write the report as JSON (new file)")
    threads: int | None = setting(None, low=1, metavar="N", help="torch threads (default: torch's)")

    def validate(self) -> EvalConfig:
        if self.json is not None and self.json.exists():
            raise OutputExistsError(self.json, "pass another --json path")
        for path in self.datasets:
            if not path.is_dir():
                raise ConfigError(f"{path}: no such dataset folder (a vt-label output)")
        return self


def eval_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog=PROG,
        description="Score a checkpoint on labelled datasets over their stable frames: MAE "
        "overall and per trial, interval coverage, the novelty-flag rate and the skins seen.",
        quiet_help="print only the totals line",
        verbose_help="also print every field of the report",
    )

    def datasets(parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "datasets", nargs="+", type=Path, metavar="DATASET", help="vt-label output folders"
        )

    cli_common.add_config_options(p, EvalConfig, by_hand={"datasets": datasets})
    return p


@dataclass(slots=True)
class _Scored:
    trial_id: np.ndarray
    skin: np.ndarray
    pred_ml: np.ndarray
    true_ml: np.ndarray
    low_ml: np.ndarray
    high_ml: np.ndarray
    novelty: np.ndarray
    novel: np.ndarray


def score_dataset(estimator: Any, root: Path) -> _Scored:
    """The estimator on every pair of the dataset at ``root``."""
    from training.data import load_dataset
    from training.inference import predict_batch

    data = load_dataset(root)
    missing = data.manifest.trials_without_images
    if estimator.uses_image and missing:
        raise ConfigError(
            f"{root}: {len(missing)} of {data.n_trials} trials have no images (first: "
            f"{missing[0]}; recorded without a camera); {estimator.model_id} reads the camera: "
            "score a tactile-only model on it"
        )
    pairs = data.pairs
    skin_of = {t.trial_id: t.sensor_id for t in data.manifest.trials}
    n = len(pairs)
    pred = np.empty(n)
    novelty = np.full(n, math.nan)
    novel = np.zeros(n, bool)
    grip = pairs.grip_force_n
    for start in range(0, n, BATCH):
        rows = np.arange(start, min(start + BATCH, n))
        images = [pairs.image_jpeg[i] for i in rows] if estimator.uses_image else None
        tactile = pairs.tactile_ut[rows] if estimator.uses_tactile else None
        baseline = pairs.tactile_baseline_ut[rows] if estimator.needs_baseline else None
        force = None
        if estimator.reads_grip_force:
            if grip is None:
                raise ConfigError(
                    f"{root}: {estimator.model_id} reads the grip force; the dataset has none"
                )
            force = grip[rows]
        if tactile is not None:
            novelty[rows], novel[rows] = estimator.novelty_of(tactile, baseline, force)
        # a late-fused model weighs its heads as the estimator serves it: the camera's alone
        # where the touch is unfamiliar (a stored pair's image is a fresh frame)
        weights = estimator.image_weights(novel[rows], np.ones(len(rows), bool))
        volumes, _ = predict_batch(
            estimator.model,
            estimator.info,
            images,
            tactile,
            baseline_ut=baseline,
            grip_force_n=force,
            runner=estimator.runner,
            image_weight=weights,
        )
        pred[rows] = volumes
    low, high = (np.asarray(v) for v in zip(*(estimator.interval(p) for p in pred), strict=True))
    return _Scored(
        trial_id=np.asarray(pairs.trial_id, dtype=object),
        skin=np.asarray([skin_of.get(t, "") for t in pairs.trial_id], dtype=object),
        pred_ml=pred,
        true_ml=np.asarray(pairs.volume_ml, dtype=np.float64),
        low_ml=low,
        high_ml=high,
        novelty=novelty,
        novel=novel,
    )


def report(estimator: Any, scored: list[tuple[Path, _Scored]]) -> dict[str, Any]:
    """The JSON report (``mae_ml``, ``interval_coverage``, ``novel_fraction``, ``trials``,
    ``pairs``, ``per_trial``, ``skins``, ``unfamiliar_skins``)."""
    cat = {k: np.concatenate([getattr(s, k) for _, s in scored]) for k in _Scored.__slots__}
    err = np.abs(cat["pred_ml"] - cat["true_ml"])
    calibrated = np.isfinite(cat["novelty"])
    has_interval = np.isfinite(cat["low_ml"])
    per_trial = []
    for trial in dict.fromkeys(cat["trial_id"].tolist()):
        m = cat["trial_id"] == trial
        per_trial.append(
            {
                "trial_id": trial,
                "skin": str(cat["skin"][m][0]),
                "pairs": int(m.sum()),
                "mae_ml": float(err[m].mean()),
                "novel_fraction": float(cat["novel"][m].mean()) if calibrated[m].any() else None,
            }
        )
    skins = sorted({s for s in cat["skin"].tolist() if s})
    inside = (cat["low_ml"] <= cat["true_ml"]) & (cat["true_ml"] <= cat["high_ml"])
    return {
        "model_id": estimator.model_id,
        "datasets": [str(p) for p, _ in scored],
        "pairs": len(err),
        "trials": len(per_trial),
        "mae_ml": float(err.mean()) if len(err) else None,
        "interval_ml": estimator.interval_ml,
        "interval_coverage": float(inside[has_interval].mean()) if has_interval.any() else None,
        "novel_fraction": float(cat["novel"][calibrated].mean()) if calibrated.any() else None,
        "novelty_threshold": None
        if estimator.novelty is None
        else float(estimator.novelty.threshold),
        "skins": skins,
        "model_skins": estimator.skins,
        "unfamiliar_skins": estimator.unfamiliar_skins(skins),
        "per_trial": per_trial,
    }


def _fmt(value: float | None, unit: str = "") -> str:
    return "n/a" if value is None else f"{value:.2f}{unit}"


def _lines(rep: dict[str, Any], *, quiet: bool) -> list[str]:
    lines: list[str] = []
    if not quiet:
        lines.append(f"{'trial':<40} {'skin':<22} {'pairs':>5} {'MAE ml':>7} {'novel':>6}")
        for t in rep["per_trial"]:
            novel = "n/a" if t["novel_fraction"] is None else f"{100 * t['novel_fraction']:.0f}%"
            lines.append(
                f"{t['trial_id']:<40} {t['skin'] or '?':<22} {t['pairs']:>5} "
                f"{t['mae_ml']:>7.2f} {novel:>6}"
            )
    cov = rep["interval_coverage"]
    novel = rep["novel_fraction"]
    lines.append(
        f"vt-eval: {rep['model_id']} on {rep['trials']} trials, {rep['pairs']} stable frames: "
        f"MAE {_fmt(rep['mae_ml'], ' ml')}, interval coverage "
        f"{'n/a' if cov is None else f'{100 * cov:.0f} %'}, flagged as novel "
        f"{'n/a (no novelty calibration)' if novel is None else f'{100 * novel:.0f} %'}"
    )
    return lines


def _main(argv: Sequence[str] | None) -> int:
    args = eval_parser().parse_args(argv)
    values = option_values(EvalConfig, args)
    cfg = EvalConfig(**{**values, "datasets": tuple(values["datasets"])}).validate()
    from replay.estimator import Estimator

    estimator = Estimator.load(cfg.model, threads=cfg.threads)
    scored = [(root, score_dataset(estimator, root)) for root in cfg.datasets]
    rep = report(estimator, scored)
    print("\n".join(_lines(rep, quiet=args.quiet)))
    unfamiliar = cli_common.skin_line(estimator, rep["skins"])
    if unfamiliar:
        print(f"vt-eval: {unfamiliar}")
    if args.verbose:
        for key, value in rep.items():
            if key != "per_trial":
                print(f"  {key}: {value}")
    if cfg.json is not None:
        cli_common.write_json_new(cfg.json, rep)
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    return run(PROG, _main, argv)


if __name__ == "__main__":
    sys.exit(main())
