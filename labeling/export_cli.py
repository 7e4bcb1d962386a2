"""Console entry point ``vt-export``: a vt-liquid dataset in another dataset format.

Exit codes: 0 exported; 1 exported, but some trials were left out (one line each on stderr);
2 bad arguments, an unreadable dataset or an ``--out`` that exists (one line, nothing written).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from labeling.lerobot import CODEBASE_VERSION, export_lerobot
from schemas.cli import EXIT_OK, EXIT_PROBLEMS, ArgumentParser, run

PROG = "vt-export"
FORMATS = ("lerobot",)


def export_parser() -> ArgumentParser:
    parser = ArgumentParser(
        prog=PROG,
        description="Write a vt-label dataset in another format: --format lerobot (the default "
        f"and only one) gives a LeRobot dataset (format {CODEBASE_VERSION}: one episode per "
        "trial, split where the labeler dropped pairs; one frame per pair; the pump and grip "
        "commands as action) with a dataset card. Never overwrites: --out "
        "must not exist. Exit 0: exported; 1: some trials left out (one line each); 2: bad "
        "arguments.",
        quiet_help="print only problems",
        verbose_help="also print the tasks, one line each",
    )
    parser.add_argument("dataset", type=Path, metavar="DATASET", help="a vt-label dataset folder")
    parser.add_argument(
        "--format",
        choices=FORMATS,
        default=FORMATS[0],
        help=f"the output format (default {FORMATS[0]}: LeRobot {CODEBASE_VERSION})",
    )
    parser.add_argument(
        "--out", required=True, type=Path, metavar="DIR", help="the new folder to write (required)"
    )
    parser.add_argument(
        "--robot-type",
        metavar="NAME",
        help="info.json's robot_type (default vt_liquid_ and the trials' rig kinds)",
    )
    return parser


def _main(argv: Sequence[str] | None) -> int:
    args = export_parser().parse_args(argv)
    report = export_lerobot(args.dataset, args.out, robot_type=args.robot_type)
    for line in report.skipped:
        print(f"{PROG}: left out {line}", file=sys.stderr)
    if not args.quiet:
        split = f", {len(report.split_trials)} split at gaps" if report.split_trials else ""
        print(
            f"{report.episodes} episodes ({report.trials} trials{split}), {report.frames} "
            f"frames, {len(report.tasks)} tasks, {report.data_files} data files -> {args.out} "
            f"(LeRobot {CODEBASE_VERSION})"
        )
    if not report.actions:
        print(
            f"{PROG}: no action feature: the dataset predates version 1.4 and holds no pump or "
            "grip commands (relabel its logs with vt-label to add them)",
            file=sys.stderr,
        )
    if args.verbose:
        for index, task in enumerate(report.tasks):
            print(f"  task {index}: {task}")
    return EXIT_PROBLEMS if report.skipped else EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    return run(PROG, _main, argv)


if __name__ == "__main__":
    sys.exit(main())
