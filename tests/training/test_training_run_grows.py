"""A run grows: a variant trained into a run folder with the run's dataset and options lands
beside the run's own (run.json lists them, table.md shows them all, vt-train prints the table);
a command with other options or another dataset is refused with what differs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.support.errors import assert_one_line_error
from tests.support.train_cli import train_argv
from tests.support.training import write_dataset
from training.cli import main as train_main
from training.table import console_lines

pytestmark = pytest.mark.slow  # whole vt-train runs


def _with(argv: list[str], option: str, value: str) -> list[str]:
    out = list(argv)
    out[out.index(option) + 1] = value
    return out


def test_a_second_variant_lands_beside_the_first(
    tiny_dataset: Path, tiny_preset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    first = train_argv(tiny_dataset, run, tiny_preset)  # tactile-reg
    assert train_main(first) == 0
    out = capsys.readouterr().out
    assert "tactile-reg" not in out.split("references:")[0]  # cells, not names
    assert "  references: " in out and " ridge (raw) " in out and "poly2-ridge (raw) " in out
    assert "task \\ input  tactile" in out  # the trained columns only
    assert out.splitlines()[-1].startswith("vt-train: 1 variant (a model.ckpt") and str(run) in out
    ckpt = (run / "tactile-reg" / "model.ckpt").read_bytes()

    second = _with(first, "--task", "multi")
    assert train_main(second) == 0
    captured = capsys.readouterr()
    assert f"adding tactile-multi to the run in {run} (it holds tactile-reg)" in captured.err
    assert "tactile-reg fold" not in captured.err  # read back, not trained again
    assert (run / "tactile-reg" / "model.ckpt").read_bytes() == ckpt
    assert (run / "tactile-multi" / "model.ckpt").is_file()
    record = json.loads((run / "run.json").read_text())
    assert [v["name"] for v in record["variants"]] == ["tactile-reg", "tactile-multi"]
    assert record["config"]["tasks"] == ["reg"]  # the command that started the run
    assert record["added"][0]["variants"] == ["tactile-multi"]
    table = (run / "table.md").read_text()
    rows = {line.split("|")[1].strip(): line for line in table.splitlines() if "|" in line}
    assert "±" in rows["regression"].split("|")[3] and "±" in rows["multi-task"].split("|")[3]
    assert "multi-task" in captured.out and "regression" in captured.out
    assert captured.out.splitlines()[-1].startswith("vt-train: 2 variants")

    # either command again resumes the whole run: nothing trains
    assert train_main(first) == 0
    assert "epoch" not in capsys.readouterr().err
    record = json.loads((run / "run.json").read_text())
    assert len(record["variants"]) == 2 and "resumed_at" in record

    # other options or another dataset: refused, naming what differs and both values
    code = train_main([*_with(second, "--modality", "fused"), "--seed", "4"])
    line = assert_one_line_error(code, capsys.readouterr().err, "--seed 0 in the run, 4 now")
    assert "finished run with another configuration" in line
    code = train_main([*first, "--epochs", "1"])
    assert_one_line_error(code, capsys.readouterr().err, "preset field epochs 2 in the run, 1 now")
    other = write_dataset(tmp_path / "other", n_trials=4, pairs_per_trial=5, image_size=24)
    code = train_main([str(other), *first[1:]])
    line = assert_one_line_error(
        code, capsys.readouterr().err, "with another dataset (dataset digest (manifest sha256)"
    )
    assert "in the run," in line


def test_the_console_names_each_model_that_loses_to_its_reference() -> None:
    table = {
        "tactile_inputs": ["tared"],
        "rows": {
            "multi-task": {
                "tactile": {"variant": "tactile-multi", "mae_ml_mean": 11.68, "mae_ml_se": 1.0},
                "vision": {"variant": "vision-multi", "mae_ml_mean": 6.0, "mae_ml_se": 0.5},
                "fused": {"variant": "fused-multi", "mae_ml_mean": 7.0, "mae_ml_se": None},
            },
            "regression": {},
        },
        "references": {
            "ridge": {"tared": {"mae_ml_mean": 8.24, "mae_ml_se": 0.2}},
            "poly2-ridge": {"tared": {"mae_ml_mean": 9.0, "mae_ml_se": 0.3}},
            "image-ridge": {"image": {"mae_ml_mean": 12.0, "mae_ml_se": 0.3}},
        },
    }
    lines = console_lines(table)
    assert lines[0].split() == ["task", "\\", "input", "vision", "tactile", "fused"]
    assert lines[0].index("fused") == lines[1].index("7.00")  # aligned columns
    assert "6.00 ± 0.50" in lines[1] and "11.68 ± 1.00" in lines[1] and "regression" not in lines[1]
    assert lines[2] == (
        "  references: ridge (tared) 8.24 ± 0.20, poly2-ridge (tared) 9.00 ± 0.30, "
        "image-ridge 12.00 ± 0.30"
    )
    assert lines[3:] == [
        "tactile-multi (11.68 ml) does not beat the ridge reference (8.24 ml) on these folds"
    ]
