"""What ``make results`` (bench/results.py) runs: its sizes, the closed-loop models and their
training data at the grasp controller's grips, which stage reads which, and how the Table 2
stages' cells are split between the two cores."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from bench import table2_plan as table2
from schemas.metadata import MAX_VOLUME_ML


@dataclass(frozen=True, slots=True)
class Size:
    static_trials: int
    static_seed: int
    fill_trials: int
    fill_to_ml: float
    fill_flows: tuple[float, ...]
    fill_seeds: tuple[int, ...]
    hold_s: float | None
    """vt-record's hold (None: its default, 5 s)."""
    folds: int
    epochs: int | None
    tasks: str
    """vt-train --task of Table 1."""
    runs: int
    runs_tactile: int
    grasp_runs: int
    targets: tuple[float, ...]
    flows: tuple[float, ...]
    grasp_targets: tuple[float, ...]


SIZES = {
    "full": Size(
        static_trials=110,
        static_seed=11,
        fill_trials=12,
        fill_to_ml=MAX_VOLUME_ML,
        fill_flows=(5.0, 15.0),
        fill_seeds=(12, 13),
        hold_s=None,
        folds=3,
        epochs=None,
        tasks="all",
        # fills per cell: 20 for a model that reads the camera (its fills draw and encode every
        # frame, about 4x real time a core), the paper's 50 for tactile-only models (camera-free)
        runs=20,
        runs_tactile=50,
        grasp_runs=50,
        targets=table2.TARGETS_ML,
        flows=table2.FLOWS_ML_S,
        grasp_targets=table2.TARGETS_ML,
    ),
    # Every stage, as small as still runs: a check of the chain, not a result.
    "tiny": Size(
        static_trials=6,
        static_seed=11,
        fill_trials=1,
        fill_to_ml=100.0,
        fill_flows=(5.0, 15.0),
        fill_seeds=(12, 13),
        hold_s=1.5,
        folds=2,
        epochs=1,
        tasks="multi",
        runs=1,
        runs_tactile=1,
        grasp_runs=1,
        targets=(40.0,),
        flows=(15.0,),
        grasp_targets=(40.0,),
    ),
}


CLOSED_LOOP = ("tactile-multi", "fused-multi")
INTERVAL_VARIANTS = ("tactile-multi",)
LEAD_VARIANTS = CLOSED_LOOP
SEED = 1
"""vt-train's seed (folds and initialisation)."""


GRASP_GRIPS_N = (2.4, 6.4)
"""The default grasp plans' light and heavy grips on the simulated rig (0.6 and 1.6 x 4 N)."""
GRIP_FILLS = 1.5
"""Open-loop fills at each of those grips per fill at the nominal grip, at each flow: with half
as many (the page's first run) the grasp controller's grip changes cost the closed-loop models
0.5-0.7 ml of E at 5 ml/s; with 1.5x they cost nothing measurable (docs/results.md)."""


def grip_fill_trials(size: Size) -> int:
    return max(1, int(size.fill_trials * GRIP_FILLS))


TABLE1_STAGES = (
    "label-static",
    "train-table1",
    "train-table1-raw",
    "train-fc27",
    "label-fills",
    "train-table1-fills",
)
"""The Table 1 lane; its last two read the closed-loop lane's fill recordings (and wait for
them)."""
TABLE2_STAGES = ("table2", "table2-nograsp")
"""Run as two processes each (``--cells``), one per core."""


def needs(name: str, plan: list[tuple[str, list[str], Path]]) -> tuple[str, ...]:
    """The stages whose output stage ``name`` reads."""
    names = [n for n, _, _ in plan]
    if name == "label-static":
        return ("record-static",)
    fills = tuple(n for n in names if n.startswith("record-fill"))
    if name == "label-fills":
        return fills
    if name == "train-table1-fills":
        return ("label-static", "label-fills")
    if name in TABLE1_STAGES:
        return ("label-static",)
    if name == "label-closed-loop":
        return ("record-static", *fills)
    if name.startswith("train-closed-loop"):
        return ("label-closed-loop",)
    if name in TABLE2_STAGES:
        return tuple(n for n in names if n.startswith("train-closed-loop"))
    return ()


def split_cells(cells: list[table2.Cell], parts: int = 2) -> list[list[str]]:
    """Cell names in ``parts`` groups of about equal expected wall time (the longest cell to
    the group with the least so far), each group in plan order; empty groups dropped."""
    groups: list[list[table2.Cell]] = [[] for _ in range(parts)]
    load = [0.0] * parts
    for cell in sorted(cells, key=lambda c: -c.expected_wall_s(1.0)):
        k = load.index(min(load))
        groups[k].append(cell)
        load[k] += cell.expected_wall_s(1.0)
    order = {c.name: i for i, c in enumerate(cells)}
    return [sorted((c.name for c in g), key=order.__getitem__) for g in groups if g]
