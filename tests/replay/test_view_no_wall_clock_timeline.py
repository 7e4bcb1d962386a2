"""The wall-clock ``log_time`` timeline bug: the SDK stamps every ``log`` call with the wall
clock on a timeline of its own, which sorted the live view's samples by when Rerun got them.
Both views' .rrd files must hold the ``trial_time`` timeline only (the SDK adds no other index
once ``log_time`` is off: ``log_tick`` is off by default and switched off too)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from recorder.batch import run_batch
from recorder.cli import record_main
from recorder.config import RecordConfig
from recorder.view import APPLICATION_ID, TIMELINE
from tests.support.replay import rrd_entities, run_cli, tiny_checkpoint

RAW_ENTITIES = ("/camera/image", "/tactile/bx", "/tactile/bz", "/volume/ground_truth", "/events")


def rrd_timelines(path: Path) -> dict[str, set[str]]:
    """The timelines (index columns) of an .rrd's chunks per store kind ("Recording",
    "Blueprint"), read from ``rerun rrd print -vv`` (the chunk headers). The summary of
    ``rerun rrd stats`` merges the stores, and the SDK's blueprint store always carries its own
    ``blueprint`` and ``log_time`` indexes: they are the viewer's layout, not trial data."""
    res = run_cli("rerun", "rrd", "print", "-vv", path)
    assert res.returncode == 0, res.stderr
    found: dict[str, set[str]] = {}
    kind = ""
    lines = res.stdout.splitlines()
    for i, line in enumerate(lines):
        if "store_id: StoreId(" in line:
            kind = lines[i + 1].strip().rstrip(",")
        found.setdefault(kind, set()).update(re.findall(r"index_name: ([\w.-]+)", line))
    return found


def _check(rrd: Path) -> None:
    verify = run_cli("rerun", "rrd", "verify", rrd)
    assert verify.returncode == 0, verify.stderr
    timelines = rrd_timelines(rrd)
    assert timelines["Recording"] == {TIMELINE}, timelines
    rows = rrd_entities(rrd)
    for entity in RAW_ENTITIES:
        assert entity in rows, entity
    printed = run_cli("rerun", "rrd", "print", rrd).stdout
    assert "ViewportBlueprint" in printed
    assert APPLICATION_ID in printed


def test_live_view_rrd_has_no_wall_clock_log_time_timeline(tmp_path: Path) -> None:
    rrd = tmp_path / "live.rrd"
    assert (
        record_main(["--out", str(tmp_path / "raw"), "--rerun", str(rrd), "--hold", "1", "-q"]) == 0
    )
    _check(rrd)


@pytest.fixture(scope="module")
def replayed_rrd(tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("replay-view")
    cfg = RecordConfig(
        out=work / "raw", rig="sim", trials=1, seed=2, fill_to_ml=40, flow_ml_s=15, hold_s=0.5,
        quiet=True,
    )  # fmt: skip
    assert not run_batch(cfg).error
    rrd = work / "replay.rrd"
    res = run_cli(
        "vt-replay", work / "raw" / "trial_0000.mcap", "--model", tiny_checkpoint(work),
        "--rerun", rrd, "--strict-view", "--threads", "1",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    return rrd


@pytest.mark.slow
def test_replay_rrd_has_no_wall_clock_log_time_timeline(replayed_rrd: Path) -> None:
    _check(replayed_rrd)
