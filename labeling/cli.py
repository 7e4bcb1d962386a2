"""Console entry point ``vt-label``.

Exit codes: 0 every log labeled; 1 the dataset was written but some logs were skipped, or
trials labeled with other settings were left out of the manifest (one line each on stderr), or
the trials disagree; 2 bad arguments, no inputs or an unusable ``--out`` (one line, nothing
written).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from labeling.config import LabelConfig
from labeling.export import label_dataset
from schemas.cli import EXIT_OK, EXIT_PROBLEMS, ArgumentParser, add_options, option_values, run

PROG = "vt-label"


def label_parser() -> ArgumentParser:
    parser = ArgumentParser(
        prog=PROG,
        description="Pair tactile frames with camera frames, give each pair its ground-truth "
        "volume and 10 ml class, and write a Parquet dataset with a manifest. Labeling into an "
        "existing dataset adds and updates trials: logs already labeled with the same settings "
        "are skipped, and trials whose logs are not among the inputs stay (--prune removes "
        "them). Exit 0: every log labeled; 1: some logs skipped or trials left out of the "
        "manifest (one line each); 2: bad arguments or output folder.",
        quiet_help="print only problems and the summary",
        verbose_help="also print every trial's accounting (tactile frames = pairs + unpaired + "
        "filtered)",
    )
    parser.add_argument("inputs", nargs="+", metavar="LOG_OR_DIR", help="trial logs or folders")
    parser.add_argument(
        "--out", required=True, type=Path, metavar="DATASET", help="dataset folder (required)"
    )
    add_options(parser, LabelConfig)
    return parser


def _main(argv: Sequence[str] | None) -> int:
    args = label_parser().parse_args(argv)
    config = LabelConfig(**option_values(LabelConfig, args)).validate()
    report = label_dataset(
        args.inputs,
        out=args.out,
        config=config,
        on_trial=None if args.quiet else (lambda line: print(line, flush=True)),
    )
    if not args.quiet:
        for name in report.removed:
            print(f"removed {name}: its log is not among the inputs (--prune)")
    for line in report.notes:
        print(f"{PROG}: note: {line}", file=sys.stderr)
    for line in report.problems:
        print(f"{PROG}: {line}", file=sys.stderr)
    m = report.manifest
    no_image = len(m.trials_without_images)
    images = (
        ""
        if not no_image
        else " (no images: tactile only)"
        if no_image == len(m.trials)
        else f" ({no_image} trials without images)"
    )
    summary = (
        f"{len(m.trials)} trials, {m.n_pairs} pairs{images}, {m.n_classes} classes -> {args.out} "
        f"({len(report.labeled)} labeled, {len(report.unchanged)} unchanged"
    )
    if report.kept:
        summary += f", {len(report.kept)} kept whose logs are not among the inputs"
    if report.removed:
        summary += f", {len(report.removed)} removed by --prune"
    if report.problems:
        summary += f", {len(report.problems)} problems"
    if args.verbose:
        for e in m.trials:
            print(
                f"  {e.trial_id} ({e.scenario}, {e.status}): {e.n_tactile} tactile frames = "
                f"{e.n_pairs} pairs + {e.n_unpaired} unpaired + {e.n_filtered} filtered"
            )
    print(summary + ")")
    return EXIT_PROBLEMS if report.problems else EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    return run(PROG, _main, argv)


if __name__ == "__main__":
    sys.exit(main())
