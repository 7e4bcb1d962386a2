"""Console entry point ``vt-label``.

Exit codes: 0 every log labeled; 1 the dataset was written but some logs were skipped (one
line each on stderr) or the trials disagree; 2 bad arguments, no inputs or an unusable
``--out`` (one line, nothing written).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from labeling.config import EVENT_MODES, LabelConfig
from labeling.contract import IMAGE_FITS, IMAGE_ROIS
from labeling.export import label_dataset
from schemas.cli import EXIT_OK, EXIT_PROBLEMS, ArgumentParser, run

PROG = "vt-label"


def _parser() -> ArgumentParser:
    d = LabelConfig()
    parser = ArgumentParser(
        prog=PROG,
        description="Pair tactile frames with camera frames, give each pair its ground-truth "
        "volume and 10 ml class, and write a Parquet dataset with a manifest. Re-running "
        "skips logs already labeled with the same settings. Exit 0: every log labeled; 1: some "
        "logs skipped (one line each); 2: bad arguments or output folder.",
    )
    parser.add_argument("inputs", nargs="+", metavar="LOG_OR_DIR", help="trial logs or folders")
    parser.add_argument("--out", required=True, type=Path, metavar="DATASET", help="dataset folder")
    parser.add_argument(
        "--tolerance-ms",
        type=float,
        metavar="MS",
        default=d.tolerance_ms,
        help=f"largest tactile-camera time offset in a pair (default {d.tolerance_ms:g})",
    )
    parser.add_argument(
        "--jobs", "-j", type=int, default=d.jobs, metavar="N", help="worker processes (default 1)"
    )
    parser.add_argument(
        "--settle-s",
        type=float,
        metavar="S",
        default=d.settle_s,
        help=f"skip this long after the hold/fill phase starts (default {d.settle_s:g})",
    )
    parser.add_argument(
        "--event-window-s",
        type=float,
        metavar="S",
        default=d.event_window_s,
        help=f"flag pairs this close to a slip/deformation (default {d.event_window_s:g})",
    )
    parser.add_argument(
        "--events",
        choices=EVENT_MODES,
        default=d.events,
        help="mark flagged pairs in the flags column, or exclude them (default mark)",
    )
    parser.add_argument(
        "--max-volume-ml",
        type=float,
        metavar="ML",
        default=None,
        help="labelled range for the class count (default: the trials' metadata)",
    )
    parser.add_argument(
        "--image-fit",
        choices=IMAGE_FITS,
        default=d.image_fit,
        help="resize the whole frame to the square (squash, default) or centre-crop it first (crop)",
    )
    parser.add_argument(
        "--image-roi",
        choices=IMAGE_ROIS,
        default=d.image_roi,
        help="cut frames to the log's camera region before fitting them (log, default; logs "
        "without one keep the whole frame) or never (none: the paper's whole-frame dataset)",
    )
    parser.add_argument(
        "-q", "--quiet", action="store_true", help="print only problems and the summary"
    )
    return parser


def _main(argv: Sequence[str] | None) -> int:
    args = _parser().parse_args(argv)
    config = LabelConfig(
        tolerance_ms=args.tolerance_ms,
        settle_s=args.settle_s,
        event_window_s=args.event_window_s,
        events=args.events,
        max_volume_ml=args.max_volume_ml,
        image_fit=args.image_fit,
        image_roi=args.image_roi,
        jobs=args.jobs,
    ).validate()
    report = label_dataset(
        args.inputs,
        out=args.out,
        config=config,
        on_trial=None if args.quiet else (lambda line: print(line, flush=True)),
    )
    for line in report.notes:
        print(f"{PROG}: note: {line}", file=sys.stderr)
    for line in report.problems:
        print(f"{PROG}: {line}", file=sys.stderr)
    m = report.manifest
    summary = (
        f"{len(m.trials)} trials, {m.n_pairs} pairs, {m.n_classes} classes -> {args.out} "
        f"({len(report.labeled)} labeled, {len(report.unchanged)} unchanged"
    )
    if report.removed:
        summary += f", {len(report.removed)} stale trial files removed"
    if report.problems:
        summary += f", {len(report.problems)} problems"
    print(summary + ")")
    return EXIT_PROBLEMS if report.problems else EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    return run(PROG, _main, argv)


if __name__ == "__main__":
    sys.exit(main())
