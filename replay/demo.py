"""``make demo``: the whole chain on the simulated rig, through the same commands a user runs.

record static trials -> record open-loop fill trials -> label both -> train (``cpu`` preset) -> closed-loop fills
-> replay one fill into an .rrd -> pictures and a summary. Each stage runs only if its output is
missing or was made by a different command line, so re-running reuses what is there; models
trained with another preset than the one the command names now stop the demo with a message
(``--fresh``, ``make clean-demo``: start over; the old output folder is moved aside, never
deleted).
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from replay.cli_common import fill_stop_words
from schemas.cli import EXIT_BAD_INPUT, EXIT_OK
from schemas.metadata import MAX_VOLUME_ML


@dataclass(frozen=True, slots=True)
class DemoSize:
    """How much the demo records and trains. ``full`` is what ``make demo`` runs."""

    static_trials: int
    fill_trials: int
    grip_fill_trials: int
    """Open-loop fills at each of the grasp controller's light and heavy grips."""
    hold_s: float
    fills: int
    modalities: str
    epochs: int | None
    folds: int


SIZES = {
    # static trials, open-loop fills (nominal grip, each other grip), hold s, closed-loop fills,
    # modalities, epochs (None: the preset's), folds
    # what ``make demo`` runs: 92 trials, where the image branch starts to earn its weight
    # (48 trials: vision 9.7 ml, fused = touch + 0.03 image; 92: 6.4 ml, weight 0.13)
    "full": DemoSize(80, 6, 3, 5.0, 4, "all", None, 3),
    # the end-to-end test: every stage, as small as still means something
    "tiny": DemoSize(6, 1, 1, 1.5, 1, "fused", 1, 2),
}


def _bin(name: str) -> str:
    return str(Path(sys.executable).parent / name)


class _Stages:
    def __init__(self, out: Path) -> None:
        self.out = out
        self.timings: dict[str, float] = {}

    def run(
        self, name: str, argv: list[str], *, produces: Path, ok_codes: tuple[int, ...] = (0,)
    ) -> None:
        stamp = self.out / f".stage-{name}.json"
        command = shlex.join(argv)
        done = stamp.is_file() and json.loads(stamp.read_text()).get("command") == command
        if done and produces.exists():
            _refuse_another_preset(name, argv, produces.parent)
            print(f"[demo] {name}: reusing {produces} (pass --fresh to start over)", flush=True)
            return
        print(f"[demo] {name}: {command}", flush=True)
        t0 = time.monotonic()
        res = subprocess.run(argv, check=False)
        elapsed = time.monotonic() - t0
        if res.returncode not in ok_codes:
            raise SystemExit(f"[demo] {name} failed with exit code {res.returncode}: {command}")
        self.timings[name] = elapsed
        stamp.write_text(json.dumps({"command": command, "seconds": round(elapsed, 1)}) + "\n")
        print(f"[demo] {name}: done in {elapsed:.0f} s", flush=True)


def _refuse_another_preset(name: str, argv: list[str], out: Path) -> None:
    """A training stage about to be reused whose models the same command would now train with
    another preset stops the demo (SystemExit)."""
    if Path(argv[0]).name != "vt-train":
        return
    from training.cli import preset_change_of

    changed = preset_change_of(argv[1:])
    if changed:
        raise SystemExit(
            f"[demo] {name}: {out} was trained with another preset than the one it names now "
            f"({', '.join(changed[:4])}); `make clean-demo` (or --fresh) starts the demo over"
        )


def _first_log(folder: Path) -> Path:
    logs = sorted(folder.glob("*.mcap"))
    if not logs:
        raise SystemExit(f"[demo] no logs in {folder}")
    return logs[0]


def run_demo(out: Path, size: DemoSize, *, seed: int) -> dict[str, object]:
    out.mkdir(parents=True, exist_ok=True)
    stages = _Stages(out)
    raw, fills_raw = out / "raw", out / "raw_fill"
    dataset, train, fills = out / "dataset", out / "train", out / "fills"
    # fmt: off
    stages.run("record-static", [
        _bin("vt-record"), "--rig", "sim", "--trials", str(size.static_trials), "--out", str(raw),
        "--seed", str(seed), "--hold-s", str(size.hold_s), "--resume"], produces=raw)
    # open-loop fills from empty to the top of the range: training data for what a fill shows
    # (the pouring stream, a moving level), every volume on the way with the exact ground truth
    stages.run("record-fill", [
        _bin("vt-record"), "--rig", "sim", "--trials", str(size.fill_trials), "--fill-to-ml", f"{MAX_VOLUME_ML:g}",
        "--out", str(fills_raw), "--seed", str(seed + 1), "--resume"], produces=fills_raw)
    # and at the grasp controller's light and heavy grips (0.6 and 1.6 x the rig's 4 N), which
    # the closed-loop fills command below 50 and above 100 ml
    grip_raws = []
    for k, grip in enumerate(("2.4", "6.4")):
        grip_raw = out / f"raw_fill_grip{grip}"
        stages.run(f"record-fill-grip{grip}", [
            _bin("vt-record"), "--rig", "sim", "--trials", str(size.grip_fill_trials),
            "--fill-to-ml", f"{MAX_VOLUME_ML:g}", "--grip-force-n", grip, "--out", str(grip_raw),
            "--seed", str(seed + 10 * (k + 1)), "--resume"], produces=grip_raw)
        grip_raws.append(str(grip_raw))
    stages.run("label", [
        _bin("vt-label"), str(raw), str(fills_raw), *grip_raws, "--out", str(dataset)],
        produces=dataset / "manifest.json")
    train_argv = [
        _bin("vt-train"), str(dataset), "--out", str(train), "--preset", "cpu",
        "--modality", size.modalities, "--task", "multi", "--folds", str(size.folds),
        "--seed", str(seed)]
    if size.epochs is not None:
        train_argv += ["--epochs", str(size.epochs)]
    stages.run("train", train_argv, produces=train / "metrics.json")
    model = train / "fused-multi" / "model.ckpt"
    stages.run("fill", [
        _bin("vt-fill"), "--rig", "sim", "--model", str(model), "--target-ml", "80",
        "--trials", str(size.fills), "--out", str(fills), "--seed", str(seed + 2),
        "--json", str(out / "fills.json")], produces=out / "fills.json",
        ok_codes=(0, 1))  # 1: a fill's pump was stopped early, which the summary says
    rrd = out / "replay.rrd"
    stages.run("replay", [
        _bin("vt-replay"), str(_first_log(fills)), "--model", str(model), "--rerun", str(rrd),
        "--json", str(out / "replay.json"), "--plots", str(out)], produces=rrd)
    # fmt: on
    stages.run(
        "pictures",
        [sys.executable, "-m", "replay.pictures", "--demo", str(out)],
        produces=out / "table1.png",
    )
    return {"timings": stages.timings, "rrd": rrd}


def _summary(out: Path) -> str:
    lines = ["", "== vt-liquid demo summary =="]
    manifest = json.loads((out / "dataset" / "manifest.json").read_text())
    scenarios = [t.get("scenario", "static") for t in manifest["trials"]]
    lines.append(
        f"dataset: {manifest['n_pairs']} image/tactile pairs from {scenarios.count('static')} "
        f"static and {scenarios.count('fill')} fill trials (simulated), "
        f"{manifest['n_classes']} classes of 10 ml"
    )
    table = out / "train" / "table.md"
    if table.is_file():
        lines += [
            "",
            "Table 1 analog (mean absolute volume error, ml; cpu preset):",
            table.read_text(),
        ]
    fills = json.loads((out / "fills.json").read_text())
    err = fills.get("error_ml", {})
    stopped_by: dict[str, int] = {}
    for variant in fills.get("variants", {}).values():
        for how, n in variant.get("stopped_by", {}).items():
            stopped_by[how] = stopped_by.get(how, 0) + n
    ways = ", ".join(f"{n} by {fill_stop_words(how)}" for how, n in sorted(stopped_by.items()))
    runs = fills.get("runs_detail", [])
    within = sum(1 for r in runs if r.get("error_ml") is not None and r["error_ml"] <= 3.0)
    lines.append(
        f"closed-loop fills to {fills.get('target_ml')} ml, {fills.get('runs')} runs, stopped: "
        f"{ways or 'n/a'}; the paper's E = |Ve - Vg| (Ve the target, Vg the volume after the "
        f"stop): mean {err.get('mean', float('nan')):.1f} ml, sd {err.get('sd', float('nan')):.1f}"
        f" ml; {within} of {len(runs)} fills ended within 3 ml of the target"
    )
    for r in runs:
        if r.get("final_ml") is not None:
            lines.append(
                f"  {Path(r['log']).name}: stopped at {r['final_ml']:.1f} ml "
                f"(E {r['error_ml']:.1f} ml, "
                f"{fill_stop_words(r['fill_stop']) if r.get('fill_stop') else r.get('status')})"
            )
    variants: dict[str, Any] = fills.get("variants", {})
    first: dict[str, Any] = next(iter(variants.values()), {})
    overshoot = first.get("overshoot_ml", {})
    if overshoot:
        lines.append(
            f"  final volume - target over all runs: mean {overshoot['mean']:+.1f} ml, "
            f"sd {overshoot['sd']:.1f} ml (see fill_estimate.png)"
        )
    lines.append(f"pictures: {', '.join(sorted(p.name for p in out.glob('*.png')))} in {out}")
    lines.append(f"replay: {out / 'replay.rrd'}  -> open it with: rerun {out / 'replay.rrd'}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="vt-demo", description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder")
    parser.add_argument("--size", choices=sorted(SIZES), default="full")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--fresh", action="store_true", help="move the old output aside first")
    args = parser.parse_args(argv)
    if args.fresh and args.out.exists():
        aside = args.out.with_name(f"{args.out.name}.old-{time.strftime('%Y%m%d-%H%M%S')}")
        shutil.move(args.out, aside)
        print(f"[demo] moved the previous demo to {aside}", flush=True)
    t0 = time.monotonic()
    try:
        run_demo(args.out, SIZES[args.size], seed=args.seed)
    except SystemExit as exc:
        print(exc, file=sys.stderr)
        return EXIT_BAD_INPUT
    print(_summary(args.out))
    print(f"\n[demo] finished in {time.monotonic() - t0:.0f} s")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
