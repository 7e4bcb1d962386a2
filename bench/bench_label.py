"""vt-label throughput against the bare cost of reading the same logs, and its scaling.

Writes synthetic trial logs (640 x 480 JPEG camera at 30 Hz, 10 Hz tactile, gripper and ground
truth, 3 s hold), then measures on the same files:

- limit A: read each log, parse the MCAP and decode every protobuf message (``schemas.log``);
- limit B: A plus decoding the JPEG of every camera frame that becomes a pair (the export
  must decode those to re-encode them at 256 x 256);
- image work C: B plus the resize to 256 x 256 and the JPEG encode of those frames, the part
  of the export that is per pixel (what is left is alignment, labels and Parquet);
- the export: ``label_dataset`` from an empty dataset folder, ``--jobs 1`` and ``--jobs 2``;
- scaling: 10 and 100 trials, each in a fresh process, time per pair and peak RSS.

Prints pairs/s and the export / limit ratios. Run: ``.venv/bin/python bench/bench_label.py``
(about two minutes on 2 cores; ``--trials N`` for the large run, default 100).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the synthetic log writer lives with the tests (tests.support)

from labeling.config import LabelConfig  # noqa: E402
from labeling.contract import fit_image, read_manifest  # noqa: E402
from labeling.export import label_dataset  # noqa: E402
from schemas import topics as T  # noqa: E402
from schemas.log import open_log  # noqa: E402
from tests.support.labels import cup_image, jpeg, write_trial  # noqa: E402


def _write_logs(folder: Path, n: int) -> list[Path]:
    frames = [jpeg(cup_image(10.0 + 4 * i, size=(640, 480), seed=1, i=i)) for i in range(30)]
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        path = folder / f"trial_{i:04d}.mcap"
        if not path.exists():
            write_trial(
                path,
                trial_id=f"trial_{i:04d}",
                scenario="fill" if i % 3 == 2 else "static",
                volume_ml=float(5 + (i * 37) % 120),
                seed=i,
                slip_at_s=1.0 if i % 4 == 0 else None,
                frames=frames,
            )
        paths.append(path)
    return paths


def _limit(
    paths: list[Path], paired_images: dict[str, set[int]] | None, *, reencode: bool = False
) -> float:
    """Seconds to read and decode every message (and the paired JPEGs when given)."""
    t0 = time.perf_counter()
    for path in paths:
        log = open_log(path, allow_truncated=True)
        wanted = paired_images.get(log.metadata.trial_id, set()) if paired_images else set()
        for msg in log.messages():
            if msg.topic == T.CAMERA and msg.log_time_ns in wanted:
                data = np.frombuffer(msg.message.data, np.uint8)
                image = cv2.imdecode(data, cv2.IMREAD_COLOR)
                if reencode and image is not None:
                    cv2.imencode(".jpg", fit_image(image), [cv2.IMWRITE_JPEG_QUALITY, 90])
    return time.perf_counter() - t0


def _export(paths: list[Path], out: Path, jobs: int) -> float:
    t0 = time.perf_counter()
    report = label_dataset(paths, out=out, config=LabelConfig(jobs=jobs))
    assert not report.problems, report.problems
    return time.perf_counter() - t0


def _child(args: argparse.Namespace) -> None:
    """One export in a fresh process: prints seconds, pairs and peak RSS as JSON."""
    import resource

    paths = sorted(Path(args.logs).glob("*.mcap"))[: args.n]
    seconds = _export(paths, Path(args.out), 1)
    pairs = read_manifest(Path(args.out)).n_pairs
    rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"seconds": seconds, "pairs": pairs, "rss_mib": rss_mib}))


def _in_child(logs: Path, n: int, out: Path) -> dict[str, float]:
    cmd = [
        sys.executable,
        __file__,
        "--child",
        "--logs",
        str(logs),
        "--n",
        str(n),
        "--out",
        str(out),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    result: dict[str, float] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--logs", help=argparse.SUPPRESS)
    parser.add_argument("--n", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        _child(args)
        return

    with tempfile.TemporaryDirectory(prefix="bench_label_") as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        paths = _write_logs(root / "raw", args.trials)
        size_mib = sum(p.stat().st_size for p in paths) / 2**20
        print(
            f"{len(paths)} synthetic logs, {size_mib:.0f} MiB, written in "
            f"{time.perf_counter() - t0:.1f} s"
        )
        small = paths[:10]

        # Warm the page cache and the imports so that every measurement reads from memory.
        _limit(small, None)
        _export(small, root / "warm", 1)
        serial = _export(paths, root / "ds1", 1)
        manifest = read_manifest(root / "ds1")
        pairs = manifest.n_pairs
        paired: dict[str, set[int]] = {}
        for entry in manifest.trials:
            times = pq.read_table(root / "ds1" / entry.file, columns=["image_time_ns"])
            paired[entry.trial_id] = set(times.column(0).to_pylist())
        # Best of two for each (the cores are shared): the runs alternate so that load from
        # elsewhere hits them alike.
        limit_a = limit_b = image_c = parallel = float("inf")
        for rep in range(2):
            limit_a = min(limit_a, _limit(paths, None))
            limit_b = min(limit_b, _limit(paths, paired))
            image_c = min(image_c, _limit(paths, paired, reencode=True))
            if rep:
                serial = min(serial, _export(paths, root / f"ds1_{rep}", 1))
            parallel = min(parallel, _export(paths, root / f"ds2_{rep}", 2))
        rerun = _export(paths, root / "ds1", 1)

        print(f"pairs exported: {pairs} from {len(paths)} trials")
        rows = [
            ("limit A: read + decode messages", limit_a),
            ("limit B: A + decode paired JPEGs", limit_b),
            ("C: B + resize + encode 256 x 256", image_c),
            ("export --jobs 1", serial),
            ("export --jobs 2", parallel),
            ("re-run, nothing changed", rerun),
        ]
        for name, seconds in rows:
            print(f"  {name:34s} {seconds:6.2f} s  {pairs / seconds:8.0f} pairs/s")
        print(
            f"export time / limit A: {serial / limit_a:.2f}x;  / limit B: {serial / limit_b:.2f}x;"
            f"  / image work C: {serial / image_c:.2f}x"
        )
        print(f"jobs 2 speed-up: {serial / parallel:.2f}x")

        runs: dict[int, list[dict[str, float]]] = {10: [], len(paths): []}
        for rep in range(2):
            for n in runs:
                runs[n].append(_in_child(root / "raw", n, root / f"s{n}_{rep}"))
        ten, hundred = (min(runs[n], key=lambda r: r["seconds"]) for n in runs)
        for label, r in (("10 trials", ten), (f"{len(paths)} trials", hundred)):
            print(
                f"  {label:10s} {r['seconds']:6.2f} s  {r['pairs'] / r['seconds']:6.0f} pairs/s  "
                f"{1e3 * r['seconds'] / r['pairs']:.2f} ms/pair  peak RSS {r['rss_mib']:.0f} MiB"
            )
        per_pair = (hundred["seconds"] / hundred["pairs"]) / (ten["seconds"] / ten["pairs"])
        print(
            f"scaling 10 -> {len(paths)}: time per pair x{per_pair:.2f}, "
            f"peak RSS x{hundred['rss_mib'] / ten['rss_mib']:.2f}"
        )


if __name__ == "__main__":
    main()
