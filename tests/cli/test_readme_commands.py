"""The README's examples run as written: its command block (the first shell block of
"## Commands"), in order, on a fresh folder, at small sizes; and its sample of the demo's
summary is what the demo's summary prints for those numbers.

The sizes are swapped through :data:`SMALL`, an explicit mapping from the README's text to the
test's; a README whose block changes shape (other commands, another order, a size that is no
longer there) fails here until the mapping follows it.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.train_cli import write_tiny_preset

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
BIN = Path(sys.executable).parent

COMMANDS = [
    "vt-record",
    "vt-record",
    "vt-record",
    "vt-view",
    "vt-check",
    "vt-recover",
    "vt-label",
    "vt-train",
    "vt-label",
    "vt-train",
    "vt-replay",
    "vt-fill",
    "vt-fill",
    "vt-export",
]
"""The block's commands, in order (the first word of each line)."""

SMALL = {
    "--trials 110 --out raw/": "--trials 8 --out raw/",
    "--fill-to-ml 120 --out raw_fill/ --realtime --rerun": "--fill-to-ml 40 --out raw_fill/ "
    "--rerun live.rrd",  # no viewer to open here, and no need to pace the simulator
    "--trials 12 --fill-to-ml 150": "--trials 2 --fill-to-ml 150",
    "--preset cpu": "--preset tiny.toml --folds 2",
    "--target-ml 80 --trials 10": "--target-ml 80 --trials 1",
}
"""README text -> the test's; each key must occur in the block (``--preset cpu`` twice)."""

EXPECTED_COUNTS = {"--preset cpu": 2}

CRASHED = "raw/.trial_0007.mcap.partial"
"""What a crash of the recording of trial 7 leaves; made before the vt-recover line runs."""


def readme_block(text: str) -> list[str]:
    """The command lines of the first ``bash`` block after ``## Commands`` (comments and
    blank lines dropped)."""
    section = text[text.index("\n## Commands\n") :]
    match = re.search(r"```bash\n(.*?)```", section, re.S)
    assert match, "README.md: no bash block under ## Commands"
    lines = [line.strip() for line in match.group(1).splitlines()]
    return [line for line in lines if line and not line.startswith("#")]


def small(lines: list[str]) -> list[str]:
    """The block with :data:`SMALL` applied; fails when the block no longer has its shape."""
    assert [shlex.split(line)[0] for line in lines] == COMMANDS, lines
    text = "\n".join(lines)
    for old, new in SMALL.items():
        assert text.count(old) == EXPECTED_COUNTS.get(old, 1), f"README.md: {old!r} changed"
        text = text.replace(old, new)
    return text.splitlines()


def test_the_mapping_fits_the_readme() -> None:
    lines = small(readme_block(README.read_text(encoding="utf-8")))
    assert CRASHED in "\n".join(lines)


def _crash(folder: Path) -> None:
    """Leave what a crash mid-trial leaves: trial 7's log, cut short, under its partial name."""
    log = folder / "raw" / "trial_0007.mcap"
    data = log.read_bytes()
    (folder / CRASHED).write_bytes(data[: len(data) // 2])
    log.unlink()


@pytest.mark.slow
def test_the_readme_command_block_runs_at_small_sizes(tmp_path: Path) -> None:
    write_tiny_preset(tmp_path / "tiny.toml")
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ['PATH']}"}
    for line in small(readme_block(README.read_text(encoding="utf-8"))):
        if line.startswith("vt-recover"):
            _crash(tmp_path)
        res = subprocess.run(
            ["bash", "-c", line],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        # vt-fill exits 1 when a fill's pump was stopped early (its guard), which a model
        # trained for seconds may well see; everything else succeeds.
        ok = (0, 1) if line.startswith("vt-fill") else (0,)
        assert res.returncode in ok, f"{line}\n{res.stdout[-2000:]}\n{res.stderr[-2000:]}"
        assert "Traceback" not in res.stderr, res.stderr
    assert (tmp_path / "raw" / "trial_0007.mcap").is_file()
    assert (tmp_path / "dataset_lerobot" / "meta" / "info.json").is_file()
    assert (tmp_path / "replay.rrd").is_file() and (tmp_path / "trial.rrd").is_file()
    manifest = json.loads((tmp_path / "dataset" / "manifest.json").read_text())
    assert len(manifest["trials"]) == 8 + 2


# -- the sample of the demo's summary ---------------------------------------------------------

SAMPLE_INTRO = "said of its fills:"
_HEAD = re.compile(
    r"closed-loop fills to (?P<target>[\d.]+) ml, (?P<runs>\d+) runs, stopped: (?P<n>\d+) by "
    r"controller; .*: mean (?P<mean>[\d.]+) ml, sd (?P<sd>[\d.]+) ml; "
)
_RUN = re.compile(
    r"  (?P<log>\S+): stopped at (?P<final>[\d.]+) ml \(E (?P<error>[\d.]+) ml, controller\)"
)


def readme_sample(text: str) -> list[str]:
    """The lines of the plain block after the README's "said of its fills:"."""
    rest = text[text.index(SAMPLE_INTRO) :]
    match = re.search(r"```\n(.*?)```", rest, re.S)
    assert match, f"README.md: no sample after {SAMPLE_INTRO!r}"
    return match.group(1).rstrip("\n").splitlines()


def test_the_readme_sample_is_what_the_demo_summary_prints(tmp_path: Path) -> None:
    from replay.demo import _summary

    lines = readme_sample(README.read_text(encoding="utf-8"))
    head = _HEAD.match(lines[0])
    assert head, lines[0]
    runs = [m.groupdict() for line in lines[1:] if (m := _RUN.fullmatch(line))]
    assert len(runs) == len(lines) - 1 == int(head["runs"]), lines
    fills = {
        "target_ml": float(head["target"]),
        "runs": int(head["runs"]),
        "error_ml": {"mean": float(head["mean"]), "sd": float(head["sd"])},
        "variants": {"grasp controller": {"stopped_by": {"controller": int(head["n"])}}},
        "runs_detail": [
            {
                "log": f"fills/{r['log']}",
                "final_ml": float(r["final"]),
                "error_ml": float(r["error"]),
                "fill_stop": "controller",
            }
            for r in runs
        ],
    }
    (tmp_path / "dataset").mkdir()
    (tmp_path / "dataset" / "manifest.json").write_text(
        json.dumps({"n_pairs": 0, "n_classes": 15, "trials": []})
    )
    (tmp_path / "fills.json").write_text(json.dumps(fills))
    printed = _summary(tmp_path).splitlines()
    start = printed.index(lines[0])
    assert printed[start : start + len(lines)] == lines
