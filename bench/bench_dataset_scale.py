"""Training on a dataset that outgrows memory: vt-train's peak RSS and the images/s its loader
delivers, at the source dataset's size and at ``--trials`` (default 1010), with the JPEGs read
from the trial files on demand (training.image_store) and, for comparison, held in memory as
``training.data.load_dataset`` did before.

The larger dataset is not recorded: the source's trial Parquet files are copied under new
trial ids (``<id>-c0001``, ...: the ``trial_id`` column and the footer rewritten, the file
written as vt-label writes it, labeling/store.py) and the manifest rewritten to list them. Its
pairs repeat the source's, which changes nothing about memory or loading speed.

Measured, each in a fresh process (peak RSS from ``wait4``):

- ``vt-train DATASET --preset cpu --modality tactile --task reg --folds 2 --epochs 1
  --no-final -q`` (the figure the target is set on: at --trials at most 1.3x the source's);
- the training loader alone (``PairSet`` + ``make_loader``, the ``cpu`` preset's 64 px random
  crops, 0 workers) over ``--images`` rows of a shuffled epoch: images/s and peak RSS.

Run: ``.venv/bin/python bench/bench_dataset_scale.py --dataset DIR`` (a vt-label dataset, e.g.
``runs/t1/dataset``; without it a synthetic 110-trial dataset of 256 x 256 JPEGs is written),
about five minutes on 2 cores; ``--json FILE`` writes the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the contract-following dataset factory: tests.support

import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from labeling.contract import read_manifest  # noqa: E402
from labeling.store import FOOTER_KEY, Footer, read_footer  # noqa: E402
from labeling.trial import trial_file_name  # noqa: E402

ROW_GROUP_ROWS = 256  # as vt-label writes (labeling/config.py)

_IN_MEMORY = """
import pyarrow as pa
import training.data as data
from training.image_store import ImageStore
# as load_dataset was before streaming: every JPEG of every trial held in memory
data.ImageStore.of_trial = staticmethod(
    lambda path, column: ImageStore.in_memory(column.to_pylist())
)
"""

_TRAIN = """
import sys
from training.cli import main
sys.exit(main(sys.argv[1:]))
"""

_LOADER = """
import json, resource, sys, time
import numpy as np
from training.data import load_dataset
from training.loader import PairSet, epoch_rows, make_loader
from training.presets import get_preset

root, n_images = sys.argv[1], int(sys.argv[2])
t0 = time.perf_counter()
data = load_dataset(root)
load_s = time.perf_counter() - t0
preset = get_preset("cpu")
rng = np.random.default_rng(0)
rows = epoch_rows(data.rows_by_trial(), frames_per_trial=None, rng=rng)[:n_images]
margin = round(preset.input_size * 256 / 224) - preset.input_size
offsets = rng.integers(0, margin + 1, size=(len(rows), 2))
ds = PairSet(data.pairs, rows, input_size=preset.input_size,
             stored_size=tuple(data.manifest.image_size), with_images=True, offsets=offsets,
             pad=margin, image_fit=data.manifest.image_fit, tactile_input="raw")
t0 = time.perf_counter()
n = sum(len(b[0]) for b in make_loader(ds, batch_size=32, num_workers=0))
seconds = time.perf_counter() - t0
print(json.dumps({"load_s": load_s, "images": n, "img_s": n / seconds,
                  "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def _write_like_the_labeler(table: pa.Table, footer: Footer, path: Path) -> None:
    """As labeling/store.py writes a trial file (of any 1.x schema): JPEGs and tactile values
    uncompressed and PLAIN, the rest dictionary-encoded and zstd-compressed."""
    plain = ("image_jpeg", "tactile_ut")
    leaves = {
        f.name: f"{f.name}.list.element" if pa.types.is_fixed_size_list(f.type) else f.name
        for f in table.schema
    }
    pq.write_table(
        table.replace_schema_metadata({FOOTER_KEY: footer.to_json().encode()}),
        path,
        row_group_size=ROW_GROUP_ROWS,
        compression={leaf: "NONE" if n in plain else "ZSTD" for n, leaf in leaves.items()},
        use_dictionary=[leaf for n, leaf in leaves.items() if n not in plain],
    )


def grow(source: Path, out: Path, n_trials: int) -> Path:
    """``out``: ``source`` with its trials copied under new ids up to ``n_trials`` trials."""
    manifest = read_manifest(source)
    (out / "trials").mkdir(parents=True)
    entries = []
    for k in range(n_trials):
        base = manifest.trials[k % len(manifest.trials)]
        copy = k // len(manifest.trials)
        src = source / base.file
        trial_id = base.trial_id if copy == 0 else f"{base.trial_id}-c{copy:04d}"
        entry = replace(base, trial_id=trial_id, file=trial_file_name(trial_id))
        final = out / entry.file
        if copy == 0:
            shutil.copyfile(src, final)
        else:
            table = pq.read_table(src)
            column = table.schema.get_field_index("trial_id")
            ids = pa.array([trial_id] * table.num_rows, pa.string())
            table = table.set_column(column, table.schema.field(column), ids)
            footer = read_footer(src)
            assert footer is not None, f"{src}: not a vt-label trial file"
            footer = replace(
                footer, entry=replace(footer.entry, trial_id=trial_id, file=entry.file)
            )
            _write_like_the_labeler(table, footer, final)
        entries.append(entry)
    grown = replace(manifest, trials=entries, n_pairs=sum(e.n_pairs for e in entries))
    grown.counts = {key: sum(e.counts.get(key, 0) for e in entries) for key in manifest.counts}
    (out / "manifest.json").write_text(grown.to_json())
    return out


def _run(code: str, args: list[str], *, in_memory: bool) -> tuple[str, float, float]:
    """Run ``code`` in a fresh interpreter: its stdout, peak RSS (MiB, wait4) and seconds."""
    prelude = _IN_MEMORY if in_memory else ""
    t0 = time.perf_counter()
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        os.dup2(w, 1)
        os.execv(sys.executable, [sys.executable, "-c", prelude + code, *args])
    os.close(w)
    with os.fdopen(r) as f:
        out = f.read()
    _, status, usage = os.wait4(pid, 0)
    seconds = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"child {' '.join(args[:1])} failed: exit {status}")
    return out, usage.ru_maxrss / 1024, seconds


def measure(dataset: Path, work: Path, *, in_memory: bool, images: int) -> dict[str, Any]:
    run = work / f"run-{dataset.name}-{'memory' if in_memory else 'stream'}"
    train = [str(dataset), "--out", str(run), "--preset", "cpu", "--modality", "tactile"]
    train += ["--task", "reg", "--folds", "2", "--epochs", "1", "--no-final", "-q"]
    _, train_rss, train_s = _run(_TRAIN, train, in_memory=in_memory)
    shutil.rmtree(run, ignore_errors=True)
    out, loader_rss, _ = _run(_LOADER, [str(dataset), str(images)], in_memory=in_memory)
    loader = json.loads(out.strip().splitlines()[-1])
    return {
        "train_rss_mib": train_rss,
        "train_s": train_s,
        "loader_rss_mib": loader_rss,
        "img_s": loader["img_s"],
        "load_s": loader["load_s"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", type=Path, help="a vt-label dataset (default: synthetic)")
    parser.add_argument("--trials", type=int, default=1010, help="the larger dataset's trials")
    parser.add_argument("--images", type=int, default=2000, help="loader images per measure")
    parser.add_argument("--json", type=Path, help="write the figures here")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="vt-scale-") as tmp:
        work = Path(tmp)
        source = args.dataset
        if source is None:
            from tests.support.training import write_dataset

            source = write_dataset(work / "synthetic", n_trials=110, pairs_per_trial=45)
        small = grow(source, work / "small", len(read_manifest(source).trials))
        large = grow(source, work / "large", args.trials)
        results: dict[str, Any] = {}
        for name, ds in (("small", small), ("large", large)):
            trials = len(read_manifest(ds).trials)
            for mode in ("stream", "memory"):
                r = measure(ds, work, in_memory=mode == "memory", images=args.images)
                r["trials"] = trials
                results[f"{name}-{mode}"] = r
                print(
                    f"{trials:5d} trials  {mode:6s}  vt-train peak RSS {r['train_rss_mib']:6.0f} "
                    f"MiB ({r['train_s']:.0f} s)  loader {r['img_s']:6.0f} img/s, peak RSS "
                    f"{r['loader_rss_mib']:6.0f} MiB, load {r['load_s']:.1f} s",
                    flush=True,
                )
        for mode in ("stream", "memory"):
            ratio = (
                results[f"large-{mode}"]["train_rss_mib"]
                / results[f"small-{mode}"]["train_rss_mib"]
            )
            results[f"ratio-{mode}"] = ratio
            print(f"{mode}: vt-train peak RSS large / small = {ratio:.2f}x (target <= 1.3x)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
