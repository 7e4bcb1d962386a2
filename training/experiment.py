"""A whole ``vt-train`` run: every variant, K-fold cross-validation, final models, tables.

Layout of RUN/::

    run.json                  exact config, preset and its differences from the paper, dataset
                              manifest sha256, software versions, seed, devices
    table.md, metrics.json    Table 1 analog (mean +/- standard error over folds)
    <variant>/fold<k>/metrics.json   one held-out fold (and its per-epoch history)
    <variant>/fold<k>/predictions.npz   its held-out frames: rows, trial ids, predicted and
                              true volumes (what the interval of the all-data model is made of)
    <variant>/fold<k>/last.pt        while a fold trains: the resumable state
    <variant>/final/metrics.json     the all-data model's history
    <variant>/model.ckpt      the all-data model (training.checkpoint)
    <variant>/curves.png      training curves

A rerun of the same command on the same RUN resumes: finished folds are read back, an
unfinished one continues from its ``last.pt``. ``run.json``'s ``status`` says how the run
stands: ``running`` (while a vt-train holds ``RUN/.vt-train.lock``), ``finished``, ``failed``
(with the one-line ``error``: a full disk, a bad frame) or ``interrupted`` (Ctrl-C). A RUN
holding a finished run with another configuration is refused; one holding a run that did not
finish (failed, interrupted, or ``running`` with its lock free: the process died) is moved
aside to ``RUN.failed-N``, nothing in it lost, and the new run starts in RUN. A RUN another
vt-train is writing is refused at once.

Every run also cross-validates the closed-form reference estimators of
:mod:`training.reference` on the same folds and held-out frames, and turns each variant's
held-out errors into a split-conformal interval (:func:`training.metrics.interval_check`).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Final

import cv2
import numpy as np
import torch

from schemas.errors import ConfigError, DiskFullError, OutputExistsError, VtError
from schemas.files import FileReadError, FolderBusy, lock_folder, read_regular
from schemas.tactile import N_CHANNELS
from training.checkpoint import read_info, save_checkpoint, software_version
from training.curves import plot_curves
from training.data import LoadedDataset, load_dataset, spaced_rows
from training.ddp import DistContext
from training.folds import Fold, Split, make_folds
from training.metrics import INTERVAL_LEVEL, FoldMetrics, IntervalCheck, interval_check
from training.model import Modality, ModelConfig, Task
from training.preprocess import TACTILE_INPUTS
from training.presets import Preset, differences_from_paper
from training.reference import (
    IMAGE_GRID,
    IMAGE_REFERENCE,
    INNER_FOLDS,
    ReferenceResult,
    run_image_reference,
    run_references,
)
from training.table import table_json, table_markdown, variant_name
from training.train import FitSpec, fit, predict_rows

RUN_RECORD = "run.json"
PREDICTIONS = "predictions.npz"


@dataclass(frozen=True, slots=True)
class Variant:
    """One model of the table: what it reads, how it is trained, its name in RUN/."""

    modality: Modality
    task: Task
    tactile_input: str
    name: str


@dataclass(frozen=True, slots=True)
class ExperimentPlan:
    """What ``vt-train`` was asked to do, resolved (see ``training.cli.TrainConfig``)."""

    dataset: Path
    out: Path
    preset: Preset
    modalities: tuple[Modality, ...]
    tasks: tuple[Task, ...]
    folds: int
    split: Split
    seed: int
    device: torch.device
    pretrained: Path | None
    num_workers: int
    final_models: bool = True
    show_progress: bool = True
    threads: int | None = None
    """torch intra-op threads; None keeps torch's default."""
    tactile_inputs: tuple[str, ...] = ("raw",)
    """The tactile inputs to train (``raw``, ``tared``; :func:`training.data.tactile_inputs`).
    The first names the plain variants (``tactile-multi``); a second one trains the tactile and
    fused variants again, named with its suffix (``tactile-multi-raw``). Vision-only variants
    do not read the skin and are trained once."""

    @property
    def autocast(self) -> bool:
        return self.device.type == "cuda" or (self.device.type == "cpu" and self.preset.bf16_cpu)

    @property
    def tactile_input(self) -> str:
        """The input of the plain variants."""
        return self.tactile_inputs[0]

    def variants(self) -> list[Variant]:
        """Every model to cross-validate, in training order (the first input's, then the
        others')."""
        out = [
            Variant(m, t, self.tactile_input, variant_name(m, t))
            for t in self.tasks
            for m in self.modalities
        ]
        for extra in self.tactile_inputs[1:]:
            out += [
                Variant(m, t, extra, variant_name(m, t, extra))
                for t in self.tasks
                for m in self.modalities
                if m != "vision"
            ]
        return out

    def config_record(self) -> dict[str, Any]:
        """The part of the record a resumed run must match exactly (as JSON reads it back)."""
        record = {
            "preset": self.preset.to_dict(),
            "modalities": list(self.modalities),
            "tasks": list(self.tasks),
            "folds": self.folds,
            "split": self.split,
            "seed": self.seed,
            "pretrained": None if self.pretrained is None else str(self.pretrained),
            "autocast_bf16": self.autocast,
            "final_models": self.final_models,
        }
        if self.tactile_inputs != ("raw",):  # a run from before the option reads back equal
            record["tactile_inputs"] = list(self.tactile_inputs)
        return json.loads(json.dumps(record))


def _write_json(path: Path, obj: Any) -> None:
    _write_text(path, json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n")


def _write_text(path: Path, text: str) -> None:
    """Write under a temporary name, then rename: a failed write (a full disk) leaves the file
    as it was, and no temporary behind."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:  # a failed write names no file: name the one it was for
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    finally:
        tmp.unlink(missing_ok=True)


def _clean(obj: Any) -> Any:
    """NaN and infinities -> None, recursively, so records stay valid JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    return obj


MAX_RUN_RECORD_BYTES: Final = 16 * 1024 * 1024
"""``run.json`` is a few KiB; a larger file is not one."""


def _read_run_record(path: Path) -> dict[str, Any] | None:
    """``RUN/run.json`` as a dict; None when it is missing, not a regular file (a FIFO, a
    device), too large, or not a JSON object."""
    try:
        raw = read_regular(path, limit=MAX_RUN_RECORD_BYTES, what="run record")
        record = json.loads(raw.decode("utf-8"))
    except (FileReadError, ValueError, RecursionError):
        return None
    return record if isinstance(record, dict) else None


RUN_LOCK = ".vt-train.lock"
"""Held (``flock``) by the ``vt-train`` writing a run folder, for as long as it runs."""
RUN_STATUSES: Final = ("running", "finished", "failed", "interrupted")
"""``run.json``'s ``status``: ``running`` while a vt-train works on it, then how it ended."""


def run_status(record: dict[str, Any]) -> str:
    """How the run a ``run.json`` describes ended; a record from before ``status`` existed is
    ``finished`` when it has ``finished_at``, else ``unknown``."""
    status = record.get("status")
    if status in RUN_STATUSES:
        return str(status)
    return "finished" if "finished_at" in record else "unknown"


def _lock_run(out: Path) -> IO[str]:
    """Take the run folder's lock without waiting; raises :class:`OutputExistsError` at once
    when another vt-train holds it."""
    try:
        return lock_folder(out, RUN_LOCK)
    except FolderBusy:
        raise OutputExistsError(
            out, "another vt-train is running in it; wait for it or choose another --out"
        ) from None


def _set_aside(out: Path) -> Path:
    """Rename the run folder ``out`` to the first free ``<out>.failed-N`` (nothing in it is
    lost) and return the new name."""
    for n in range(1, 10_000):
        aside = out.with_name(f"{out.name}.failed-{n}")
        if aside.exists() or aside.is_symlink():
            continue
        try:
            os.rename(out, aside)
        except FileExistsError:
            continue
        except OSError as exc:
            raise OutputExistsError(
                out, f"it holds a failed run that cannot be moved aside ({exc.strerror or exc})"
            ) from None
        return aside
    raise OutputExistsError(out, "it holds a failed run and no free name to move it to")


def _check_existing(
    plan: ExperimentPlan, data: LoadedDataset, record: dict[str, Any], lock_free: bool
) -> bool:
    """Refuse a RUN/ that is not empty unless it holds this very run (which then resumes) or a
    run that did not finish (failed, interrupted, or stopped without a word: its lock is free),
    which a run with another configuration replaces: the old folder is moved aside to
    ``RUN.failed-N``. Returns True when it was."""
    path = plan.out / RUN_RECORD
    if path.exists() or path.is_symlink():
        old = _read_run_record(path)
        if old is None:
            raise OutputExistsError(plan.out, "its run.json is unreadable; choose another --out")
        dataset = old.get("dataset")
        same_data = (
            isinstance(dataset, dict) and dataset.get("manifest_sha256") == data.manifest_sha256
        )
        if old.get("config") == record["config"] and same_data:
            record["started_at"] = old.get("started_at", record["started_at"])
            record["resumed_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            return False
        status = run_status(old)
        if status in ("failed", "interrupted") or (status == "running" and lock_free):
            aside = _set_aside(plan.out)
            why = old.get("error") if status == "failed" else None
            print(
                f"vt-train: note: {plan.out} held a run that did not finish ({status}"
                + (f": {str(why)[:200]}" if why else "")
                + f") with another configuration or dataset; moved it to {aside}",
                file=sys.stderr,
            )
            return True
        raise OutputExistsError(
            plan.out,
            f"it holds a {'finished ' if status == 'finished' else ''}run with another "
            "configuration or dataset; choose another --out",
        )
    if plan.out.exists() and (not plan.out.is_dir() or _has_other_files(plan.out)):
        raise OutputExistsError(plan.out, "it is not an empty folder and holds no vt-train run")
    return False


def _has_other_files(out: Path) -> bool:
    return any(p.name != RUN_LOCK for p in out.iterdir())


def _prepare_run_dir(plan: ExperimentPlan, data: LoadedDataset, ctx: DistContext) -> dict[str, Any]:
    """Create RUN/ or check that it holds a compatible run; returns the record."""
    record = {
        "config": plan.config_record(),
        "dataset": {
            "path": str(plan.dataset),
            "manifest_sha256": data.manifest_sha256,
            "n_pairs": len(data.pairs),
            "n_trials": data.n_trials,
            "n_classes": data.manifest.n_classes,
            "max_volume_ml": data.manifest.max_volume_ml,
        },
        "preset_differences_from_paper": differences_from_paper(plan.preset),
        "software": {
            "vt_liquid": software_version(),
            "torch": torch.__version__,
            "python": platform.python_version(),
            "numpy": np.__version__,
        },
        "seed": plan.seed,
        "device": str(plan.device),
        "torch_threads": torch.get_num_threads(),
        "world_size": ctx.world_size,
        "command": sys.argv,
        "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    record["status"] = "running"
    path = plan.out / RUN_RECORD
    error: VtError | None = None
    if ctx.is_main:  # one process decides, so the others cannot race its writes
        try:
            lock = _lock_run(plan.out) if plan.out.is_dir() else None
            try:
                if _check_existing(plan, data, record, lock_free=lock is not None):
                    if lock is not None:
                        lock.close()  # it moved aside with the failed run
                    lock = None
                if lock is None:
                    _make_run_dir(plan.out)
                    lock = _lock_run(plan.out)
                _write_json(path, _clean(record))
            except BaseException:
                if lock is not None:
                    lock.close()
                raise
            _run_locks[plan.out] = lock
        except VtError as exc:
            error = exc
        except OSError as exc:
            error = DiskFullError(f"{plan.out}: cannot write the run record ({exc.strerror})")
    if ctx.any_flag(error is not None):
        raise error or OutputExistsError(plan.out, "see the first process's message")
    ctx.barrier()
    return record


_run_locks: dict[Path, IO[str]] = {}
"""The lock of each run folder this process is writing (main process only)."""


def _make_run_dir(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputExistsError(out, "it is a file, not a run folder") from None
    except OSError as exc:
        raise DiskFullError(f"--out {out}: cannot create it ({exc.strerror or exc})") from None


def _unlock_run(out: Path) -> None:
    lock = _run_locks.pop(out, None)
    if lock is not None:
        lock.close()


_TMP_NAME: Final = re.compile(r"^\.(?P<name>.+)\.tmp-\d+(\.[A-Za-z0-9]+)?$")


def _written_name(filename: object) -> str:
    """The file a failed write was for: ``RUN/x/.curves.png.tmp-123.png`` -> ``RUN/x/curves.png``."""
    if filename is None:
        return ""
    path = Path(os.fsdecode(filename)) if isinstance(filename, str | bytes) else Path(str(filename))
    match = _TMP_NAME.match(path.name)
    return str(path.with_name(match.group("name")) if match else path)


def _mark_ended(plan: ExperimentPlan, record: dict[str, Any], status: str, error: str) -> None:
    """Record in ``run.json`` how the run ended (best effort: on a full disk it may not fit;
    the lock, free once this process ends, then tells the same)."""
    record["status"] = status
    record["ended_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    if error:
        record["error"] = error[:500]
    with contextlib.suppress(OSError, ValueError):
        _write_json(plan.out / RUN_RECORD, _clean(record))


@dataclass(slots=True)
class HeldOut:
    """One fold's held-out frames and what the model predicted for them."""

    rows: np.ndarray
    """Dataset rows (int64), in evaluation order."""
    trial_id: np.ndarray
    pred_ml: np.ndarray
    true_ml: np.ndarray

    @property
    def abs_error_ml(self) -> np.ndarray:
        return np.abs(self.pred_ml - self.true_ml)

    def save(self, path: Path) -> None:
        """``foldK/predictions.npz`` (written atomically; plain arrays, no pickles)."""
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        with tmp.open("wb") as f:
            np.savez(
                f,
                rows=self.rows.astype(np.int64),
                trial_id=self.trial_id.astype(str),
                pred_ml=self.pred_ml.astype(np.float64),
                true_ml=self.true_ml.astype(np.float64),
            )
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path) -> HeldOut | None:
        """None when the file is missing (a fold finished by an older version) or unreadable."""
        try:
            with np.load(path, allow_pickle=False) as z:
                out = cls(z["rows"], z["trial_id"].astype(object), z["pred_ml"], z["true_ml"])
        except (OSError, ValueError, KeyError):
            return None
        n = len(out.rows)
        return out if len(out.trial_id) == len(out.pred_ml) == len(out.true_ml) == n else None


@dataclass(slots=True)
class FoldResult:
    metrics: FoldMetrics
    history: list[dict[str, Any]]
    held_out: HeldOut | None = None


@dataclass(slots=True)
class VariantResult:
    folds: list[FoldResult] = field(default_factory=list)
    interval: IntervalCheck | None = None

    @property
    def metrics(self) -> list[FoldMetrics]:
        return [f.metrics for f in self.folds]


def _fold_metrics(path: Path) -> tuple[FoldMetrics, list[dict[str, Any]]] | None:
    if not path.exists():
        return None
    raw = json.loads(path.read_text(encoding="utf-8"))
    return FoldMetrics(**raw["metrics"]), raw["history"]


def held_out_rows(data: LoadedDataset, fold: Fold, frames_per_trial: int | None) -> np.ndarray:
    """The held-out rows a fold is scored on, learned models and references alike: every
    frame of each held-out trial, or ``frames_per_trial`` evenly spaced ones."""
    return spaced_rows(data.rows_by_trial(fold.test), frames_per_trial=frames_per_trial)


def _fold_record(held: HeldOut, has_cls: bool, correct: np.ndarray, fold: int) -> FoldMetrics:
    err = held.pred_ml - held.true_ml
    n = len(err)
    return FoldMetrics(
        fold=fold,
        mae_ml=float(np.abs(err).mean()) if n else float("nan"),
        rmse_ml=float(np.sqrt((err**2).mean())) if n else float("nan"),
        accuracy=float(correct.mean()) if has_cls and n else None,
        n_test=n,
        n_test_trials=len(set(held.trial_id.tolist())),
    )


def _interval(result: VariantResult) -> IntervalCheck | None:
    """The split-conformal half-width over every fold's held-out frames and its
    leave-one-fold-out coverage; None when a fold's predictions are not recorded."""
    held = [f.held_out for f in result.folds]
    if not held or any(h is None or len(h.rows) == 0 for h in held):
        return None
    return interval_check(
        [h.abs_error_ml for h in held if h is not None],
        [h.trial_id for h in held if h is not None],
        level=INTERVAL_LEVEL,
    )


def _run_variant(
    plan: ExperimentPlan,
    data: LoadedDataset,
    ctx: DistContext,
    variant: Variant,
    folds: list[Fold],
    signature_base: dict[str, Any],
) -> VariantResult:
    vdir = plan.out / variant.name
    spec = FitSpec(
        variant=variant.name,
        config=ModelConfig(
            modality=variant.modality,
            task=variant.task,
            n_classes=data.manifest.n_classes,
            tactile_branch=plan.preset.tactile_branch,  # type: ignore[arg-type]
            tactile_inputs=N_CHANNELS + 1 if plan.preset.grip_force_input else N_CHANNELS,
        ),
        preset=plan.preset,
        seed=plan.seed,
        device=plan.device,
        autocast=plan.autocast,
        pretrained=plan.pretrained,
        num_workers=plan.num_workers,
        show_progress=plan.show_progress,
        tactile_input=variant.tactile_input,
    )
    result = VariantResult()
    histories: dict[str, list[dict[str, Any]]] = {}
    for fold in folds:
        done = _run_fold(plan, data, ctx, spec, fold, vdir, signature_base)
        result.folds.append(done)
        histories[f"fold {fold.index}"] = done.history
    result.interval = _interval(result)
    if plan.final_models:
        histories["final"] = _final_model(
            plan, data, ctx, spec, vdir, signature_base, result.interval
        )
    if ctx.is_main:
        try:
            plot_curves(vdir / "curves.png", variant.name, histories)
        except OSError as exc:  # a failed write names no file (or a temporary one)
            raise OSError(exc.errno, exc.strerror, str(vdir / "curves.png")) from None
    return result


def _run_fold(
    plan: ExperimentPlan,
    data: LoadedDataset,
    ctx: DistContext,
    spec: FitSpec,
    fold: Fold,
    vdir: Path,
    signature_base: dict[str, Any],
) -> FoldResult:
    """One cross-validation fold: read back if finished, else train (resuming) and evaluate."""
    fdir = vdir / f"fold{fold.index}"
    done = _fold_metrics(fdir / "metrics.json")
    if done is not None:
        return FoldResult(*done, held_out=HeldOut.load(fdir / PREDICTIONS))
    if ctx.is_main:
        fdir.mkdir(parents=True, exist_ok=True)
    ctx.barrier()
    signature = json.dumps(
        {**signature_base, "variant": spec.variant, "fold": fold.index}, sort_keys=True
    )
    model, info, history = fit(
        data,
        fold.train,
        fold.test,
        spec=spec,
        label=f"{spec.variant} fold {fold.index + 1}/{plan.folds}",
        ctx=ctx,
        state_path=fdir / "last.pt",
        signature=signature,
    )
    rows = held_out_rows(data, fold, plan.preset.eval_frames_per_trial)
    pred, correct = predict_rows(
        model,
        info,
        data,
        rows,
        ctx=ctx,
        batch_size=plan.preset.batch_size,
        num_workers=plan.num_workers,
    )
    held = HeldOut(rows, data.pairs.trial_id[rows], pred, data.pairs.volume_ml[rows])
    metrics = _fold_record(held, spec.config.has_cls, correct, fold.index)
    test_trials = sorted(set(data.pairs.trial_id[fold.test].tolist()))
    if ctx.is_main:
        held.save(fdir / PREDICTIONS)  # before metrics.json, which marks the fold done
        record = {"metrics": metrics.to_dict(), "history": history, "test_trials": test_trials}
        _write_json(fdir / "metrics.json", _clean(record))
        (fdir / "last.pt").unlink(missing_ok=True)
    ctx.barrier()
    return FoldResult(metrics, history, held)


def _final_model(
    plan: ExperimentPlan,
    data: LoadedDataset,
    ctx: DistContext,
    spec: FitSpec,
    vdir: Path,
    signature_base: dict[str, Any],
    interval: IntervalCheck | None = None,
) -> list[dict[str, Any]]:
    """The variant trained on all data, saved as ``<variant>/model.ckpt`` with the
    cross-validated interval's half-width (``interval_ml``, None when it is not finite or
    not known)."""
    fdir = vdir / "final"
    ckpt = vdir / "model.ckpt"
    done = _fold_metrics(fdir / "metrics.json")
    if done is not None and ckpt.exists():
        read_info(ckpt)  # a damaged checkpoint raises rather than being reported as done
        return done[1]
    if ctx.is_main:
        fdir.mkdir(parents=True, exist_ok=True)
    ctx.barrier()
    signature = json.dumps(
        {**signature_base, "variant": spec.variant, "fold": "final"}, sort_keys=True
    )
    all_rows = np.arange(len(data.pairs))
    model, info, history = fit(
        data,
        all_rows,
        None,
        spec=spec,
        label=f"{spec.variant} final",
        ctx=ctx,
        state_path=fdir / "last.pt",
        signature=signature,
    )
    if interval is not None and math.isfinite(interval.half_width_ml):
        info.interval_ml = float(interval.half_width_ml)
        info.interval_level = float(interval.level)
    if ctx.is_main:
        save_checkpoint(ckpt, model, info)
        last = history[-1] if history else {}
        metrics = FoldMetrics(
            fold=-1,
            mae_ml=float(last.get("train_mae_ml") or float("nan")),
            rmse_ml=float("nan"),
            accuracy=None,
            n_test=0,
            n_test_trials=0,
        )
        record = {
            "metrics": metrics.to_dict(),
            "history": history,
            "model_id": info.model_id,
            "interval_ml": info.interval_ml,
            "interval_level": info.interval_level,
        }
        _write_json(fdir / "metrics.json", _clean(record))
        (fdir / "last.pt").unlink(missing_ok=True)
    ctx.barrier()
    return history


def _cpu_times() -> tuple[int, int]:
    """(busy, total) jiffies of all CPUs from /proc/stat (Linux)."""
    with open("/proc/stat", encoding="ascii") as f:
        values = [int(v) for v in f.readline().split()[1:]]
    idle = values[3] + (values[4] if len(values) > 4 else 0)  # idle + iowait
    return sum(values) - idle, sum(values)


def busy_cores(window_s: float = 0.5) -> float:
    """Cores' worth of CPU other processes use right now (sampled over ``window_s``, while this
    one waits); the 1-minute load average where /proc/stat is missing."""
    try:
        busy0, total0 = _cpu_times()
        time.sleep(window_s)
        busy1, total1 = _cpu_times()
    except (OSError, ValueError, IndexError):
        try:
            return os.getloadavg()[0]
        except OSError:
            return 0.0
    cores = os.cpu_count() or 1
    return cores * (busy1 - busy0) / max(total1 - total0, 1)


def _choose_threads(plan: ExperimentPlan) -> int:
    """torch's intra-op threads for this run: ``--threads``, else the count a run being
    resumed used (results depend on it), else the cores that other work leaves idle.

    Two threads on two cores that other processes also use wait on each other whenever one is
    descheduled: a ResNet step then takes 3-30x longer, while one thread degrades gracefully
    (docs/training.md). So with B cores' worth of other work running (:func:`busy_cores`,
    sampled now rather than the lagging load average, which still counts the labeler that ran
    a moment ago) on N cores we take ``max(1, N - round(B))``, once, and record it; the count
    stays fixed for the whole run.
    """
    if plan.threads is not None:
        return plan.threads
    old = _read_run_record(plan.out / RUN_RECORD)
    try:
        if old is not None:
            return max(1, int(old["torch_threads"]))
    except (ValueError, KeyError, TypeError, OverflowError):
        pass
    return max(1, torch.get_num_threads() - round(busy_cores()))


_INPUT_WORDS: Final = {
    "raw": "the 27 values as logged",
    "tared": "the 27 values minus the trial's pre-contact baseline",
}


def _check_inputs(plan: ExperimentPlan) -> None:
    inputs = plan.tactile_inputs
    bad = [i for i in inputs if i not in TACTILE_INPUTS]
    if not inputs or bad or len(set(inputs)) != len(inputs):
        raise ConfigError(
            f"tactile inputs {list(inputs)}: give one or more different ones of "
            f"{', '.join(TACTILE_INPUTS)}"
        )


def _references(
    plan: ExperimentPlan, data: LoadedDataset, folds: list[Fold]
) -> dict[str, dict[str, ReferenceResult]]:
    """Every reference on every tactile input of the run, on the folds and held-out frames the
    learned models use (a second or so for a whole run)."""
    rows = [held_out_rows(data, f, plan.preset.eval_frames_per_trial) for f in folds]
    out = {
        mode: run_references(data, folds, rows, mode=mode, seed=plan.seed)
        for mode in plan.tactile_inputs
    }
    if any(m != "tactile" for m in plan.modalities):  # a model sees the camera
        out["image"] = {IMAGE_REFERENCE: run_image_reference(data, folds, rows, seed=plan.seed)}
    return out


def _print_references(refs: dict[str, dict[str, ReferenceResult]]) -> None:
    for mode, by_kind in refs.items():
        for kind, ref in by_kind.items():
            maes = [f.mae_ml for f in ref.folds]
            print(
                f"reference {kind} ({mode} input): mean absolute error {np.mean(maes):.2f} ml "
                f"over {len(maes)} folds ({ref.seconds:.1f} s)",
                file=sys.stderr,
            )


def _reference_interval(ref: ReferenceResult) -> IntervalCheck | None:
    if not ref.predictions_ml or any(len(p) == 0 for p in ref.predictions_ml):
        return None
    errors = [np.abs(p - t) for p, t in zip(ref.predictions_ml, ref.truths_ml, strict=True)]
    return interval_check(errors, [np.asarray(r) for r in ref.trial_ids], level=INTERVAL_LEVEL)


def _captions(
    plan: ExperimentPlan, data: LoadedDataset, refs: dict[str, dict[str, ReferenceResult]]
) -> tuple[str, str, str]:
    first, *others = plan.tactile_inputs
    caption = (
        f"Mean absolute volume error (ml), mean ± standard error over {plan.folds} "
        f"{plan.split} folds; preset `{plan.preset.name}`, seed {plan.seed}, "
        f"{data.n_trials} trials, {len(data.pairs)} pairs. Tactile input `{first}` "
        f"({_INPUT_WORDS[first]})"
    )
    caption += "".join(
        f"; columns marked ({o}): tactile input `{o}` ({_INPUT_WORDS[o]})" for o in others
    )
    caption += "."
    grip = any("grip_force_n" in r.features for by in refs.values() for r in by.values())
    ref_caption = (
        "Reference estimators, closed form (numpy), on the same folds and held-out frames: "
        "`ridge` (ridge regression) and `poly2-ridge` (ridge on the standardised features, "
        "their pairwise products and squares) on the 27 tactile values of each input"
        + (" + the grip force" if grip else "")
        + (
            f"; `{IMAGE_REFERENCE}`: ridge on the stored image shrunk to "
            f"{IMAGE_GRID} x {IMAGE_GRID} RGB"
            if "image" in refs
            else ""
        )
        + f". Penalties chosen by an inner {INNER_FOLDS}-fold split, grouped by trial, of each "
        "training fold only. A learned model that does not beat them has learned no more than "
        "a linear (or quadratic) law of its input."
    )
    interval_caption = (
        f"{INTERVAL_LEVEL:.0%} split-conformal intervals: half-width = the "
        f"ceil((n + 1) · {INTERVAL_LEVEL}) / n quantile of the absolute errors over all n "
        "held-out frames of every fold (written into the all-data model's checkpoint); "
        "coverage of fold k = the share of its held-out frames within the half-width computed "
        "from the other folds' frames only (frames of a trial are correlated: this is the "
        "coverage for new trials)."
    )
    return caption, ref_caption, interval_caption


def _write_tables(
    plan: ExperimentPlan,
    data: LoadedDataset,
    results: dict[str, VariantResult],
    refs: dict[str, dict[str, ReferenceResult]],
) -> None:
    caption, ref_caption, interval_caption = _captions(plan, data, refs)
    labels = {
        mode: f"image, {IMAGE_GRID} x {IMAGE_GRID} RGB"
        if mode == "image"
        else f"tactile, {mode}"
        + (" + grip force" if any("grip_force_n" in r.features for r in by.values()) else "")
        for mode, by in refs.items()
    }
    learned = {name: r.metrics for name, r in results.items()}
    ref_folds = {mode: {k: r.folds for k, r in by.items()} for mode, by in refs.items()}
    details = {
        mode: {
            k: {
                "alpha_per_fold": r.alphas,
                "features": r.features,
                "inner_folds": INNER_FOLDS,
                "seconds": r.seconds,
            }
            for k, r in by.items()
        }
        for mode, by in refs.items()
    }
    intervals: dict[str, IntervalCheck | None] = {n: r.interval for n, r in results.items()}
    for mode, by in refs.items():
        for kind, ref in by.items():
            intervals[f"reference {kind} ({mode})"] = _reference_interval(ref)
    _write_text(
        plan.out / "table.md",
        table_markdown(
            learned,
            caption=caption,
            inputs=plan.tactile_inputs,
            references=ref_folds,
            reference_caption=ref_caption,
            reference_labels=labels,
            intervals=intervals,
            interval_caption=interval_caption,
        ),
    )
    _write_json(
        plan.out / "metrics.json",
        _clean(
            {
                **table_json(
                    learned,
                    inputs=plan.tactile_inputs,
                    references=ref_folds,
                    reference_details=details,
                    intervals=intervals,
                ),
                "preset": plan.preset.name,
                "split": plan.split,
                "folds": plan.folds,
                "tactile_input": plan.tactile_input,
                "tactile_inputs": list(plan.tactile_inputs),
                "interval_level": INTERVAL_LEVEL,
            }
        ),
    )


def run_experiment(plan: ExperimentPlan, ctx: DistContext) -> dict[str, list[FoldMetrics]]:
    """Run every variant of ``plan``; returns per-variant fold metrics and writes RUN/."""
    t0 = time.perf_counter()
    _check_inputs(plan)
    data = load_dataset(plan.dataset)  # bad input fails before anything else happens
    folds = make_folds(
        plan.split, data.pairs.trial_id, data.pairs.volume_ml, k=plan.folds, seed=plan.seed
    )
    # the references cost a second and fail early on a dataset their input cannot be made of
    refs = _references(plan, data, folds)
    torch.set_num_threads(_choose_threads(plan))
    # OpenCV's own thread pool would fight torch's threads for the cores while this process
    # decodes (0 loader workers) or shares them with workers; measured in bench_training.py
    cv2.setNumThreads(1)
    record = _prepare_run_dir(plan, data, ctx)
    try:
        results = _run_all(plan, data, ctx, folds, refs, record)
        if ctx.is_main:
            record["status"] = "finished"
            record["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            record["seconds_this_invocation"] = time.perf_counter() - t0
            _write_json(plan.out / RUN_RECORD, _clean(record))
    except KeyboardInterrupt:
        if ctx.is_main:
            _mark_ended(plan, record, "interrupted", "interrupted by Ctrl-C")
        raise
    except OSError as exc:
        # A write failed (a full disk): what was written stays, the run is marked failed and
        # the same command resumes it once there is room.
        where = _written_name(exc.filename) or str(plan.out)
        message = f"{where}: cannot write ({exc.strerror or exc})"
        if ctx.is_main:
            _mark_ended(plan, record, "failed", message)
        raise DiskFullError(
            f"{message}; the run is marked failed, run the same command again once there is "
            "room (it resumes)"
        ) from None
    except BaseException as exc:
        if ctx.is_main:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            _mark_ended(plan, record, "failed", f"{type(exc).__name__}: {first}")
        raise
    finally:
        _unlock_run(plan.out)
    ctx.barrier()
    return {name: r.metrics for name, r in results.items()}


def _run_all(
    plan: ExperimentPlan,
    data: LoadedDataset,
    ctx: DistContext,
    folds: list[Fold],
    refs: dict[str, dict[str, ReferenceResult]],
    record: dict[str, Any],
) -> dict[str, VariantResult]:
    if plan.show_progress and ctx.is_main:
        _print_references(refs)
    signature_base = {"config": record["config"], "dataset": data.manifest_sha256}
    results: dict[str, VariantResult] = {}
    for variant in plan.variants():
        results[variant.name] = _run_variant(plan, data, ctx, variant, folds, signature_base)
    if ctx.is_main:
        _write_tables(plan, data, results, refs)
    return results
