"""A vt-fill batch folder: its settings (:class:`FillSettings`, ``batch.json``), the fills it
holds and those still to record (:func:`plan_fills`), their ids, seeds and file names.

Built on vt-record's batch machinery (:mod:`recorder.batch_folder`; the trial specs of
:func:`recorder.batch.trial_spec`), and light to import: ``vt-fill`` checks its ``--out`` with
it before loading a model.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from recorder.batch import BatchSettings, trial_spec
from recorder.batch_folder import (
    BATCH_FILE,
    batch_id,
    check_partial,
    contradiction,
    load_settings,
    recorded,
    require_resume,
    settings_digest,
    trial_file,
    trial_id,
)
from rigs.rig import TrialSpec
from schemas.errors import ConfigError

FILL_PREFIX = "fill_"
KIND = "closedloop"
"""The batch-id kind of vt-fill's batches (vt-record's are its scenarios, static and fill)."""
VARIANT_SUFFIXES = ("", "_grasp", "_nograsp")


@dataclass(frozen=True, slots=True)
class FillSettings:
    """What makes a fill batch a batch: stored in ``batch.json``, checked on ``--resume``."""

    seed: int = 0
    model_id: str = ""
    target_ml: float = 0.0
    flow_ml_s: float | None = None
    """None: the protocol's flow."""
    start_ml: float = 0.0
    hold_s: float = 2.0
    filter: bool = False
    grasp: bool = True
    manipulation: bool = False
    grasp_eval: bool = False
    grip_force_n: float | None = None
    stop_rule: str = "estimate"
    stop_lead_s: float = 0.0
    """The pump law's lead, s (:class:`replay.controllers.PumpController`; 0: eq. 4.1)."""
    stop_confirm: int = 1
    """Consecutive "off" steps before the pump stops (1: eq. 4.1)."""
    rig: str = "sim"
    camera: bool = True
    kind: str = KIND
    """Tells a fill batch's ``batch.json`` from a ``vt-record`` batch's."""
    batch_id: str = ""

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2) + "\n"

    def variants(self) -> list[tuple[str, bool, str]]:
        """(name, with the grasp controller, file and id suffix) of each fill of a run."""
        if self.grasp_eval:
            return [
                ("grasp controller", True, "_grasp"),
                ("no grasp controller", False, "_nograsp"),
            ]
        return [("grasp controller" if self.grasp else "no grasp controller", self.grasp, "")]


def default_fill_batch_id(settings: FillSettings) -> str:
    """vt-record's scheme (:func:`recorder.batch_folder.batch_id`) with the kind ``closedloop``
    and a digest of every setting but the seed and the rig, which the id spells out."""
    rest = {k: v for k, v in asdict(settings).items() if k not in ("seed", "rig", "batch_id")}
    if not settings.stop_lead_s:
        del rest["stop_lead_s"]  # the ids of batches made before the lead existed stay theirs
    if settings.stop_confirm == 1:
        del rest["stop_confirm"]  # and those made before the confirmation
    variant = f"-{settings_digest(rest)}"
    return batch_id(rig=settings.rig, kind=KIND, seed=settings.seed, variant=variant)


def fill_spec(settings: FillSettings, index: int, suffix: str = "") -> TrialSpec:
    """The spec of fill ``index`` (scenario ``fill``; its seed from the batch seed and ``index``
    alone, as every trial of vt-record's batches)."""
    base = BatchSettings(
        seed=settings.seed,
        scenario="fill",
        volume_ml=settings.start_ml,
        fill_to_ml=settings.target_ml,
        flow_ml_s=settings.flow_ml_s,
        hold_s=settings.hold_s,
        grip_force_n=settings.grip_force_n,
        batch_id=settings.batch_id,
    )
    spec = trial_spec(base, index)
    return replace(
        spec, trial_id=trial_id(settings.batch_id, index, prefix=FILL_PREFIX, suffix=suffix)
    )


def fill_path(out: Path, index: int, suffix: str = "") -> Path:
    return trial_file(out, index, prefix=FILL_PREFIX, suffix=suffix)


def recorded_fills(out: Path) -> dict[int, set[str]]:
    """The fill logs in ``out``: run index -> the variant suffixes recorded for it."""
    return recorded(out, prefix=FILL_PREFIX, suffixes=VARIANT_SUFFIXES)


def refuse_unless_resume(out: Path, *, resume: bool) -> None:
    """A folder holding fill logs or ``batch.json`` is continued only with ``--resume``."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file, not a folder")
    found = recorded_fills(out)
    require_resume(out, logs=sum(len(v) for v in found.values()), resume=resume, what="fill logs")


_FLAGS = {  # each FillSettings key's vt-fill option as help shows it (tested against FillConfig)
    "seed": "--seed",
    "model_id": "--model",
    "target_ml": "--target-ml",
    "flow_ml_s": "--flow-ml-s",
    "start_ml": "--volume-ml",
    "hold_s": "--hold-s",
    "filter": "--filter",
    "grasp": "--no-grasp",
    "manipulation": "--manipulation",
    "grasp_eval": "--grasp-eval",
    "grip_force_n": "--grip-force-n",
    "stop_rule": "--stop-rule",
    "stop_lead_s": "--stop-lead-s",
    "stop_confirm": "--stop-confirm",
    "rig": "--rig",
    "camera": "--camera/--no-camera",
}


@dataclass(slots=True)
class FillPlan:
    settings: FillSettings
    runs: int
    pending: list[tuple[int, str, bool, str]]
    """(run index, variant name, with the grasp controller, suffix) of each fill to record."""
    existing: list[Path]


def plan_fills(out: Path, given: FillSettings, *, runs: int | None, resume: bool) -> FillPlan:
    """Resolve the batch's settings (``batch.json`` on resume) and list the fills to record.

    ``runs`` None: 1 for a new batch, the runs the batch holds on resume. Raises
    :class:`OutputExistsError` for a folder holding a batch without ``resume``,
    :class:`ConfigError` for settings that contradict the batch being resumed, and for a fill
    cut short that needs ``vt-recover`` first."""
    refuse_unless_resume(out, resume=resume)
    found = recorded_fills(out)
    batch_file = out / BATCH_FILE
    if resume and batch_file.exists():
        settings = load_settings(batch_file, FillSettings)
        if settings.kind != KIND:
            raise ConfigError(f"{batch_file}: not a vt-fill batch; use another --out")
        given_values = {k: v for k, v in asdict(given).items() if k not in ("batch_id", "kind")}
        mismatch = contradiction(settings, given_values)
        if mismatch is not None:
            key, value, stored = mismatch
            flag = _FLAGS[key]
            what = flag if isinstance(value, bool) else f"{flag} {value}"
            raise ConfigError(
                f"{what} contradicts the batch being resumed ({key} = {stored} in {batch_file});"
                " drop it or use another --out"
            )
    elif resume and found:
        raise ConfigError(f"{out} holds fill logs but no {BATCH_FILE}; cannot resume it")
    else:
        settings = replace(given, batch_id=default_fill_batch_id(given))
    n = runs if runs is not None else max(1, max(found, default=-1) + 1)
    pending, existing = [], []
    for i in range(n):
        for name, with_grasp, suffix in settings.variants():
            path = fill_path(out, i, suffix)
            if suffix in found.get(i, set()):
                existing.append(path)
                continue
            check_partial(path)
            pending.append((i, name, with_grasp, suffix))
    return FillPlan(settings=settings, runs=n, pending=pending, existing=existing)


def read_fill_settings(out: Path) -> FillSettings | None:
    """The settings of the fill batch in ``out`` (None: no ``batch.json``)."""
    batch_file = out / BATCH_FILE
    return load_settings(batch_file, FillSettings) if batch_file.exists() else None
