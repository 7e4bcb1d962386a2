"""Inconsistent datasets through vt-train's main function: each broken manifest or trial file
is its own case, named after the bug it guards, refused with one line naming what is wrong,
exit code 2, before a run folder exists (and, for a manifest entry outside the dataset folder,
before that file is opened)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tests.support.training import write_dataset
from training.cli import main as train_main


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(
        tmp_path_factory.mktemp("hostile-ds") / "ds", n_trials=3, pairs_per_trial=3, image_size=24
    )


def _manifest(change: Callable[[dict], object]) -> Callable[[Path], None]:
    def apply(ds: Path) -> None:
        raw = json.loads((ds / "manifest.json").read_text())
        change(raw)
        (ds / "manifest.json").write_text(json.dumps(raw))

    return apply


def _first_entry(**fields: object) -> Callable[[Path], None]:
    return _manifest(lambda m: m["trials"][0].update(fields))


def _volumes(value: float) -> Callable[[Path], None]:
    def apply(ds: Path) -> None:
        path = sorted((ds / "trials").glob("*.parquet"))[-1]
        table = pq.read_table(path)
        i = table.schema.get_field_index("volume_ml")
        column = pa.array([value] * table.num_rows, pa.float64())
        pq.write_table(table.set_column(i, table.schema.field(i), column), path)

    return apply


def _entry_outside(ds: Path) -> None:
    outside = ds.parent / "outside.parquet"
    shutil.copy(sorted((ds / "trials").glob("*.parquet"))[0], outside)
    _first_entry(file="../outside.parquet")(ds)


def _entry_absolute(ds: Path) -> None:
    _first_entry(file=str((ds / "trials").resolve() / "trial-000.parquet"))(ds)


def _symlink_out_of_the_folder(ds: Path) -> None:
    victim = sorted((ds / "trials").glob("*.parquet"))[0]
    outside = ds.parent / "elsewhere.parquet"
    shutil.move(victim, outside)
    victim.symlink_to(outside)


def _duplicate_trial(ds: Path) -> None:
    _manifest(lambda m: m["trials"].append(dict(m["trials"][0])))(ds)


BROKEN: dict[str, tuple[Callable[[Path], object], str]] = {
    "inconsistent_dataset_volumes_far_above_the_maximum": (_volumes(900.0), "900 ml"),
    "inconsistent_dataset_volumes_far_below_zero": (_volumes(-50.0), "-50 ml"),
    "inconsistent_dataset_tactile_mean_of_2_values": (
        _manifest(lambda m: m.update(tactile_mean=[1.0, 2.0])),
        "tactile_mean is 2 values",
    ),
    "inconsistent_dataset_tactile_std_negative": (
        _manifest(lambda m: m["tactile_std"].__setitem__(0, -1.0)),
        "tactile_std has a negative",
    ),
    "inconsistent_dataset_tactile_mean_a_string": (
        _manifest(lambda m: m.update(tactile_mean="27 values")),
        "tactile_mean",
    ),
    "inconsistent_dataset_tared_statistics_of_3_values": (
        _manifest(lambda m: m.update(tactile_tared_mean=[0.0, 0.0, 0.0])),
        "tactile_tared_mean is 3 values",
    ),
    "inconsistent_dataset_channel_order": (
        _manifest(lambda m: m.update(tactile_channels=m["tactile_channels"][::-1])),
        "tactile_channels",
    ),
    "inconsistent_dataset_entry_outside_the_folder": (_entry_outside, "../outside.parquet"),
    "inconsistent_dataset_entry_an_absolute_path": (_entry_absolute, "not a file inside"),
    "inconsistent_dataset_entry_a_symlink_out_of_the_folder": (
        _symlink_out_of_the_folder,
        "not a file inside",
    ),
    "inconsistent_dataset_entry_a_number": (_first_entry(file=7), "not a file inside"),
    "inconsistent_dataset_trial_listed_twice": (_duplicate_trial, "twice"),
    "inconsistent_dataset_entry_pair_count": (
        _manifest(lambda m: (m["trials"][0].update(n_pairs=5), m.update(n_pairs=11))),
        "holds 3 pairs",
    ),
    "inconsistent_dataset_total_pair_count": (
        _manifest(lambda m: m.update(n_pairs=99)),
        "n_pairs 99",
    ),
    "inconsistent_dataset_max_volume_a_string": (
        _manifest(lambda m: m.update(max_volume_ml="150")),
        "max_volume_ml '150'",
    ),
    "inconsistent_dataset_bin_width": (
        _manifest(lambda m: m.update(bin_width_ml=5.0)),
        "bin_width_ml 5.0",
    ),
    "inconsistent_dataset_image_size": (
        _manifest(lambda m: m.update(image_size=[24, "wide"])),
        "image_size",
    ),
    "inconsistent_dataset_image_fit": (
        _manifest(lambda m: m.update(image_fit="stretch")),
        "image_fit 'stretch'",
    ),
    "inconsistent_dataset_camera_region": (
        _manifest(lambda m: m.update(image_roi_px=[0, 0, 10])),
        "image_roi_px",
    ),
    "inconsistent_dataset_manifest_a_list": (
        lambda ds: (ds / "manifest.json").write_text("[1, 2]"),
        "not a vt-liquid manifest",
    ),
    "inconsistent_dataset_trials_a_number": (
        _manifest(lambda m: m.update(trials=3)),
        "not a vt-liquid manifest",
    ),
    "inconsistent_dataset_manifest_not_utf8": (
        lambda ds: (ds / "manifest.json").write_bytes(b'{"dataset_version": "1.1\xff"}'),
        "not UTF-8",
    ),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_an_inconsistent_dataset_is_refused_with_one_line(
    case: str, good: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(good, ds, symlinks=True)
    damage, needle = BROKEN[case]
    damage(ds)
    run = tmp_path / "run"
    code = train_main([str(ds), "--out", str(run), "--tactile", "raw", "--threads", "1"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], lines
    assert not run.exists()


def test_volumes_within_the_margin_of_the_range_still_load(good: Path, tmp_path: Path) -> None:
    from training.data import load_dataset

    ds = tmp_path / "ds"
    shutil.copytree(good, ds)
    _volumes(155.0)(ds)  # a fill a little past the labelled range: the last class
    assert load_dataset(ds).pairs.volume_ml.max() == 155.0
