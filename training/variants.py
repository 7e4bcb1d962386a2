"""What a model variant is, without the network: the inputs it reads (its modality) and the
heads it has (its task), and the tactile branch's kinds. Kept free of torch so that tables and
reports name variants without importing the model."""

from __future__ import annotations

from typing import Final, Literal

Modality = Literal["vision", "tactile", "fused"]
Task = Literal["cls", "reg", "multi"]
MODALITIES: Final[tuple[Modality, ...]] = ("vision", "tactile", "fused")
TASKS: Final[tuple[Task, ...]] = ("cls", "reg", "multi")
TactileBranch = Literal["fc", "poly2"]
TACTILE_BRANCHES: Final[tuple[TactileBranch, ...]] = ("fc", "poly2")
Fusion = Literal["concat", "late"]
FUSIONS: Final[tuple[Fusion, ...]] = ("concat", "late")
