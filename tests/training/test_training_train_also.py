"""``vt-train --train-also``: datasets trained on in every fold and never held out."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from schemas.cli import option_values
from tests.support.train_cli import train_argv
from tests.support.training import write_dataset
from training.checkpoint import read_info
from training.cli import TrainConfig, main, train_parser


@pytest.fixture(scope="module")
def fills(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """3 more trials, named apart from the tiny dataset's, with the same labelling."""
    return write_dataset(
        tmp_path_factory.mktemp("fills") / "ds",
        n_trials=3,
        pairs_per_trial=4,
        image_size=24,
        seed=1,
        volumes_ml=[20.0, 75.0, 130.0],
        trial_prefix="fill",
        sensor_id="skin-b",
    )


def _held_out(run: Path, variant: str = "tactile-reg") -> list[np.lib.npyio.NpzFile]:
    return [np.load(run / variant / f"fold{k}" / "predictions.npz") for k in (0, 1)]


def test_train_only_pairs_are_trained_on_in_every_fold_and_never_held_out(
    tiny_dataset: Path, tiny_preset: Path, fills: Path, tmp_path: Path
) -> None:
    run, plain = tmp_path / "run", tmp_path / "plain"
    argv = train_argv(tiny_dataset, run, tiny_preset, "--train-also", str(fills))
    assert main(argv) == 0
    assert main(train_argv(tiny_dataset, plain, tiny_preset)) == 0

    held = _held_out(run)
    held_ids = sorted({t for h in held for t in h["trial_id"].tolist()})
    assert held_ids == [f"trial-{t:03d}" for t in range(4)]  # every evaluated trial, no fill
    plain_held = _held_out(plain)
    for h, p in zip(held, plain_held, strict=True):  # the same folds ...
        assert h["trial_id"].tolist() == p["trial_id"].tolist()
    # ... and other models: the fills were trained on
    assert not all(
        np.allclose(h["pred_ml"], p["pred_ml"]) for h, p in zip(held, plain_held, strict=True)
    )

    info, _ = read_info(run / "tactile-reg" / "model.ckpt")
    assert (info.n_train_pairs, info.n_train_trials) == (16 + 12, 4 + 3)
    assert info.skins == ["skin-b"]  # the skins of every trial trained on
    assert read_info(plain / "tactile-reg" / "model.ckpt")[0].n_train_pairs == 16
    record = json.loads((run / "run.json").read_text())
    assert record["config"]["train_also"] == [str(fills)]
    (source,) = record["dataset"]["train_also"]
    assert (source["path"], source["n_trials"], source["n_pairs"]) == (str(fills), 3, 12)
    assert record["dataset"]["n_pairs"] == 28 and record["dataset"]["n_trials"] == 4
    assert "train_also" not in json.loads((plain / "run.json").read_text())["config"]
    assert "every fold also trains on" in (run / "table.md").read_text()
    assert "16 pairs" in (run / "table.md").read_text()  # the evaluated pairs

    assert main(argv) == 0  # the same command resumes the finished run
    assert main(train_argv(tiny_dataset, run, tiny_preset)) == 2  # without them: another run


def test_a_train_only_dataset_sharing_trials_or_labelling_is_refused_with_one_line(
    tiny_dataset: Path,
    tiny_preset: Path,
    fills: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    bigger = write_dataset(
        tmp_path / "bigger", n_trials=2, pairs_per_trial=4, image_size=32, trial_prefix="big"
    )
    cases = [
        (tiny_dataset, "4 of its trials (first trial-000) are also in"),
        (bigger, "image_size is (32, 32)"),
    ]
    for i, (extra, words) in enumerate(cases):
        out = tmp_path / f"run{i}"
        argv = train_argv(tiny_dataset, out, tiny_preset, "--train-also", str(fills))
        assert main([*argv, "--train-also", str(extra)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and words in err, err
        assert not out.exists()  # refused before anything is written


def test_the_option_is_given_once_per_dataset() -> None:
    def parsed(*argv: str) -> tuple[Path, ...]:
        values = option_values(TrainConfig, train_parser().parse_args(["ds", "--out", "r", *argv]))
        return TrainConfig(**values).train_also

    assert parsed() == ()
    assert parsed("--train-also", "a", "--train-also", "b") == (Path("a"), Path("b"))
