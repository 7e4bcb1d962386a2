"""The stages of ``make results`` (bench/results.py): each one command, run once, stamped,
timed over every invocation; and where each stage writes under OUT/."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PYTHON = ".venv/bin/python"
_TIMES_LOCK = threading.Lock()


def _executable(argv: list[str]) -> list[str]:
    """A stage's command as it runs: console scripts and the interpreter of this venv."""
    head = argv[0]
    if head == PYTHON:
        return [sys.executable, *argv[1:]]
    if head.startswith("vt-"):
        return [str(Path(sys.executable).parent / head), *argv[1:]]
    return argv


class Stages:
    """Run commands once: a stamp (OUT/.stage-NAME.json) records the command and its output;
    wall times accumulate over invocations in OUT/times.json."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.times_path = out / "times.json"
        self.times: dict[str, Any] = (
            json.loads(self.times_path.read_text("utf-8")) if self.times_path.is_file() else {}
        )

    def done(self, name: str, argv: list[str], produces: Path) -> bool:
        stamp = self.out / f".stage-{name}.json"
        if not (stamp.is_file() and produces.exists()):
            return False
        return bool(json.loads(stamp.read_text("utf-8")).get("command") == shlex.join(argv))

    def _add_time(self, name: str, seconds: float, command: str) -> None:
        with _TIMES_LOCK:
            self._add_time_locked(name, seconds, command)

    def _add_time_locked(self, name: str, seconds: float, command: str) -> None:
        entry = self.times.setdefault(name, {"seconds": 0.0, "invocations": 0})
        entry["seconds"] += seconds
        entry["invocations"] += 1
        entry["command"] = command
        self.times_path.write_text(json.dumps(self.times, indent=1) + "\n", "utf-8")

    def run(self, name: str, argv: list[str], *, produces: Path) -> None:
        command = shlex.join(argv)
        if self.done(name, argv, produces):
            print(f"[results] {name}: reusing {produces}", flush=True)
            return
        print(f"[results] {name}: {command}", flush=True)
        t0 = time.monotonic()
        try:
            res = subprocess.run(_executable(argv), check=False, cwd=ROOT)
        finally:
            self._add_time(name, time.monotonic() - t0, command)
        if res.returncode != 0:
            raise SystemExit(f"[results] {name} failed with exit code {res.returncode}: {command}")
        if not produces.exists():
            raise SystemExit(f"[results] {name} finished without writing {produces}")
        stamp = self.out / f".stage-{name}.json"
        stamp.write_text(json.dumps({"command": command}) + "\n", "utf-8")
        print(f"[results] {name}: done in {time.monotonic() - t0:.0f} s", flush=True)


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
