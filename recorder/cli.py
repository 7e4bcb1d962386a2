"""Console entry points of the recorder: ``vt-record``, ``vt-check``, ``vt-recover``."""

from __future__ import annotations

import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from schemas.cli import (
    EXIT_BAD_INPUT,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_PROBLEMS,
    ArgumentParser,
    add_options,
    option_values,
    run,
)
from schemas.errors import LogError
from schemas.validate import CheckReport, check_log, find_logs

if TYPE_CHECKING:
    from recorder.batch import BatchResult


def check_parser() -> ArgumentParser:
    parser = ArgumentParser(
        prog="vt-check",
        description="Validate logs against the vt-liquid log format: recorded trials (vt-record, "
        "vt-fill) and estimate logs (vt-replay --out). A folder means every *.mcap under it, "
        "recursively, hidden names (.NAME.partial) left out, as vt-label reads folders. "
        "Exit 0: all clean; 1: problems found; 2: a file is unreadable or a path names no log.",
        quiet_help="print only files with problems",
        verbose_help="also print each file's messages per topic",
    )
    parser.add_argument(
        "logs", nargs="+", metavar="LOG_OR_DIR", help="logs (.mcap) or folders of logs"
    )
    return parser


def _check(argv: Sequence[str] | None) -> int:
    args = check_parser().parse_args(argv)
    worst = EXIT_OK
    reports = []
    for path in find_logs(args.logs):
        report = check_log(path)
        reports.append(report)
        if not report.readable:
            worst = EXIT_BAD_INPUT
        elif not report.ok:
            worst = max(worst, EXIT_PROBLEMS)
        if not (args.quiet and report.ok):
            print("\n".join(report.lines(verbose=args.verbose)))
    print(_totals_line(reports))
    return worst


def _totals_line(reports: Sequence[CheckReport]) -> str:
    """``vt-check: 24 logs checked: 23 ok, 1 with problems, 0 unreadable; 214.3 s of log time``."""
    ok = sum(r.ok for r in reports)
    unreadable = sum(not r.readable for r in reports)
    span = sum(r.log_s for r in reports if r.readable)
    return (
        f"vt-check: {len(reports)} log{'' if len(reports) == 1 else 's'} checked: {ok} ok, "
        f"{len(reports) - ok - unreadable} with problems, {unreadable} unreadable; "
        f"{span:.1f} s of log time"
    )


def check_main(argv: Sequence[str] | None = None) -> int:
    return run("vt-check", _check, argv)


def record_parser() -> ArgumentParser:
    from recorder.config import RecordConfig
    from recorder.view_server import add_rerun_option

    parser = ArgumentParser(
        prog="vt-record",
        description="Record trials as MCAP logs (one file per trial) from the simulated rig "
        "(default) or real devices. Exit 0: every trial complete; 2: bad input, a device or the "
        "disk failed (the trial so far is kept); 130: interrupted by Ctrl-C (the trial is closed, "
        "marked interrupted).",
        verbose_help="after the batch, one line per trial written: its log, status and reason",
    )
    add_options(parser, RecordConfig)
    # ``--rerun`` alone spawns a viewer: an optional value, which no settings field describes
    add_rerun_option(parser)
    return parser


def _record(argv: Sequence[str] | None) -> int:
    from recorder.batch import run_batch
    from recorder.config import RecordConfig

    args = record_parser().parse_args(argv)
    cfg = RecordConfig(**option_values(RecordConfig, args), rerun=args.rerun)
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
    if args.verbose:
        for r in result.results:
            reason = f" ({r.outcome.reason})" if r.outcome.reason else ""
            print(f"{r.path}: {r.metadata.trial_id} {r.status}{reason}")
    if result.results:
        print(_written_line(result, args.out))
    return EXIT_OK


def _written_line(result: BatchResult, out: Path) -> str:
    """What vt-record wrote: ``vt-record: wrote 10 trial logs in raw/ (10 complete); the batch
    holds 12``."""
    statuses = Counter(r.status for r in result.results)
    words = ", ".join(f"{n} {status}" for status, n in statuses.items())
    n = len(result.results)
    held = n + result.skipped
    return f"vt-record: wrote {n} trial log{'' if n == 1 else 's'} in {out} ({words})" + (
        f"; the batch holds {held}" if result.skipped else ""
    )


def record_main(argv: Sequence[str] | None = None) -> int:
    return run("vt-record", _record, argv)


def recover_parser() -> ArgumentParser:
    parser = ArgumentParser(
        prog="vt-recover",
        description="Rebuild a trial log cut short by a crash: keeps every complete chunk, "
        "rebuilds the summary, marks the trial recovered, and says how much was kept. The input "
        "is never changed. Default output: .NAME.partial -> NAME, X.mcap -> X.recovered.mcap. "
        "Exit 0: rebuilt (or already whole); 2: unreadable or nothing to keep.",
        quiet_help="print only errors and what was kept (the default too: one line)",
        verbose_help="also the messages kept per topic and vt-check's report of the output",
    )
    parser.add_argument("log", type=Path, metavar="LOG", help="the log to rebuild")
    parser.add_argument(
        "-o",
        "--out",
        "--output",
        dest="output",
        type=Path,
        metavar="OUT",
        help="where to write it (default: .NAME.partial -> NAME, X.mcap -> X.recovered.mcap)",
    )
    return parser


def _recover(argv: Sequence[str] | None) -> int:
    from recorder.recover import default_output, needs_recovery, recover_log
    from schemas.log import open_log

    args = recover_parser().parse_args(argv)
    try:
        log = open_log(args.log, allow_truncated=True)
    except LogError as exc:
        raise LogError(exc.path, f"{exc.detail}; cannot recover it") from None
    if not needs_recovery(log):
        print(f"{args.log}: whole ({log.status}); nothing to recover")
        return EXIT_OK
    report = recover_log(args.log, args.output or default_output(args.log))
    print(report.line())
    if args.verbose:
        print("\n".join(f"    {t}: {n} messages kept" for t, n in sorted(report.counts.items())))
        print("\n".join(check_log(report.output).lines()))
    return EXIT_OK


def recover_main(argv: Sequence[str] | None = None) -> int:
    return run("vt-recover", _recover, argv)


if __name__ == "__main__":
    sys.exit(check_main())
