"""The run folder RUN/ of a ``vt-train`` run: its record ``run.json``, its lock, and what a rerun
finds there.

``run.json``'s ``status`` says how the run stands: ``running`` (while a vt-train holds
``RUN/.vt-train.lock``), ``finished``, ``failed`` (with the one-line ``error``: a full disk, a
bad frame) or ``interrupted`` (Ctrl-C).

A run grows: a command with the run's dataset and options but other ``--modality`` or
``--task`` adds its variants beside the run's own (``run.json``'s ``variants`` lists them all,
its ``config`` stays that of the command that started the run, ``added`` says when each
command's variants joined), and the tables show them all. A RUN holding a finished run with
another dataset or other options is refused with what differs (the dataset's digest, a preset
field, an option, and both values); one holding a run that did not finish (failed,
interrupted, or ``running`` with its lock free: the process died) is moved aside to
``RUN.failed-N``, nothing in it lost, and the new run starts in RUN. A RUN another vt-train is
writing is refused at once."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import platform
import re
import sys
import time
from pathlib import Path
from typing import IO, Any, Final

import numpy as np
import torch

from schemas.errors import DiskFullError, OutputExistsError, VtError
from schemas.files import FileReadError, FolderBusy, lock_folder, read_regular
from training.checkpoint import software_version
from training.data import LoadedDataset
from training.ddp import DistContext
from training.jsonfile import write_json
from training.plan import VARIANT_KEYS, ExperimentPlan, Variant
from training.presets import Preset, differences_from_paper, get_preset

RUN_RECORD = "run.json"

MAX_RUN_RECORD_BYTES: Final = 16 * 1024 * 1024
"""``run.json`` is a few KiB; a larger file is not one."""


def read_run_record(path: Path) -> dict[str, Any] | None:
    """``RUN/run.json`` as a dict; None when it is missing, not a regular file (a FIFO, a
    device), too large, or not a JSON object."""
    try:
        raw = read_regular(path, limit=MAX_RUN_RECORD_BYTES, what="run record")
        record = json.loads(raw.decode("utf-8"))
    except (FileReadError, ValueError, RecursionError):
        return None
    return record if isinstance(record, dict) else None


def preset_change(out: Path, preset: str = "cpu", *, epochs: int | None = None) -> list[str]:
    """The preset fields in which the run recorded in ``out`` (its ``run.json``) was trained
    otherwise than ``preset`` (a name or a ``.toml`` file) and ``epochs`` resolve to now; empty
    when no run is recorded there. What reuses a run folder by its command line alone (``make
    demo``, ``make results``) checks this: ``--preset cpu`` reads the same after the ``cpu``
    preset changed. A field the record predates counts at its default (fields are added with
    the earlier behaviour as their default)."""
    record = read_run_record(Path(out) / RUN_RECORD)
    if record is None:
        return []
    trained = (record.get("config") or {}).get("preset") or {}
    wanted = json.loads(json.dumps(get_preset(preset, epochs=epochs).to_dict()))
    defaults = {
        f.name: json.loads(json.dumps(f.default))
        for f in dataclasses.fields(Preset)
        if f.default is not dataclasses.MISSING
    }
    return [
        key
        for key, value in wanted.items()
        if key != "name"  # a label: the same settings under another name train the same
        and trained.get(key, defaults.get(key, dataclasses.MISSING)) != value
    ]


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


_OPTION_OF: Final = {
    "folds": "--folds",
    "split": "--split",
    "seed": "--seed",
    "fold_seed": "--fold-seed",
    "pretrained": "--pretrained",
    "autocast_bf16": "bf16 autocast (--device)",
    "final_models": "the all-data models (--no-final)",
    "tactile_inputs": "--tactile",
    "train_also": "--train-also",
    "finetune": "--finetune",
}
"""How a refusal names each key of ``run.json``'s ``config`` (:meth:`ExperimentPlan.config_record`)."""


def _word(value: object) -> str:
    if value is None:
        return "none"
    if isinstance(value, list):
        return ",".join(_word(v) for v in value) or "none"
    if isinstance(value, dict):
        return json.dumps(value, sort_keys=True)
    return str(value)


def _digest(value: object) -> str:
    return str(value)[:12] if isinstance(value, str) else "none"


def run_differences(old: dict[str, Any], config: dict[str, Any], data: LoadedDataset) -> list[str]:
    """What keeps a command from resuming or adding to the run a ``run.json`` (``old``)
    records: the dataset's digest, each preset field, each option (but ``--modality`` and
    ``--task``), each as "what: in the run, now"; empty when the command may. A field of the
    preset or an option the record predates counts at its default (they are added with the
    earlier behaviour as their default)."""
    out: list[str] = []
    dataset = old.get("dataset") if isinstance(old.get("dataset"), dict) else {}
    assert isinstance(dataset, dict)
    if dataset.get("manifest_sha256") != data.manifest_sha256:
        out.append(
            f"dataset digest (manifest sha256) {_digest(dataset.get('manifest_sha256'))} in the "
            f"run, {_digest(data.manifest_sha256)} now"
        )
    also_old = [
        t.get("manifest_sha256") for t in dataset.get("train_also") or [] if isinstance(t, dict)
    ]
    also_new = [t.manifest_sha256 for t in data.train_only]
    if also_old != also_new and len(also_old) == len(also_new):
        out.append(
            "--train-also dataset digest "
            f"{','.join(map(_digest, also_old))} in the run, {','.join(map(_digest, also_new))} now"
        )
    trained = old.get("config") if isinstance(old.get("config"), dict) else {}
    assert isinstance(trained, dict)
    preset_old = trained.get("preset") if isinstance(trained.get("preset"), dict) else {}
    assert isinstance(preset_old, dict)
    preset_new = config["preset"]
    defaults = {
        f.name: json.loads(json.dumps(f.default))
        for f in dataclasses.fields(Preset)
        if f.default is not dataclasses.MISSING
    }
    for key in [*preset_new, *(k for k in preset_old if k not in preset_new)]:
        was = preset_old.get(key, defaults.get(key))
        if was != preset_new.get(key, defaults.get(key)):
            out.append(
                f"preset field {key} {_word(was)} in the run, {_word(preset_new.get(key))} now"
            )
    keys = [*config, *(k for k in trained if k not in config)]
    for key in keys:
        if key == "preset" or key in VARIANT_KEYS or trained.get(key) == config.get(key):
            continue
        out.append(
            f"{_OPTION_OF.get(key, key)} {_word(trained.get(key))} in the run, "
            f"{_word(config.get(key))} now"
        )
    return out


def recorded_variants(old: dict[str, Any], plan: ExperimentPlan) -> list[Variant]:
    """The variants a ``run.json`` says its run holds: its ``variants``, else (a record from
    before runs grew) those its ``config``'s modalities and tasks make under ``plan``'s other
    options."""
    listed = old.get("variants")
    if isinstance(listed, list):
        try:
            return [
                Variant(v["modality"], v["task"], v["tactile_input"], v["name"]) for v in listed
            ]
        except (KeyError, TypeError):
            pass
    config = old.get("config") or {}
    try:
        made = dataclasses.replace(
            plan, modalities=tuple(config["modalities"]), tasks=tuple(config["tasks"]), earlier=()
        )
        return made.variants()
    except (KeyError, TypeError):
        return []


def extend_plan(plan: ExperimentPlan, data: LoadedDataset) -> ExperimentPlan:
    """``plan`` with the variants its run folder already holds (:attr:`ExperimentPlan.earlier`)
    when that run has ``plan``'s dataset and options (:func:`run_differences`); else ``plan``
    as it is (:func:`prepare_run_dir` then resumes, refuses or moves the old run aside)."""
    old = read_run_record(plan.out / RUN_RECORD)
    if old is None or plan.finetune is not None:
        return plan
    if run_differences(old, plan.config_record(), data):
        return plan
    return dataclasses.replace(plan, earlier=tuple(recorded_variants(old, plan)))


def _check_existing(
    plan: ExperimentPlan, data: LoadedDataset, record: dict[str, Any], lock_free: bool
) -> bool:
    """Refuse a RUN/ that is not empty unless it holds a run of this dataset and these options
    (which then resumes, and gains the variants asked that it lacks: ``plan`` was made by
    :func:`extend_plan`) or a run that did not finish (failed, interrupted, or stopped without a
    word: its lock is free), which a run of another dataset or options replaces: the old folder
    is moved aside to ``RUN.failed-N``. Returns True when it was."""
    path = plan.out / RUN_RECORD
    if path.exists() or path.is_symlink():
        old = read_run_record(path)
        if old is None:
            raise OutputExistsError(plan.out, "its run.json is unreadable; choose another --out")
        differ = run_differences(old, record["config"], data)
        if not differ:
            held = recorded_variants(old, plan)
            if any(v not in plan.variants() for v in held):  # run.json changed meanwhile
                raise OutputExistsError(plan.out, "its run changed as this one started; try again")
            now = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            new = [v.name for v in plan.variants() if v not in held]
            record["config"] = old.get("config", record["config"])
            record["started_at"] = old.get("started_at", record["started_at"])
            record["added"] = list(old.get("added") or [])
            if new:
                record["added"].append({"variants": new, "at": now, "command": sys.argv})
            else:
                record["resumed_at"] = now
            return False
        status = run_status(old)
        what = _what_differs(differ)
        if status in ("failed", "interrupted") or (status == "running" and lock_free):
            aside = _set_aside(plan.out)
            why = old.get("error") if status == "failed" else None
            print(
                f"vt-train: note: {plan.out} held a run that did not finish ({status}"
                + (f": {str(why)[:200]}" if why else "")
                + f") {what}; moved it to {aside}",
                file=sys.stderr,
            )
            return True
        raise OutputExistsError(
            plan.out,
            f"it holds a {'finished ' if status == 'finished' else ''}run {what}; choose "
            "another --out (a command with the run's dataset and options adds its variants "
            "beside the run's)",
        )
    if plan.out.exists() and (not plan.out.is_dir() or _has_other_files(plan.out)):
        raise OutputExistsError(plan.out, "it is not an empty folder and holds no vt-train run")
    return False


def _what_differs(differ: list[str]) -> str:
    data = any(d.startswith("dataset digest") for d in differ)
    options = any(not d.startswith("dataset digest") for d in differ)
    kind = " and ".join(
        w for w, on in (("another configuration", options), ("another dataset", data)) if on
    )
    return f"with {kind} ({'; '.join(differ)})"


def _has_other_files(out: Path) -> bool:
    return any(p.name != RUN_LOCK for p in out.iterdir())


def prepare_run_dir(plan: ExperimentPlan, data: LoadedDataset, ctx: DistContext) -> dict[str, Any]:
    """Create RUN/ or check that it holds a compatible run; returns the record."""
    record = {
        "config": plan.config_record(),
        "variants": [v.to_dict() for v in plan.variants()],
        "dataset": {
            "path": str(plan.dataset),
            "manifest_sha256": data.manifest_sha256,
            "n_pairs": len(data.pairs),
            "n_trials": data.n_trials,
            "n_classes": data.manifest.n_classes,
            "max_volume_ml": data.manifest.max_volume_ml,
            **(
                {
                    "train_also": [
                        {
                            "path": str(t.root),
                            "manifest_sha256": t.manifest_sha256,
                            "n_pairs": t.n_pairs,
                            "n_trials": t.n_trials,
                        }
                        for t in data.train_only
                    ]
                }
                if data.train_only
                else {}
            ),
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
                write_json(path, record)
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


def unlock_run(out: Path) -> None:
    lock = _run_locks.pop(out, None)
    if lock is not None:
        lock.close()


_TMP_NAME: Final = re.compile(r"^\.(?P<name>.+)\.tmp-\d+(\.[A-Za-z0-9]+)?$")


def written_name(filename: object) -> str:
    """The file a failed write was for: ``RUN/x/.curves.png.tmp-123.png`` -> ``RUN/x/curves.png``."""
    if filename is None:
        return ""
    path = Path(os.fsdecode(filename)) if isinstance(filename, str | bytes) else Path(str(filename))
    match = _TMP_NAME.match(path.name)
    return str(path.with_name(match.group("name")) if match else path)


def mark_ended(plan: ExperimentPlan, record: dict[str, Any], status: str, error: str) -> None:
    """Record in ``run.json`` how the run ended (best effort: on a full disk it may not fit;
    the lock, free once this process ends, then tells the same)."""
    record["status"] = status
    record["ended_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    if error:
        record["error"] = error[:500]
    with contextlib.suppress(OSError, ValueError):
        write_json(plan.out / RUN_RECORD, record)
