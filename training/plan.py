"""What ``vt-train`` was asked to do, resolved: the plan of a run and the variants it trains."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import torch

from training.finetune import Parent
from training.folds import Split
from training.presets import Preset
from training.table import variant_name
from training.variants import Modality, Task

VARIANT_KEYS: Final = ("modalities", "tasks")
"""The keys of :meth:`ExperimentPlan.config_record` that choose the variants: a run folder's
variants accumulate over commands that differ in these alone."""


@dataclass(frozen=True, slots=True)
class Variant:
    """One model of the table: what it reads, how it is trained, its name in RUN/."""

    modality: Modality
    task: Task
    tactile_input: str
    name: str

    def to_dict(self) -> dict[str, str]:
        """As ``run.json``'s ``variants`` lists it."""
        return {
            "name": self.name,
            "modality": self.modality,
            "task": self.task,
            "tactile_input": self.tactile_input,
        }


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
    fold_seed: int | None = None
    """The seed of the folds (None: ``seed``, which also seeds the training)."""
    train_also: tuple[Path, ...] = ()
    """Datasets trained on in every fold and never held out (:func:`training.data.with_train_only`)."""
    tactile_inputs: tuple[str, ...] = ("raw",)
    """The tactile inputs to train (``raw``, ``tared``; :func:`training.data.tactile_inputs`).
    The first names the plain variants (``tactile-multi``); a second one trains the tactile and
    fused variants again, named with its suffix (``tactile-multi-raw``). Vision-only variants
    do not read the skin and are trained once."""
    finetune: Parent | None = None
    """Fine-tune this checkpoint (``vt-train --finetune``): the run trains its variant only,
    each fold and the all-data model starting from its weights (:mod:`training.finetune`)."""
    earlier: tuple[Variant, ...] = ()
    """Variants the run folder already holds from earlier commands with the same dataset and
    options (:func:`training.run_folder.extend_plan`): read back (or finished) first, so that
    the run's tables show them beside the variants asked now."""

    @property
    def split_seed(self) -> int:
        """The seed the folds are drawn with."""
        return self.seed if self.fold_seed is None else self.fold_seed

    @property
    def autocast(self) -> bool:
        return self.device.type == "cuda" or (self.device.type == "cpu" and self.preset.bf16_cpu)

    @property
    def tactile_input(self) -> str:
        """The input of the plain variants."""
        return self.tactile_inputs[0]

    def variants(self) -> list[Variant]:
        """Every model to cross-validate, in training order (the first input's, then the
        others'). Under ``fusion = "separate"`` a fused regression or multi-task variant is made
        of the run's vision-only and tactile-only variants of its task (:meth:`parts_of`),
        which are added before it when the modalities asked do not include them. The run
        folder's :attr:`earlier` variants come first."""
        asked = self._asked_variants()
        return [*self.earlier, *(v for v in asked if v not in self.earlier)]

    def asked_names(self) -> list[str]:
        """The variants this command asked for (with the parts of its composed ones), without
        the run folder's :attr:`earlier` ones."""
        return [v.name for v in self._asked_variants()]

    def _asked_variants(self) -> list[Variant]:
        if self.finetune is not None:
            c = self.finetune.info.config
            return [Variant(c.modality, c.task, self.tactile_input, self.finetune.info.variant)]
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
        if not any(self.composed(v) for v in out):
            return out
        ordered: list[Variant] = []
        for v in out:
            if self.composed(v):
                ordered += [p for p in self.parts_of(v) if p not in ordered]
            if v not in ordered:
                ordered.append(v)
        return ordered

    def composed(self, variant: Variant) -> bool:
        """Whether ``variant`` is made of two others rather than trained (``fusion =
        "separate"``, a fused model with a regression head)."""
        return (
            self.finetune is None
            and self.preset.fusion == "separate"
            and variant.modality == "fused"
            and variant.task != "cls"
        )

    def parts_of(self, variant: Variant) -> tuple[Variant, Variant]:
        """The vision-only and tactile-only variants a composed ``variant`` is made of: its task,
        and its tactile input (named as :meth:`variants` names them)."""
        t, inp = variant.task, variant.tactile_input
        tactile = variant_name("tactile", t, None if inp == self.tactile_input else inp)
        return (
            Variant("vision", t, self.tactile_input, variant_name("vision", t)),
            Variant("tactile", t, inp, tactile),
        )

    def config_record(self) -> dict[str, Any]:
        """The options of the run (as JSON reads them back): a resumed or extended run must
        match them, but for :data:`VARIANT_KEYS`, which choose the variants."""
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
        if self.fold_seed is not None:  # and one from before --fold-seed
            record["fold_seed"] = self.fold_seed
        if self.finetune is not None:
            record["finetune"] = {
                "path": str(self.finetune.path),
                "model_id": self.finetune.info.model_id,
            }
        if self.train_also:  # and one from before --train-also
            record["train_also"] = [str(p) for p in self.train_also]
        return json.loads(json.dumps(record))
