"""The plan of ``bench/table2.py``: the cells (variant, stop rule, filter, flow, target; grasp
arms at a nominal grip), and the cost model behind its printed estimate and ETA."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from rigs.rig import LIFT_HEIGHT_M
from rigs.sim.config import SimConfig
from schemas.metadata import MAX_VOLUME_ML

TARGETS_ML = (40.0, 80.0, 120.0, 140.0)
FLOWS_ML_S = (5.0, 15.0)
VARIANTS = ("tactile-multi", "tactile-multi-raw", "fused-multi")
GRIP_THRESHOLD_ML = 50.0
"""Eq. 4.2's theta1: below it the grasp controller's light plan."""
STRESS_GRIP_N = 0.8
"""The reduced nominal grip of the grasp evaluation (a full cup needs ~0.7 N in the simulator)."""
WITH, WITHOUT = "grasp controller", "no grasp controller"

# Cost model of one fill, for the printed estimate and the ETA (the ETA is re-fitted to the
# wall times measured as cells finish). Simulated seconds around the fill phase, and simulated
# seconds per wall second of a closed-loop fill; fitted to the wall times of the 2-core
# machine's full `make results` run of 2026-12-16 (its 136 Table 2 cells, one process per core).
PRE_FILL_S = 2.2
"""Approach (baseline frames), close and lift before the pump starts."""
POST_FILL_S = 1.2
"""Release after the hold."""
CARRY_S = 4.5
"""The carry move's two legs and dwell (``CarryMove``)."""
SIM_PER_WALL_CAMERA = 3.9
"""A fused model at the ``cpu`` preset's 64 px on a rig that draws the camera."""
SIM_PER_WALL_CAMERA_FREE = 31.0
"""A tactile-only model on the camera-free rig."""


G_M_S2 = 9.81


def sim_stop_lead_s(cfg: SimConfig | None = None) -> float:
    """The pump chain's dead time on the simulated rig, s, from its stated parameters
    (docs/simulation.md, "Pump"): the off latency, the motor's spin-down time constant (a
    first-order ramp delivers ``flow x tau`` after its target drops), the free fall from the
    nozzle to a surface at the lifted cup's mid-height, and half a tactile period (on average
    the truth crosses the target that long before the step that sees it)."""
    cfg = cfg or SimConfig()
    pump = cfg.pump
    surface_m = LIFT_HEIGHT_M + cfg.cup.height_mm * 1e-3 / 2
    fall_s = (2.0 * max(0.0, pump.nozzle_height_mm * 1e-3 - surface_m) / G_M_S2) ** 0.5
    return pump.off_latency_s + pump.ramp_time_constant_s + fall_s + 0.5 / cfg.skin.rate_hz


# -- the plan ------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Cell:
    """One batch of fills: a model, a target, a flow, filter on/off, a stop rule."""

    kind: str
    """``fill`` (Table 2) or ``grasp`` (the grasp evaluation: two arms of ``runs`` each)."""
    variant: str
    target_ml: float
    flow_ml_s: float
    filter: bool
    stop_rule: str
    """``estimate``, ``interval``, ``lead`` (the estimate rule with the pump chain's dead
    time as its lead, :func:`sim_stop_lead_s`) or ``confirm`` (the estimate rule, stopping on
    the :data:`CONFIRM_STEPS`-th consecutive step that reaches the target), or ``confirm-lead``
    (both)."""
    runs: int
    camera: bool
    grip_force_n: float | None = None
    """Grasp cells: the nominal grip (None: the rig's)."""

    @property
    def name(self) -> str:
        if self.kind == "grasp":
            force = "default" if self.grip_force_n is None else f"{self.grip_force_n:g}N"
            return f"grasp-{self.variant}-{force}-{self.target_ml:g}"
        return (
            f"{self.variant}-{self.stop_rule}-flow{self.flow_ml_s:g}-filter{int(self.filter)}"
            f"-{self.target_ml:g}"
        )

    def fills(self) -> int:
        return self.runs * (2 if self.kind == "grasp" else 1)

    def simulated_s(self, hold_s: float) -> float:
        """Expected simulated seconds of the whole cell (a fill that never stops runs to the
        safety limit; the estimate assumes it stops at the target)."""
        one = PRE_FILL_S + min(self.target_ml, MAX_VOLUME_ML) / self.flow_ml_s + hold_s
        one += POST_FILL_S + (CARRY_S if self.kind == "grasp" else 0.0)
        return one * self.fills()

    def expected_wall_s(self, hold_s: float) -> float:
        rate = SIM_PER_WALL_CAMERA if self.camera else SIM_PER_WALL_CAMERA_FREE
        return self.simulated_s(hold_s) / rate


CONFIRM_STEPS = 2
"""The ``confirm`` rows' consecutive "off" steps (``vt-fill --stop-confirm 2``)."""


def stop_law(rule: str) -> dict[str, object]:
    """``run_fill_batch``'s pump-law keywords of a cell's stop rule."""
    return {
        "stop_rule": "interval" if rule == "interval" else "estimate",
        "stop_lead_s": sim_stop_lead_s() if rule in ("lead", "confirm-lead") else 0.0,
        "stop_confirm": CONFIRM_STEPS if rule in ("confirm", "confirm-lead") else 1,
    }


def reads_image(variant: str) -> bool:
    """Whether a variant name is that of a model with an image branch (vision-, fused-)."""
    return not variant.startswith("tactile-")


def plan_cells(
    variants: Sequence[str],
    *,
    camera: dict[str, bool] | None = None,
    runs: int = 20,
    runs_tactile: int = 50,
    targets: Sequence[float] = TARGETS_ML,
    flows: Sequence[float] = FLOWS_ML_S,
    interval: Sequence[str] = (),
    lead: Sequence[str] = (),
    confirm: Sequence[str] = (),
    grasp_variant: str | None = "tactile-multi",
    grasp_runs: int = 50,
    grasp_targets: Sequence[float] = TARGETS_ML,
    grasp_forces: Sequence[float | None] = (None, STRESS_GRIP_N),
    grasp_flow_ml_s: float = 5.0,
) -> list[Cell]:
    """Every cell, in the order they run. ``camera``: whether each variant reads the camera
    (default: from its name); a variant that does not runs camera-free with ``runs_tactile``."""
    cam = {v: reads_image(v) for v in [*variants, grasp_variant or ""]}
    cam.update(camera or {})
    cells: list[Cell] = []
    for variant in variants:
        n = runs if cam[variant] else runs_tactile
        rules = ["estimate"] + (["interval"] if variant in interval else [])
        rules += ["lead"] if variant in lead else []
        rules += ["confirm"] if variant in confirm else []
        rules += ["confirm-lead"] if variant in confirm and variant in lead else []
        for rule in rules:
            for flow in flows:
                for filt in (False, True):
                    for target in targets:
                        cells.append(
                            Cell("fill", variant, target, flow, filt, rule, n, cam[variant])
                        )
    if grasp_variant:
        for force in grasp_forces:
            for target in grasp_targets:
                cells.append(
                    Cell(
                        "grasp",
                        grasp_variant,
                        target,
                        grasp_flow_ml_s,
                        False,
                        "estimate",
                        grasp_runs,
                        cam[grasp_variant],
                        force,
                    )
                )
    return cells


def estimate_wall_s(cells: Iterable[Cell], hold_s: float) -> float:
    return sum(c.expected_wall_s(hold_s) for c in cells)
