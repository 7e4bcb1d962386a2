"""docs/safety.md's "You replaced the skin" runs as written: its command blocks, in order, on a
fresh folder, at small sizes (swapped through :data:`SMALL`; a section whose blocks change shape
fails here until the mapping follows), with a parent model trained for the test in the place
of the README's ``runs/cpu``."""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.train_cli import write_tiny_preset

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
COMMANDS = ["vt-record", "vt-record", "vt-label", "vt-label", "vt-eval", "vt-train", "vt-eval"]
SMALL = {
    "--trials 10 --seed 1": "--trials 3 --seed 1 --hold-s 1.5",
    "--trials 20 --seed 2": "--trials 2 --seed 2 --hold-s 1.5",
}


def section_lines() -> list[str]:
    text = (ROOT / "docs" / "safety.md").read_text(encoding="utf-8")
    start = text.index("\n## You replaced the skin\n")
    section = text[start : text.index("\n## ", start + 1)]
    blocks = re.findall(r"```bash\n(.*?)```", section, re.S)
    lines = [ln.strip() for b in blocks for ln in b.splitlines() if ln.strip()]
    assert [shlex.split(ln)[0] for ln in lines] == COMMANDS, lines
    text = "\n".join(lines)
    for old, new in SMALL.items():
        assert text.count(old) == 1, f"docs/safety.md: {old!r} changed"
        text = text.replace(old, new)
    return text.splitlines()


def run(line: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    argv = shlex.split(line)
    return subprocess.run(
        [str(BIN / argv[0]), *argv[1:]], cwd=cwd, capture_output=True, text=True, timeout=600
    )


@pytest.mark.slow
def test_the_new_skin_section_runs_as_written(tmp_path: Path) -> None:
    shutil.copytree(ROOT / "configs", tmp_path / "configs")
    tiny = write_tiny_preset(tmp_path / "tiny.toml")
    # the README's runs/cpu, at test size: a tactile multi-task model of the default skin
    for line in (
        "vt-record --trials 4 --seed 9 --hold-s 1.5 --out raw/",
        "vt-label raw/ --out dataset/",
        f"vt-train dataset/ --out runs/cpu --preset {tiny} --folds 2 --modality tactile "
        "--task multi",
    ):
        res = run(line, tmp_path)
        assert res.returncode == 0, (line, res.stderr[-2000:])
    outputs = {}
    for line in section_lines():
        res = run(line, tmp_path)
        assert res.returncode == 0, (line, res.stderr[-2000:])
        outputs[line] = res.stdout
    first_eval, last_eval = (out for line, out in outputs.items() if line.startswith("vt-eval"))
    assert "is not among the skins" in first_eval  # the model names the skin it never saw
    assert "is not among the skins" not in last_eval  # the adapted one knows it
    ckpt = tmp_path / "runs" / "newskin" / "tactile-multi" / "model.ckpt"
    header = json.loads(ckpt.read_bytes()[8 : 8 + int.from_bytes(ckpt.read_bytes()[:8], "little")])
    info = json.loads(header["__metadata__"]["info"])
    parent = tmp_path / "runs" / "cpu" / "tactile-multi" / "model.ckpt"
    assert info["parent_model_id"] and info["parent_model_id"] != info["model_id"]
    assert info["skins"] == ["sim-skin-777"] and parent.exists()
