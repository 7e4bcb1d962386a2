"""A real LeRobot consumer of a vt-export: load it, query it, build a policy, train two steps.

lerobot pins its own torch and pulls ~8 GB of packages, so it lives in a virtual environment
of its own and this check is not part of ``make test``::

    python3 -m venv /work/lerobot-venv && /work/lerobot-venv/bin/pip install lerobot
    .venv/bin/python bench/lerobot_check.py --lerobot-python /work/lerobot-venv/bin/python

With this project's interpreter it writes a small dataset (``tests.support.training``: 6
trials, 64 x 64 JPEGs, no trial with a pre-contact baseline, so ``stats.json`` has a feature
left out; one trial with a dropped pair, so the export splits it at the gap) and exports it
with ``vt-export``. With lerobot's interpreter, offline (``HF_HUB_OFFLINE=1``), it then:

1. opens it with ``LeRobotDatasetMetadata`` and ``LeRobotDataset`` (root and repo id given):
   the frame and episode counts, the ``action`` feature and its names, the statistics;
2. queries ``delta_timestamps`` of -0.1 s and +0.1 s on the frame after the gap: padded at the
   episode's edge, never the frame 0.2 s away;
3. builds ACT from the dataset's features (``make_policy``, no pretrained backbone) and runs
   one forward and backward pass on a batch of the DataLoader through lerobot's normaliser;
4. runs ``lerobot-train --policy.type=act --policy.device=cpu
   --policy.pretrained_backbone_weights=null --steps=2`` on the local dataset.

Prints one line per step and the versions; exit 0 when all pass. ``--keep DIR`` keeps the
export and the training output there.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the contract-following dataset factory: tests.support

REPO_ID = "vt-liquid/check"

_CONSUMER = r"""
import json, sys
from importlib.metadata import version
import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

root, repo_id = sys.argv[1], sys.argv[2]
print("versions: " + ", ".join(
    f"{p} {version(p)}" for p in ("lerobot", "torch", "datasets", "pyarrow", "numpy")))
meta = LeRobotDatasetMetadata(repo_id, root=root)
names = meta.features["action"]["names"]
assert names == ["pump_on", "pump_flow_ml_s", "grip_command_force_n"], names
assert "observation.tactile_baseline" not in meta.stats, "expected: left out (no finite value)"
kinds = {np.asarray(v).dtype.kind for s in meta.stats.values() for v in s.values()}
assert kinds <= {"f", "i"}, kinds  # no object arrays (null) for the normaliser
print(f"1. metadata: {meta.total_episodes} episodes, {meta.total_frames} frames, "
      f"action {names}, stats of {len(meta.stats)} features, all numeric")
ds = LeRobotDataset(repo_id, root=root)
episodes = ds.meta.episodes
split = [i for i in range(len(episodes)) if episodes[i]["trial_segment"] == 1]
assert split, "expected a trial split at its gap"
second = episodes[split[0]]
first_of_part = int(second["dataset_from_index"])
q = LeRobotDataset(repo_id, root=root, delta_timestamps={"observation.state": [-0.1, 0.0, 0.1]})
item = q[first_of_part]
pad = item["observation.state_is_pad"].tolist()
assert pad == [True, False, False], pad
t = [float(ds[first_of_part + k]["log_time_ns"]) for k in (0, 1)]
assert abs((t[1] - t[0]) / 1e9 - 0.1) < 0.01
print(f"2. delta_timestamps across the gap of {second['trial_id']}: padded {pad}")

from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.datasets.factory import resolve_delta_timestamps
cfg = ACTConfig(device="cpu", pretrained_backbone_weights=None, chunk_size=5, n_action_steps=5)
policy = make_policy(cfg, ds_meta=ds.meta)
pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
train = LeRobotDataset(repo_id, root=root, delta_timestamps=resolve_delta_timestamps(cfg, ds.meta))
loader = torch.utils.data.DataLoader(train, batch_size=4, shuffle=True)
batch = pre(next(iter(loader)))
loss, _ = policy.forward(batch)
loss.backward()
assert torch.isfinite(loss), loss
inputs = sorted(k for k, f in cfg.input_features.items())
print(f"3. ACT from the features: inputs {inputs}, output {list(cfg.output_features)}, "
      f"loss {float(loss.detach()):.3f} (finite), backward ok")
"""


def _export(work: Path) -> Path:
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    from labeling.contract import read_manifest
    from labeling.export_cli import main as export_main
    from tests.support.training import write_dataset

    source = write_dataset(
        work / "dataset",
        n_trials=6,
        pairs_per_trial=12,
        image_size=64,
        without_baseline=frozenset(range(6)),
    )
    manifest = read_manifest(source)
    entry = manifest.trials[2]
    table = pq.read_table(source / entry.file)
    dropped = pa.concat_tables([table.slice(0, 5), table.slice(6)])  # pair 5: a 0.2 s gap
    pq.write_table(dropped, source / entry.file)
    entry.n_pairs -= 1
    manifest.n_pairs -= 1
    (source / "manifest.json").write_text(manifest.to_json())
    out = work / "lerobot"
    assert export_main([str(source), "--out", str(out)]) == 0
    assert np.isfinite(manifest.n_pairs)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--lerobot-python",
        type=Path,
        default=Path("/work/lerobot-venv/bin/python"),
        help="the interpreter of a virtual environment with lerobot installed",
    )
    parser.add_argument("--keep", type=Path, help="keep the export and the training output here")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per lerobot step")
    args = parser.parse_args()
    if not args.lerobot_python.is_file():
        print(
            f"lerobot_check: {args.lerobot_python} is not an interpreter; install lerobot in a "
            "venv of its own (see the module's docstring) and pass --lerobot-python",
            file=sys.stderr,
        )
        return 2
    work = Path(tempfile.mkdtemp(prefix="vt-lerobot-")) if args.keep is None else args.keep
    work.mkdir(parents=True, exist_ok=True)
    try:
        out = _export(work)
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
        env.pop("PYTHONPATH", None)
        subprocess.run(
            [str(args.lerobot_python), "-c", _CONSUMER, str(out), REPO_ID],
            check=True,
            env=env,
            timeout=args.timeout,
            cwd=work,
        )
        train = args.lerobot_python.parent / "lerobot-train"
        run = work / "act-run"
        shutil.rmtree(run, ignore_errors=True)
        cmd = [
            str(train),
            f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={out}",
            "--policy.type=act",
            "--policy.device=cpu",
            "--policy.pretrained_backbone_weights=null",
            "--policy.push_to_hub=false",
            "--steps=2",
            "--batch_size=2",
            "--num_workers=0",
            "--log_freq=1",
            "--save_checkpoint=false",
            "--wandb.enable=false",
            f"--output_dir={run}",
        ]
        done = subprocess.run(
            cmd, env=env, timeout=args.timeout, cwd=work, capture_output=True, text=True
        )
        tail = (done.stdout + done.stderr).strip().splitlines()[-6:]
        if done.returncode != 0:
            print("4. lerobot-train failed:\n" + "\n".join(tail), file=sys.stderr)
            return 1
        steps = [line for line in tail if "step:" in line]
        print(f"4. lerobot-train --policy.type=act --steps=2: exit 0; {steps[-1] if steps else ''}")
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
