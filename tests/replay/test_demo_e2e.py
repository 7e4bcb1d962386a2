"""The demo's chain at a tiny scale: every stage runs through the user's commands and leaves
the output the next stage needs. Fails if any stage's output is missing or wrong."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from schemas.log import open_log
from schemas.topics import ESTIMATE
from schemas.validate import check_log

BIN = Path(sys.executable).parent


def _demo(out: Path, *, timeout_s: float) -> subprocess.CompletedProcess[str]:
    """``make demo``'s program at the tiny size into ``out``."""
    return subprocess.run(
        [sys.executable, "-m", "replay.demo", "--size", "tiny", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


@pytest.mark.slow
def test_demo_chain_end_to_end_at_tiny_scale(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    res = _demo(out, timeout_s=600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]

    statics = sorted((out / "raw").glob("*.mcap"))
    assert len(statics) == 6
    for log in statics:
        report = check_log(log)
        assert report.ok, report.lines()

    manifest = json.loads((out / "dataset" / "manifest.json").read_text())
    # 6 static trials and the open-loop fills: 1 at the nominal grip, 1 at each of two others
    scenarios = sorted(t["scenario"] for t in manifest["trials"])
    assert scenarios == ["fill"] * 3 + ["static"] * 6 and manifest["n_pairs"] > 0
    assert len(list((out / "dataset" / "trials").glob("*.parquet"))) == 9

    metrics = json.loads((out / "train" / "metrics.json").read_text())
    assert metrics["rows"]["multi-task"]["fused"]["mae_ml_mean"] >= 0
    assert (out / "train" / "fused-multi" / "model.ckpt").is_file()

    fills = sorted((out / "fills").glob("*.mcap"))
    assert len(fills) == 1
    fill = open_log(fills[0])
    assert fill.status == "complete" and fill.counts().get(ESTIMATE, 0) > 0
    summary = json.loads((out / "fills.json").read_text())
    assert summary["runs"] == 1

    rrd = out / "replay.rrd"
    verify = subprocess.run(
        [str(BIN / "rerun"), "rrd", "verify", str(rrd)], capture_output=True, text=True
    )
    assert verify.returncode == 0, verify.stdout + verify.stderr

    for png in (
        "table1.png",
        "fills.png",
        "fill_estimate.png",
        "fill_traces.png",
        "static_traces.png",
    ):
        assert (out / png).stat().st_size > 10_000, png
    assert "open it with: rerun" in res.stdout

    # A second run reuses every stage.
    again = _demo(out, timeout_s=300)
    assert again.returncode == 0, again.stderr[-2000:]
    assert again.stdout.count("reusing") == 9  # every stage

    # The cpu preset changes after the models were trained (here: the run's record says another
    # rate): the same command line no longer means the same models, and the demo says so.
    record_path = out / "train" / "run.json"
    record = json.loads(record_path.read_text())
    record["config"]["preset"]["lr"] = 1e-4
    record_path.write_text(json.dumps(record))
    stale = _demo(out, timeout_s=300)
    assert stale.returncode == 2, stale.stdout[-2000:] + stale.stderr[-2000:]
    assert "was trained with another preset than the one it names now (lr)" in stale.stderr
    assert "make clean-demo" in stale.stderr and "Traceback" not in stale.stderr
    assert (out / "train" / "fused-multi" / "model.ckpt").is_file()  # nothing removed
