"""What reuses a vt-train run folder by its command line checks the preset it was trained with
(training.run_folder.preset_change, training.cli.preset_change_of)."""

from __future__ import annotations

import json
from pathlib import Path

from training.cli import preset_change_of
from training.presets import cpu
from training.run_folder import preset_change


def _trained_with(out: Path, **changes: object) -> None:
    preset = {**json.loads(json.dumps(cpu().to_dict())), **changes}
    for key in [k for k, v in changes.items() if v is None]:
        del preset[key]  # a field the record predates
    out.mkdir(exist_ok=True)
    (out / "run.json").write_text(json.dumps({"config": {"preset": preset}}))


def test_the_fields_a_run_was_trained_otherwise_with(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert preset_change(out) == []  # no run there
    _trained_with(out)
    assert preset_change(out, "cpu") == []
    assert preset_change(out, "paper") != []
    _trained_with(out, lr=1e-3, epochs=3)
    assert preset_change(out, "cpu") == ["epochs", "lr"]
    assert preset_change(out, "cpu", epochs=3) == ["lr"]
    _trained_with(out, crop_pad_px=None)  # added since, with the run's behaviour as default
    assert preset_change(out) == []
    _trained_with(out, fusion=None)  # added since, but the preset no longer uses the default
    assert preset_change(out) == ["fusion"]


def test_a_command_line_resolves_its_out_preset_and_epochs(tmp_path: Path) -> None:
    out = tmp_path / "run"
    _trained_with(out, epochs=3)
    argv = ["data", "--out", "run", "--preset", "cpu", "--epochs", "3", "-q"]
    assert preset_change_of(argv, cwd=tmp_path) == []
    assert preset_change_of(argv[:-3], cwd=tmp_path) == ["epochs"]
    toml = tmp_path / "p.toml"
    toml.write_text('base = "cpu"\nepochs = 3\n')
    # a preset file with the same settings under another name: the same training
    assert preset_change_of(["data", "--out", "run", "--preset", "p.toml"], cwd=tmp_path) == []
    toml.write_text('base = "cpu"\nepochs = 3\nlr = 1e-3\n')
    assert preset_change_of(["data", "--out", "run", "--preset", "p.toml"], cwd=tmp_path) == ["lr"]
