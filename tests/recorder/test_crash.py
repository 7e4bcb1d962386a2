"""Crash safety of vt-record: SIGKILL at random moments, a full disk, a write error, Ctrl-C.

What a kill may lose is measured against what the recorder had handed to its TrialWriter when
it died (a side channel written after each message, see tests/support/record_child.py), not against a
guess from rates. The writer closes, flushes and fsyncs its chunk once ``flush_interval_s`` of
log time (or wall time) has passed since the last flush, on the message that crosses it; so
after a kill at any moment the messages lost are the newest ones, and they span at most the
flush interval plus the gap to the message that would have closed the chunk (one camera period
in the simulator). That is what is asserted.
"""

from __future__ import annotations

import hashlib
import itertools
import os
import random
import resource
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from recorder.cli import record_main
from recorder.recover import recover_log
from recorder.writer import partial_path
from rigs.sim import SIM_EPOCH_NS
from schemas import topics as T
from schemas.errors import LogError
from schemas.log import open_log
from schemas.messages import TrialEvent
from schemas.validate import check_log
from tests.support.record_child import SIDE_RECORD

BIN = Path(sys.executable).parent
TESTS = Path(__file__).parent
HOUR_NS = 3600 * 1_000_000_000
TOPIC_NAMES = list(T.TOPICS)
FLUSH_S = 0.25
SEED = 5


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


class Zygote:
    """tests/support/record_child.py: forks a warm recording process per request."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, str(TESTS.parent / "support" / "record_child.py")],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=TESTS.parent,
        )

    def start(
        self, out: Path, side: Path, *, trials: int, hold_s: float = 1.0, flush_s: float = FLUSH_S
    ) -> int:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(f"{out} {side} {trials} {SEED} {hold_s} {flush_s}\n")
        self.proc.stdin.flush()
        word, pid = self.proc.stdout.readline().split()
        assert word == "pid"
        return int(pid)

    def wait(self, pid: int) -> int:
        """Reap the child; its wait status."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write("reap\n")
        self.proc.stdin.flush()
        word, got, status = self.proc.stdout.readline().split()
        assert word == "exit" and int(got) == pid
        return int(status)

    def close(self) -> None:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=30)
        self.proc.stdout.close()


@pytest.fixture(scope="module")
def zygote() -> Iterator[Zygote]:
    z = Zygote()
    yield z
    z.close()


@pytest.fixture(scope="module")
def earlier_batch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A batch folder holding one finished trial (recorded before the runs that get killed)."""
    out = tmp_path_factory.mktemp("earlier") / "raw"
    argv = ["--out", str(out), "--trials", "1", "--seed", str(SEED), "--hold-s", "1", "-q"]
    assert record_main(argv) == 0
    return out


def _side(path: Path) -> dict[int, list[tuple[int, str]]]:
    """Messages the writer had taken, per trial index, in write order."""
    data = path.read_bytes() if path.exists() else b""
    out: dict[int, list[tuple[int, str]]] = {}
    usable = len(data) - len(data) % SIDE_RECORD.size
    for t, topic in SIDE_RECORD.iter_unpack(data[:usable]):
        out.setdefault((t - SIM_EPOCH_NS) // HOUR_NS, []).append((t, TOPIC_NAMES[topic]))
    return out


def _max_gap_ns(written: list[tuple[int, str]]) -> int:
    times = sorted(t for t, _ in written)
    return max((b - a for a, b in itertools.pairwise(times)), default=0)


def _check_after_kill(
    out: Path, side: Path, before: dict[str, str], tmp: Path, flush_s: float
) -> tuple[str, int]:
    """Everything the kill left must be whole or recoverable within the bound. Returns what
    the kill hit, "between" (no partial trial), "early" (nothing flushed yet) or "mid", and
    the log time lost (ns)."""
    for name, digest in before.items():
        assert _sha(out / name) == digest, f"{name} was touched"
    written = _side(side)
    finals = sorted(out.glob("trial_*.mcap"))
    for path in finals:
        if path.name in before:
            continue
        index = int(path.stem.split("_")[1])
        log = open_log(path)
        assert log.status == "complete", path
        got = sorted((m.log_time_ns, m.topic) for m in log.raw)
        assert got == sorted(written[index]), (
            f"{path.name}: closed log differs from what was written"
        )
    partials = [
        p
        for p in out.glob(".trial_*.mcap.partial")
        if not (p.with_name(p.name[1 : -len(".partial")]).exists())
    ]
    assert len(partials) <= 1, partials
    if not partials:
        return "between", 0
    partial = partials[0]
    index = int(partial.name.split("_")[1].split(".")[0])
    wrote = written.get(index, [])
    bound_ns = round(flush_s * 1e9) + max(_max_gap_ns(wrote), 1_000_000_000 // 30)
    try:
        report = recover_log(partial, tmp / f"recovered_{index}.mcap")
    except LogError:
        # Killed before the first flush: then nothing older than the bound was written.
        if wrote:
            span = max(t for t, _ in wrote) - min(t for t, _ in wrote)
            assert span <= bound_ns, f"lost {span / 1e9:.3f} s, nothing kept"
            return "early", span
        return "early", 0
    log = open_log(report.output)
    kept = sorted((m.log_time_ns, m.topic) for m in log.raw)
    ordered = sorted(wrote)
    if len(kept) > len(ordered):
        # The side channel is written just after each write: a kill in between leaves the
        # newest message on disk but not yet in the side channel.
        assert len(kept) == len(ordered) + 1 and kept[-1][0] >= (ordered or [(0, "")])[-1][0]
        kept = kept[:-1]
    assert kept == ordered[: len(kept)], "kept messages are not the oldest written (a hole)"
    lost_span = 0
    if len(ordered) > len(kept) and kept:
        lost_span = ordered[-1][0] - kept[-1][0]
        assert lost_span <= bound_ns, (
            f"lost {lost_span / 1e9:.3f} s of log time, bound {bound_ns / 1e9:.3f} s"
        )
    rep = check_log(report.output)
    assert rep.readable and not rep.needs_recovery
    return "mid", lost_span


@pytest.mark.slow
def test_sigkill_at_random_moments_loses_at_most_the_flush_interval(
    zygote: Zygote, earlier_batch: Path, tmp_path: Path
) -> None:
    rng = random.Random(4)
    hits: dict[str, int] = {}
    worst: dict[float, int] = {}
    for it in range(14):
        out = tmp_path / f"run{it}" / "raw"
        shutil.copytree(earlier_batch, out)
        before = {p.name: _sha(p) for p in out.glob("trial_*.mcap")}
        side = tmp_path / f"run{it}" / "side.bin"
        flush_s = FLUSH_S if it % 2 else 0.1  # the interval is a setting; the bound follows it
        pid = zygote.start(out, side, trials=4, flush_s=flush_s)
        if it % 3 == 0:
            time.sleep(rng.uniform(0.0, 0.3))  # early: startup, the first trial opening
        else:
            deadline = time.monotonic() + 20
            while not (side.exists() and side.stat().st_size) and time.monotonic() < deadline:
                time.sleep(0.005)
            time.sleep(rng.uniform(0.0, 1.0))
        os.kill(pid, signal.SIGKILL)
        status = zygote.wait(pid)
        assert os.WIFSIGNALED(status) or os.WEXITSTATUS(status) == 0, status
        hit, lost_ns = _check_after_kill(out, side, before, tmp_path / f"run{it}", flush_s)
        hits[hit] = hits.get(hit, 0) + 1
        worst[flush_s] = max(worst.get(flush_s, 0), lost_ns)
    lost = ", ".join(f"{worst[f] / 1e9:.3f} s at flush {f:g} s" for f in sorted(worst))
    print(f"kills landed: {hits}; most log time lost: {lost}")
    # The kills must have landed inside trials, not only between them.
    assert hits.get("mid", 0) >= 5, hits

    # A batch cut short resumes after vt-recover: the recovered trial counts, the rest follow.
    last = tmp_path / "run13" / "raw"
    for partial in last.glob(".trial_*.mcap.partial"):
        if not partial.with_name(partial.name[1 : -len(".partial")]).exists():
            recover_log(partial)
    pid = zygote.start(last, tmp_path / "resume.bin", trials=4)
    assert os.WEXITSTATUS(zygote.wait(pid)) == 0
    assert sorted(p.name for p in last.glob("trial_*.mcap")) == [
        f"trial_{i:04d}.mcap" for i in range(4)
    ]


def _has_user_namespaces() -> bool:
    if shutil.which("unshare") is None:
        return False
    res = subprocess.run(
        ["unshare", "--user", "--map-root-user", "--mount", "true"], capture_output=True
    )
    return res.returncode == 0


@pytest.mark.skipif(not _has_user_namespaces(), reason="needs unshare and user namespaces")
def test_full_disk_ends_the_trial_with_a_sealed_incomplete_log(tmp_path: Path) -> None:
    """A real full disk: a 1.5 MiB tmpfs, mounted in a private mount namespace."""
    mnt, kept = tmp_path / "mnt", tmp_path / "kept"
    mnt.mkdir()
    script = (
        f"mount -t tmpfs -o size=1536k tmpfs {mnt} || exit 99; "
        f"{BIN / 'vt-record'} --rig sim --trials 3 --out {mnt}/raw --seed 1 --hold-s 1 -q; "
        f"echo rc=$?; cp -a {mnt}/raw {kept}"
    )
    res = subprocess.run(
        ["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", script],
        capture_output=True,
        text=True,
        timeout=120,
    )
    if "rc=" not in res.stdout:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()}")
    assert "rc=2" in res.stdout, res.stdout + res.stderr
    assert res.stderr.count("\n") == 1 and "disk full" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr
    path = kept / "trial_0000.mcap"
    log = open_log(path)  # sealed: whole, no recovery needed
    assert log.status == "incomplete"
    assert log.outcome is not None and "disk full" in log.outcome.reason
    assert log.counts()[T.CAMERA] > 10
    report = check_log(path)
    assert report.readable and not report.needs_recovery
    assert not (kept / "trial_0001.mcap").exists(), "the batch stops at a full disk"
    assert not list(kept.glob(".*.partial")) and not list(kept.glob(".*.reserve"))


def test_write_error_ends_the_trial_readable(tmp_path: Path) -> None:
    """Another write error: the file size limit (EFBIG), hit in the middle of the first trial."""
    out = tmp_path / "raw"
    limit = 1_500_000

    def limit_file_size() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    res = subprocess.run(
        [str(BIN / "vt-record"), "--trials", "2", "--out", str(out), "--seed", "1", "-q"],
        capture_output=True,
        text=True,
        timeout=120,
        preexec_fn=limit_file_size,
    )
    assert res.returncode == 2, res.stderr
    assert res.stderr.count("\n") == 1 and "write failed" in res.stderr, res.stderr
    final, partial = out / "trial_0000.mcap", partial_path(out / "trial_0000.mcap")
    if final.exists():
        log = open_log(final)
        assert log.status == "incomplete" and "write failed" in log.outcome.reason  # type: ignore[union-attr]
    else:
        # The seal did not fit under the limit: the partial stays, readable and recoverable.
        assert partial.exists() and "vt-recover" in res.stderr
        log = open_log(recover_log(partial, tmp_path / "r.mcap").output)
    assert log.counts()[T.CAMERA] > 10 and log.file_size <= limit + 300_000
    assert not (out / "trial_0001.mcap").exists()


@pytest.mark.slow
def test_ctrl_c_closes_the_trial_as_interrupted_and_exits_130(tmp_path: Path) -> None:
    out = tmp_path / "raw"
    cmd = [str(BIN / "vt-record"), "--out", str(out), "--trials", "2", "--seed", "2", "-q"]
    proc = subprocess.Popen(
        [*cmd, "--realtime", "--hold-s", "5"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    partial = partial_path(out / "trial_0000.mcap")
    deadline = time.monotonic() + 30
    while not partial.exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert err.count("\n") == 1 and "interrupted" in err and "Traceback" not in err
    log = open_log(out / "trial_0000.mcap")
    assert log.status == "interrupted"
    kinds = [m.message.kind for m in log.messages([T.EVENTS])]
    assert TrialEvent.INTERRUPTED in kinds
    phases = [
        m.message.phase for m in log.messages([T.EVENTS]) if m.message.kind == TrialEvent.PHASE
    ]
    assert "done" not in phases
    assert not partial.exists() and not (out / "trial_0001.mcap").exists()

    # --resume continues the batch: the interrupted trial stays as it is, the next one follows.
    digest = _sha(out / "trial_0000.mcap")
    res = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert _sha(out / "trial_0000.mcap") == digest
    assert open_log(out / "trial_0001.mcap").status == "complete"
