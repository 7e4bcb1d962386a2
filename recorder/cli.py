"""Console entry points of the recorder: ``vt-record``, ``vt-check``, ``vt-recover``."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from schemas.cli import (
    EXIT_BAD_INPUT,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_PROBLEMS,
    ArgumentParser,
    run,
)
from schemas.errors import LogError
from schemas.validate import check_log


def _check(argv: Sequence[str] | None) -> int:
    parser = ArgumentParser(
        prog="vt-check",
        description="Validate trial logs against the vt-liquid log format. "
        "Exit 0: all clean; 1: problems found; 2: a file is unreadable.",
    )
    parser.add_argument("logs", nargs="+", metavar="LOG", help="trial log files (.mcap)")
    parser.add_argument("-q", "--quiet", action="store_true", help="print only files with problems")
    args = parser.parse_args(argv)
    worst = EXIT_OK
    for path in args.logs:
        report = check_log(path)
        if not report.readable:
            worst = EXIT_BAD_INPUT
        elif not report.ok:
            worst = max(worst, EXIT_PROBLEMS)
        if not (args.quiet and report.ok):
            print("\n".join(report.lines()))
    return worst


def check_main(argv: Sequence[str] | None = None) -> int:
    return run("vt-check", _check, argv)


def _record_parser() -> ArgumentParser:
    parser = ArgumentParser(
        prog="vt-record",
        description="Record trials as MCAP logs (one file per trial) from the simulated rig "
        "(default) or real devices. Exit 0: every trial complete; 2: bad input, a device or the "
        "disk failed (the trial so far is kept); 130: interrupted by Ctrl-C (the trial is closed, "
        "marked interrupted).",
    )
    parser.add_argument("--rig", choices=("sim", "hardware"), default="sim", help="default: sim")
    parser.add_argument("--config", type=Path, metavar="RIG.toml", help="rig config (TOML)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="batch folder")
    parser.add_argument("--trials", type=int, metavar="N", help="trials in the batch (default 1)")
    parser.add_argument("--seed", type=int, metavar="S", help="batch seed (default 0)")
    parser.add_argument(
        "--volume",
        type=float,
        metavar="ML",
        help="pre-measured volume of every trial (static) "
        "or the start volume (fill); default: drawn per trial (static), 0 (fill)",
    )
    parser.add_argument(
        "--fill-to", type=float, metavar="ML", help="fill trials: pump to this volume (open loop)"
    )
    parser.add_argument("--flow", type=float, metavar="ML_S", help="pump flow of fill trials")
    parser.add_argument(
        "--grip-force",
        type=float,
        metavar="N",
        help="commanded grip force of every trial, N (default: the rig's, perturbed per trial "
        "on the simulated rig)",
    )
    parser.add_argument("--hold", type=float, metavar="S", help="hold time, s (default 5)")
    parser.add_argument(
        "--realtime", action="store_true", help="pace the simulated rig to the wall clock"
    )
    parser.add_argument(
        "--no-camera",
        action="store_true",
        help="simulated rig without a camera, for tactile-only evaluation: no frames are drawn, "
        "encoded or logged; every other stream is that of the rig with a camera",
    )
    parser.add_argument(
        "--resume", action="store_true", help="continue the batch in DIR (never overwrites)"
    )
    parser.add_argument(
        "--flush-interval",
        type=float,
        default=0.25,
        metavar="S",
        help="fsync at least this often; the most a crash loses (default 0.25 s)",
    )
    parser.add_argument(
        "--rerun",
        nargs="?",
        const="spawn",
        metavar="DEST",
        help="live view in Rerun: a viewer (no value), FILE.rrd, or a rerun+http:// URL",
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress display")
    return parser


def _record(argv: Sequence[str] | None) -> int:
    from recorder.batch import run_batch
    from recorder.config import RecordConfig

    args = _record_parser().parse_args(argv)
    cfg = RecordConfig(
        out=args.out,
        rig=args.rig,
        config_path=args.config,
        trials=args.trials,
        seed=args.seed,
        volume_ml=args.volume,
        fill_to_ml=args.fill_to,
        flow_ml_s=args.flow,
        grip_force_n=args.grip_force,
        hold_s=args.hold,
        realtime=args.realtime,
        camera=False if args.no_camera else None,
        resume=args.resume,
        flush_interval_s=args.flush_interval,
        rerun=args.rerun,
        quiet=args.quiet,
    )
    result = run_batch(cfg)
    if result.interrupted:
        last = result.results[-1] if result.results else None
        if last is not None and last.status == "interrupted":
            where = f": {last.metadata.trial_id} closed as interrupted ({last.path})"
        elif last is not None:
            where = f" after {last.metadata.trial_id}"
        else:
            where = " before the first trial"
        print(f"vt-record: interrupted{where}; --resume continues the batch", file=sys.stderr)
        return EXIT_INTERRUPTED
    if result.error is not None:
        print(f"vt-record: error: {result.error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not result.results and not args.quiet:
        print(f"vt-record: nothing to do: {args.out} already holds the batch", file=sys.stderr)
    return EXIT_OK


def record_main(argv: Sequence[str] | None = None) -> int:
    return run("vt-record", _record, argv)


def _recover(argv: Sequence[str] | None) -> int:
    from recorder.recover import default_output, needs_recovery, recover_log
    from schemas.log import open_log

    parser = ArgumentParser(
        prog="vt-recover",
        description="Rebuild a trial log cut short by a crash: keeps every complete chunk, "
        "rebuilds the summary, marks the trial recovered, and says how much was kept. The input "
        "is never changed. Default output: .NAME.partial -> NAME, X.mcap -> X.recovered.mcap. "
        "Exit 0: rebuilt (or already whole); 2: unreadable or nothing to keep.",
    )
    parser.add_argument("log", type=Path, metavar="LOG", help="the log to rebuild")
    parser.add_argument("-o", "--output", type=Path, metavar="OUT", help="where to write it")
    args = parser.parse_args(argv)
    try:
        log = open_log(args.log, allow_truncated=True)
    except LogError as exc:
        raise LogError(exc.path, f"{exc.detail}; cannot recover it") from None
    if not needs_recovery(log):
        print(f"{args.log}: whole ({log.status}); nothing to recover")
        return EXIT_OK
    report = recover_log(args.log, args.output or default_output(args.log))
    print(report.line())
    return EXIT_OK


def recover_main(argv: Sequence[str] | None = None) -> int:
    return run("vt-recover", _recover, argv)


if __name__ == "__main__":
    sys.exit(check_main())
