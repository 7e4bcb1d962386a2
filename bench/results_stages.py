"""The stages of ``make results`` (bench/results.py): each one command, run once, stamped,
timed over every invocation; and where each stage writes under OUT/."""

from __future__ import annotations

import json
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PYTHON = ".venv/bin/python"
_TIMES_LOCK = threading.Lock()


def git_commit() -> str:
    """The checkout's commit, short, and whether code differs from it (docs/ is not code)."""

    def git(*a: str) -> str:
        r = subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True, check=False)
        return r.stdout.strip()

    head = git("rev-parse", "--short", "HEAD")
    # the documentation (this page among it) does not change a number
    dirty = git("status", "--porcelain", "--untracked-files=no", "--", ".", ":!docs")
    return (head or "unknown") + (" with uncommitted changes" if dirty else "")


def _executable(argv: list[str]) -> list[str]:
    """A stage's command as it runs: console scripts and the interpreter of this venv."""
    head = argv[0]
    if head == PYTHON:
        return [sys.executable, *argv[1:]]
    if head.startswith("vt-"):
        return [str(Path(sys.executable).parent / head), *argv[1:]]
    return argv


class Stages:
    """Run commands once: a stamp (OUT/.stage-NAME.json) records the command, when it finished
    and when the stages it read had finished; wall times accumulate over invocations in
    OUT/times.json."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.times_path = out / "times.json"
        self.times: dict[str, Any] = (
            json.loads(self.times_path.read_text("utf-8")) if self.times_path.is_file() else {}
        )

    def _stamp(self, name: str) -> dict[str, Any] | None:
        path = self.out / f".stage-{name}.json"
        return json.loads(path.read_text("utf-8")) if path.is_file() else None

    def finished(self, name: str) -> bool:
        """Whether an invocation finished stage ``name`` here (its stamp is written)."""
        return self._stamp(name) is not None

    def commit_of(self, name: str) -> str | None:
        """The code (git commit) the last invocation that finished ``name`` ran; None when it
        is not stamped, or was stamped before stamps recorded it."""
        return (self._stamp(name) or {}).get("commit")

    def _inputs(self, needs: Sequence[str]) -> dict[str, float | None]:
        """When each stage this one reads last finished (None: not stamped with a time)."""
        return {n: (self._stamp(n) or {}).get("finished") for n in needs}

    def done(self, name: str, argv: list[str], produces: Path, needs: Sequence[str] = ()) -> bool:
        """Whether the stage ran with this command and its output is there. Raises SystemExit
        when it did, but a stage it reads (``needs``) ran again since: its output is stale, and
        is left for the user to move away (nothing made is removed)."""
        stamp = self._stamp(name)
        if stamp is None or not produces.exists() or stamp.get("command") != shlex.join(argv):
            return False
        changed_preset = preset_change(argv)
        if changed_preset:
            raise SystemExit(
                f"[results] {name}: {output_folder(produces)} was trained with another "
                f"{_option(argv, '--preset') or 'cpu'} preset than the one it names now "
                f"({', '.join(changed_preset[:4])}); move it away and run again"
            )
        made_from = stamp.get("inputs")
        if made_from is not None:
            now = self._inputs(needs)
            changed = [n for n in needs if n in made_from and made_from[n] != now[n]]
            if changed:
                raise SystemExit(
                    f"[results] {name}: {output_folder(produces)} was made before "
                    f"{', '.join(changed)} ran again; move it away and run again"
                )
        return True

    def _add_time(self, name: str, seconds: float, command: str) -> None:
        with _TIMES_LOCK:
            self._add_time_locked(name, seconds, command)

    def _add_time_locked(self, name: str, seconds: float, command: str) -> None:
        entry = self.times.setdefault(name, {"seconds": 0.0, "invocations": 0})
        entry["seconds"] += seconds
        entry["invocations"] += 1
        entry["command"] = command
        self.times_path.write_text(json.dumps(self.times, indent=1) + "\n", "utf-8")

    def run(
        self,
        name: str,
        argv: list[str],
        *,
        produces: Path,
        needs: Sequence[str] = (),
        parts: Sequence[Sequence[str]] = (),
        ready: Path | None = None,
    ) -> None:
        """Run ``argv`` unless done. With ``parts`` (a ``bench/table2.py`` stage): first one
        process per part, side by side (``argv --cells PART``; the second starts once the first
        has written ``ready``, so that they share one output folder), then ``argv`` itself,
        which finds every cell done and writes the table."""
        command = shlex.join(argv)
        if self.done(name, argv, produces, needs):
            print(f"[results] {name}: reusing {produces}", flush=True)
            return
        if not output_folder(produces).exists():  # a fresh start: earlier times are not its own
            with _TIMES_LOCK:
                self.times.pop(name, None)
        inputs = self._inputs(needs)
        commit = git_commit()  # the code this invocation runs
        print(f"[results] {name}: {command}", flush=True)
        if parts:
            print(f"[results] {name}: as {len(parts)} processes side by side (--cells)", flush=True)
        t0 = time.monotonic()
        try:
            code = _run_parts(argv, parts, ready) if parts else 0
            if code == 0:
                code = subprocess.run(_executable(argv), check=False, cwd=ROOT).returncode
        finally:
            self._add_time(name, time.monotonic() - t0, command)
        if code != 0:
            raise SystemExit(f"[results] {name} failed with exit code {code}: {command}")
        if not produces.exists():
            raise SystemExit(f"[results] {name} finished without writing {produces}")
        stamp = {"command": command, "finished": time.time(), "inputs": inputs, "commit": commit}
        (self.out / f".stage-{name}.json").write_text(json.dumps(stamp) + "\n", "utf-8")
        print(f"[results] {name}: done in {time.monotonic() - t0:.0f} s", flush=True)


Stage = tuple[str, list[str], Path]
"""A stage: its name, its command, what it produces."""


def run_lanes(
    stages: Stages,
    first: list[Stage],
    lanes: list[list[Stage]],
    *,
    needs: Callable[[str], Sequence[str]],
    parts: Mapping[str, Sequence[Sequence[str]]],
    ready: Mapping[str, Path],
) -> list[str]:
    """Run ``first``, then the ``lanes`` side by side (a thread each, its stages in order);
    returns why stages stopped (empty: all done). A stage first waits for the stages it reads
    (``needs``) that a running lane makes; a lane that stops releases its waiters, which then
    stop too. A stage reading what no running lane makes and no invocation has made stops its
    lane, saying which lane to run first. ``parts`` and ``ready``: :meth:`Stages.run`'s, by stage."""
    failures: list[str] = []
    running = {name for lane in (first, *lanes) for name, _, _ in lane}
    finished: dict[str, threading.Event] = {}
    for name in running:
        finished[name] = threading.Event()

    def run_lane(lane: list[Stage]) -> None:
        try:
            for name, argv, produces in lane:
                for before in needs(name):
                    if before in finished:
                        finished[before].wait()
                if failures:
                    return
                missing = [n for n in needs(name) if n not in running and not stages.finished(n)]
                if missing:
                    failures.append(
                        f"[results] {name} needs the output of {', '.join(missing)}, made in "
                        "the other lane: run that lane first (or both, without --lane)"
                    )
                    return
                stages.run(
                    name,
                    argv,
                    produces=produces,
                    needs=needs(name),
                    parts=parts.get(name, ()),
                    ready=ready.get(name),
                )
                finished[name].set()
        except SystemExit as exc:
            failures.append(str(exc))
        finally:
            for name, _, _ in lane:
                finished[name].set()

    run_lane(first)
    if not failures:
        threads = [threading.Thread(target=run_lane, args=(lane,)) for lane in lanes]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    return failures


def _option(argv: Sequence[str], flag: str) -> str | None:
    return argv[argv.index(flag) + 1] if flag in argv[:-1] else None


def preset_change(argv: Sequence[str]) -> list[str]:
    """For a ``vt-train`` stage: :func:`training.cli.preset_change_of` its command (paths
    relative to the checkout); empty for other stages."""
    if not argv or argv[0] != "vt-train":
        return []
    from training.cli import preset_change_of

    return preset_change_of(argv[1:], cwd=ROOT)


def output_folder(produces: Path) -> Path:
    """The folder a stage writes: ``produces`` itself, or the folder of the file it names."""
    return produces.parent if produces.suffix == ".json" else produces


def _run_parts(argv: list[str], parts: Sequence[Sequence[str]], ready: Path | None) -> int:
    """``argv --cells PART`` for every part at once: 0 when all succeed, else the exit code of
    the first to fail, whose siblings are then interrupted (SIGINT: a cell cut short is redone
    by ``--resume``, finished cells are kept)."""
    procs: list[subprocess.Popen[bytes]] = []
    failed = 0
    try:
        for part in parts:
            procs.append(
                subprocess.Popen([*_executable(argv), "--cells", ",".join(part)], cwd=ROOT)
            )
            while ready is not None and not ready.exists() and procs[-1].poll() is None:
                time.sleep(0.2)
        while None in [proc.poll() for proc in procs]:  # every one polled
            failed = next((p.returncode for p in procs if p.returncode), 0)
            if failed:
                for proc in procs:
                    if proc.poll() is None:
                        proc.send_signal(signal.SIGINT)
                break
            time.sleep(0.2)
    finally:
        for proc in procs:  # interrupted: the parts get the terminal's signal too; reap them
            proc.wait()
    return failed or next((p.returncode for p in procs if p.returncode), 0)


@dataclass(frozen=True, slots=True)
class Paths:
    out: Path

    @property
    def static_raw(self) -> Path:
        return self.out / "t1" / "raw"

    @property
    def static_dataset(self) -> Path:
        return self.out / "t1" / "dataset"

    @property
    def table1(self) -> Path:
        return self.out / "t1" / "train"

    @property
    def table1_raw(self) -> Path:
        return self.out / "t1" / "train-raw"

    @property
    def fc27(self) -> Path:
        return self.out / "t1" / "train-fc27"

    @property
    def fills_dataset(self) -> Path:
        """The closed loop's open-loop fills alone, labelled: Table 1's train-only trials."""
        return self.out / "t1" / "fills"

    @property
    def table1_fills(self) -> Path:
        return self.out / "t1" / "train-fills"

    @property
    def fc27_preset(self) -> Path:
        return self.out / "presets" / "cpu-fc27.toml"

    def fill_raw(self, flow: float, grip_n: float | None = None) -> Path:
        grip = "" if grip_n is None else f"_grip{grip_n:g}"
        return self.out / "cl" / f"raw_fill{flow:g}{grip}"

    @property
    def cl_dataset(self) -> Path:
        return self.out / "cl" / "dataset"

    @property
    def cl_tactile(self) -> Path:
        return self.out / "cl" / "train-tactile"

    @property
    def cl_fused(self) -> Path:
        return self.out / "cl" / "train-fused"

    @property
    def table2(self) -> Path:
        return self.out / "table2"

    @property
    def table2_nograsp(self) -> Path:
        return self.out / "table2-nograsp"
