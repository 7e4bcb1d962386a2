"""The paper's two controllers: stop the pump at a target volume, pick a grasp plan by volume.

Pump (Zhu et al., eq. 4.1): the pump runs while ``target - estimate > 0`` and is off otherwise,
so it is off exactly when the estimate reaches or passes the target. :class:`PumpController`
applies the law once per tactile step; with ``latch=True`` (the closed-loop fill) the first
"off" ends the fill, so a later estimate that dips below the target cannot start the pump again.
Its ``rule`` says which volume the law compares with the target: ``estimate`` (the paper) the
volume itself, ``interval`` the lower end of the checkpoint's interval around it, so the pump
stops once the interval says the target has been reached (a later stop, by up to the interval's
half-width; see docs/replay.md for what it changes). Its ``lead_s`` (ours; 0, the paper's law, by
default) stops the pump that many seconds of the commanded flow early: what still reaches the cup
after an "off" (the pump's off latency, its spin-down, the liquid falling from the nozzle, and on
average half a tactile period between the truth crossing the target and the step that sees it)
is ``flow x dead time``, so the law compares ``estimate + flow_ml_s x lead_s`` with the target.
Its ``confirm_steps`` (ours; 1, the paper's law, by default) asks the law for "off" on that many
consecutive tactile steps before the pump stops: with a noisy estimate the first step to reach the
target is the one whose noise carried it over (docs/results.md measured the estimate at the
stopping frame reading 2.6 ml high on average without the filter), and two consecutive high
readings are rarer than one.

Grasp plan (eq. 4.2): with thresholds ``theta1 = 50 ml`` and ``theta2 = 100 ml``, a volume below
theta1 asks for less grip force (a light cup deforms under the nominal force), above theta2 for
more (a heavy cup slips), and in between the nominal force is held. Each of the three outcomes is
a discrete grasp plan, a named grip force, taken from the rig config's ``[grasp]`` table where it
has one (:func:`grasp_plans_from_config`); otherwise the plans are set around the grasp's nominal
force (:meth:`GraspPlans.around`): light at 0.6x, heavy at 1.6x.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final

from schemas.errors import ConfigError

THETA1_ML: Final = 50.0
"""Below this estimate the grip is lightened (paper, eq. 4.2)."""
THETA2_ML: Final = 100.0
"""Above this estimate the grip is tightened (paper, eq. 4.2)."""


STOP_RULES: Final = ("estimate", "interval")
"""What the pump law compares with the target: the volume (eq. 4.1), or its interval's lower end."""


MAX_LEAD_S: Final = 5.0
"""The longest stop lead accepted, s (a dead time longer than this is a broken pump chain)."""

MAX_CONFIRM_STEPS: Final = 10
"""The most consecutive "off" steps a stop may wait for (1 s of tactile frames)."""


def require_interval(rule: str, *, model_id: str, interval_ml: float | None) -> None:
    """Refuse the ``interval`` rule for a checkpoint without an interval (one line)."""
    if rule == "interval" and interval_ml is None:
        raise ConfigError(
            f"--stop-rule interval needs a checkpoint with an interval; {model_id} has none "
            "(interval_ml; vt-train records one from its cross-validation folds)"
        )


def pump_on(target_ml: float, estimate_ml: float) -> bool:
    """Eq. 4.1: True while ``target_ml - estimate_ml > 0``; a NaN estimate stops the pump."""
    return target_ml - estimate_ml > 0.0


@dataclass(slots=True)
class PumpController:
    """Eq. 4.1 applied step by step.

    ``rule``: ``estimate`` compares the volume with the target, ``interval`` the lower end of
    its interval (a NaN bound stops the pump, as a NaN estimate does). ``latch``: once the law
    has said "off" after the fill started, stay off (the fill is over). ``stopped_at_ml`` holds
    the volume at the step that first switched the pump off, ``stopped_at_low_ml`` /
    ``stopped_at_high_ml`` its interval then.
    """

    target_ml: float
    latch: bool = True
    rule: str = "estimate"
    stopped_at_ml: float | None = None
    stopped_at_low_ml: float | None = None
    stopped_at_high_ml: float | None = None
    stop_time_ns: int | None = None
    lead_s: float = 0.0
    """Dead time of the pump chain, s: the law adds ``flow_ml_s x lead_s`` to the volume it
    compares (0: eq. 4.1 as the paper states it)."""
    confirm_steps: int = 1
    """Consecutive steps the law must say "off" before the pump stops (1: eq. 4.1); the stop is
    recorded at the step that confirms it."""
    _off_steps: int = 0

    def __post_init__(self) -> None:
        if not math.isfinite(self.target_ml) or self.target_ml < 0:
            raise ConfigError(
                f"target volume must be a finite number >= 0 ml, got {self.target_ml}"
            )
        if not (math.isfinite(self.lead_s) and 0.0 <= self.lead_s <= MAX_LEAD_S):
            raise ConfigError(
                f"stop lead must be between 0 and {MAX_LEAD_S:g} s, got {self.lead_s:g} s"
            )
        if self.rule not in STOP_RULES:
            raise ConfigError(f"stop rule {self.rule!r}: choose one of {', '.join(STOP_RULES)}")
        if not 1 <= self.confirm_steps <= MAX_CONFIRM_STEPS:
            raise ConfigError(
                f"stop confirmation must be 1 to {MAX_CONFIRM_STEPS} steps, "
                f"got {self.confirm_steps}"
            )

    @property
    def stopped(self) -> bool:
        return self.stopped_at_ml is not None

    def step(
        self,
        estimate_ml: float,
        *,
        time_ns: int,
        low_ml: float = math.nan,
        high_ml: float = math.nan,
        flow_ml_s: float = 0.0,
    ) -> bool:
        """The pump command for this step: True = run. ``low_ml`` / ``high_ml``: the interval
        around ``estimate_ml`` (the ``interval`` rule acts on ``low_ml``). ``flow_ml_s``: the
        commanded flow, which the lead multiplies (a NaN or negative flow adds nothing)."""
        if self.latch and self.stopped:
            return False
        volume = low_ml if self.rule == "interval" else estimate_ml
        if self.lead_s > 0.0 and flow_ml_s > 0.0:
            volume += flow_ml_s * self.lead_s
        on = pump_on(self.target_ml, volume)
        self._off_steps = 0 if on else self._off_steps + 1
        # "off" holds once the law said so on confirm_steps consecutive steps (a NaN estimate
        # stops the pump at once)
        off = not on and (self._off_steps >= self.confirm_steps or math.isnan(volume))
        if off and not self.stopped:
            self.stopped_at_ml = estimate_ml
            self.stopped_at_low_ml = None if math.isnan(low_ml) else low_ml
            self.stopped_at_high_ml = None if math.isnan(high_ml) else high_ml
            self.stop_time_ns = time_ns
        return not off


@dataclass(frozen=True, slots=True)
class GraspPlan:
    name: str
    force_n: float
    """Grip force the gripper is commanded to, newtons."""


@dataclass(frozen=True, slots=True)
class GraspPlans:
    """The three discrete plans of eq. 4.2 and their thresholds."""

    light: GraspPlan
    medium: GraspPlan
    heavy: GraspPlan
    theta1_ml: float = THETA1_ML
    theta2_ml: float = THETA2_ML

    def __post_init__(self) -> None:
        if not self.theta1_ml < self.theta2_ml:
            raise ConfigError(
                f"grasp thresholds must satisfy theta1 < theta2, got {self.theta1_ml} and "
                f"{self.theta2_ml} ml"
            )
        forces = (self.light.force_n, self.medium.force_n, self.heavy.force_n)
        if not all(math.isfinite(f) and f > 0 for f in forces):
            raise ConfigError(f"grasp plan forces must be positive newtons, got {forces}")
        if not forces[0] <= forces[1] <= forces[2]:
            raise ConfigError(
                f"grasp plan forces must not decrease light <= medium <= heavy, got {forces} N"
            )

    @classmethod
    def around(
        cls,
        nominal_force_n: float,
        *,
        max_force_n: float = math.inf,
        theta1_ml: float = THETA1_ML,
        theta2_ml: float = THETA2_ML,
    ) -> GraspPlans:
        """The default plans for a grasp whose nominal force is ``nominal_force_n``: light at
        :data:`LIGHT_FACTOR`, medium at 1, heavy at :data:`HEAVY_FACTOR` times it (at most
        ``max_force_n``)."""
        if not (math.isfinite(nominal_force_n) and nominal_force_n > 0):
            raise ConfigError(f"nominal grip force must be positive, got {nominal_force_n} N")
        return cls(
            light=GraspPlan("light", min(LIGHT_FACTOR * nominal_force_n, max_force_n)),
            medium=GraspPlan("medium", min(nominal_force_n, max_force_n)),
            heavy=GraspPlan("heavy", min(HEAVY_FACTOR * nominal_force_n, max_force_n)),
            theta1_ml=theta1_ml,
            theta2_ml=theta2_ml,
        )

    def plan_for(self, volume_ml: float) -> GraspPlan:
        """Eq. 4.2: light below theta1, heavy above theta2, medium in between (inclusive).

        A NaN volume keeps the medium (nominal) plan.
        """
        if volume_ml < self.theta1_ml:
            return self.light
        if volume_ml > self.theta2_ml:
            return self.heavy
        return self.medium

    def to_dict(self) -> dict[str, float]:
        return {
            "light_force_n": self.light.force_n,
            "medium_force_n": self.medium.force_n,
            "heavy_force_n": self.heavy.force_n,
            "theta1_ml": self.theta1_ml,
            "theta2_ml": self.theta2_ml,
        }


LIGHT_FACTOR: Final = 0.6
"""Default light plan: this fraction of the nominal grip force."""
HEAVY_FACTOR: Final = 1.6
"""Default heavy plan: this multiple of the nominal grip force."""
DEFAULT_NOMINAL_FORCE_N: Final = 20.0
"""The protocol's grip force when nothing else sets one (recorder.protocol.ProtocolConfig)."""

_GRASP_KEYS: Final = ("light_force_n", "medium_force_n", "heavy_force_n", "theta1_ml", "theta2_ml")


def grasp_plans_from_config(
    rig_config: Mapping[str, Any],
    *,
    nominal_force_n: float | None = None,
    max_force_n: float = math.inf,
) -> GraspPlans:
    """The grasp plans of a rig: its config's ``grasp`` table where it has one, else
    :meth:`GraspPlans.around` the nominal grip force (``nominal_force_n``, or
    :data:`DEFAULT_NOMINAL_FORCE_N`).

    The table's keys (``light_force_n``, ``medium_force_n``, ``heavy_force_n``, ``theta1_ml``,
    ``theta2_ml``) are each optional; missing ones keep the defaults. ``rig_config`` is the
    resolved config as a trial log's metadata stores it (or a parsed TOML file); the simulator
    keeps its config under ``sim``, so ``sim.grasp`` is read too.
    """
    default = GraspPlans.around(
        nominal_force_n if nominal_force_n is not None else DEFAULT_NOMINAL_FORCE_N,
        max_force_n=max_force_n,
    )
    table: Any = rig_config.get("grasp")
    if table is None and isinstance(rig_config.get("sim"), Mapping):
        table = rig_config["sim"].get("grasp")
    if table is None:
        return default
    if not isinstance(table, Mapping):
        raise ConfigError(f"rig config: [grasp] must be a table, got {table!r}")
    unknown = sorted(set(table) - set(_GRASP_KEYS))
    if unknown:
        raise ConfigError(
            f"rig config: [grasp] unknown keys {unknown} (known keys: {', '.join(_GRASP_KEYS)})"
        )
    values = default.to_dict()
    for key, value in table.items():
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"rig config: [grasp] {key} must be a number, got {value!r}")
        values[key] = float(value)
    return GraspPlans(
        light=GraspPlan("light", values["light_force_n"]),
        medium=GraspPlan("medium", values["medium_force_n"]),
        heavy=GraspPlan("heavy", values["heavy_force_n"]),
        theta1_ml=values["theta1_ml"],
        theta2_ml=values["theta2_ml"],
    )


GRASP_HYSTERESIS_ML: Final = 5.0
"""How far past a threshold the volume must be before the plan changes from the current one, ml
(ours): about the 90 % interval's half-width of the closed-loop models (docs/results.md), so one
estimate's error does not flip the plan. Without it the plan chattered at a threshold: a tighter
grip moves the skin's reading, the estimate falls back across the threshold, the grip relaxes,
and every change restarts the pump's settling window (docs/replay.md)."""


@dataclass(slots=True)
class GraspController:
    """Eq. 4.2 step by step, with hysteresis; :meth:`step` returns a plan only when it changes.

    The first plan is eq. 4.2's for the first volume. After that a heavier plan is taken once
    the volume minus ``hysteresis_ml`` asks for it, a lighter one once the volume plus
    ``hysteresis_ml`` does (0: eq. 4.2 as the paper states it)."""

    plans: GraspPlans = field(default_factory=lambda: GraspPlans.around(DEFAULT_NOMINAL_FORCE_N))
    current: GraspPlan | None = None
    changes: list[tuple[int, GraspPlan]] = field(default_factory=list)
    hysteresis_ml: float = GRASP_HYSTERESIS_ML

    def __post_init__(self) -> None:
        if not (math.isfinite(self.hysteresis_ml) and self.hysteresis_ml >= 0):
            raise ConfigError(f"grasp hysteresis must be >= 0 ml, got {self.hysteresis_ml}")

    def _level(self, plan: GraspPlan) -> int:
        return (self.plans.light, self.plans.medium, self.plans.heavy).index(plan)

    def step(self, volume_ml: float, *, time_ns: int) -> GraspPlan | None:
        plan = self.plans.plan_for(volume_ml)
        if plan == self.current:
            return None
        if self.current is not None:
            level = self._level(self.current)
            if self._level(plan) > level:
                plan = self.plans.plan_for(volume_ml - self.hysteresis_ml)
                if self._level(plan) <= level:
                    return None
            else:
                plan = self.plans.plan_for(volume_ml + self.hysteresis_ml)
                if self._level(plan) >= level:
                    return None
        self.current = plan
        self.changes.append((time_ns, plan))
        return plan
